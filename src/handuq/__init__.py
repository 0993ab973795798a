"""handuq: calibrated, correlation-aware aleatoric uncertainty for 3D hand pose estimation."""

__version__ = "0.1.0"
