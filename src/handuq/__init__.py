"""handuq: calibrated, correlation-aware aleatoric uncertainty for 3D hand pose estimation."""

from handuq.lazy import lazy_names

__version__ = "0.1.0"

# imported on first use, so that ``import handuq`` stays light for the CLI
__getattr__ = lazy_names(
    __name__, {"Predictor": "inference.images", "Tracker": "inference.tracker"}
)
