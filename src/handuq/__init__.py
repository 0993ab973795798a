"""handuq: calibrated, correlation-aware aleatoric uncertainty for 3D hand pose estimation."""

__version__ = "0.1.0"


def __getattr__(name: str):  # noqa: ANN202 - lazy, so `import handuq` stays light for the CLI
    if name == "Predictor":
        from handuq.inference.images import Predictor

        return Predictor
    if name == "Tracker":
        from handuq.inference.tracker import Tracker

        return Tracker
    raise AttributeError(f"module 'handuq' has no attribute {name!r}")
