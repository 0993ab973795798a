"""State-space fusion of a hand track over time, with each frame's predicted covariance.

``kalman`` holds the filter and the smoother (and the model's equations), ``motion`` the
model's parameters, the observation and their fitting, ``baselines`` the 1 euro filter and
Savitzky-Golay smoothing with their tuning. See docs/temporal.md.
"""

from handuq.temporal.baselines import (
    MEDIAPIPE_ONE_EURO,
    mean_joint_error_m,
    one_euro_filter,
    savgol_smooth,
    tune_one_euro,
    tune_savgol,
)
from handuq.temporal.kalman import CausalFilter, FusionResult, kalman_filter, rts_smoother
from handuq.temporal.motion import (
    MotionModel,
    fit_acceleration_noise,
    fit_observation_model,
    wrist_relative,
)

__all__ = [
    "MEDIAPIPE_ONE_EURO",
    "CausalFilter",
    "FusionResult",
    "MotionModel",
    "fit_acceleration_noise",
    "fit_observation_model",
    "kalman_filter",
    "mean_joint_error_m",
    "one_euro_filter",
    "rts_smoother",
    "savgol_smooth",
    "tune_one_euro",
    "tune_savgol",
    "wrist_relative",
]
