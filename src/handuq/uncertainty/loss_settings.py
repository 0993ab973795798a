"""The paper's loss settings (Sec. 4.1) and the NLL forms :class:`~handuq.uncertainty.losses.
UncertaintyLoss` accepts: plain constants, so that a run config is checked without torch."""

from __future__ import annotations

__all__ = ["LAMBDA_MSE", "LAMBDA_NLL", "NLL_FORMS", "NUM_SAMPLES"]

LAMBDA_NLL = 5e-4  # paper Sec. 4.1
LAMBDA_MSE = 5e-4
NUM_SAMPLES = 25  # N, Monte Carlo draws per hand of the sample MSE (paper Sec. 4.1)
NLL_FORMS = ("paper", "exact", "release", "energy")  # UncertaintyLoss(nll=...)
