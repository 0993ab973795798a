"""Seeded bootstrap over hands: 95 % percentile intervals for AUSC, AUSE, Pearson, NLL, coverage.

A replicate draws ``N`` hands with replacement (``numpy.random.default_rng(seed)``); hand ``i``
then counts ``w_i`` times. Every statistic is computed from these multiplicities instead of
copied arrays: the pooled joints are sorted once, and a replicate's sparsification curve takes
its first ``k`` items with their multiplicities (the order among equal uncertainties is the
full set's, which differs from sorting the copied set only between exactly tied values).
"""

from __future__ import annotations

import numpy as np
from scipy.integrate import simpson

from handuq.evaluation.uncertainty import (
    CORRELATION_JOINTS,
    SPARSIFICATION_PERCENT,
    keep_counts,
    pool,
)

__all__ = ["bootstrap_counts", "bootstrap_intervals", "percentile_interval"]

_ROWS_PER_CHUNK = 32
_BLOCK = 128


def bootstrap_counts(n: int, replicates: int, seed: int) -> np.ndarray:
    """Multiplicity of each hand in each replicate, ``(B, n)`` int64 (rows sum to ``n``)."""
    draws = np.random.default_rng(seed).integers(0, n, size=(replicates, n))
    flat = (draws + np.arange(replicates)[:, None] * n).ravel()
    return np.bincount(flat, minlength=replicates * n).reshape(replicates, n)


def percentile_interval(values: np.ndarray, confidence: float = 0.95) -> list[float]:
    """``[low, high]``: the ``(1 - confidence) / 2`` and ``(1 + confidence) / 2`` percentiles."""
    tail = 100.0 * (1.0 - confidence) / 2.0
    values = np.asarray(values, dtype=np.float64)
    if not np.isfinite(values).all():
        return [float("nan"), float("nan")]
    low, high = np.percentile(values, [tail, 100.0 - tail])
    return [float(low), float(high)]


def _weighted_curves(sorted_error: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Sparsification curves ``(B, 50)`` of multisets: item ``m`` of ``sorted_error (M,)``
    repeated ``weights[b, m]`` times, in that order (``weights (B, M)`` float).

    Running sums are formed per block of ``_BLOCK`` items (a reduction, much cheaper than a
    running sum over all items); only the block holding each cut is summed item by item.
    """
    b_count, m = weights.shape
    keep = keep_counts(int(round(weights[0].sum())))
    pad = (-m) % _BLOCK
    w = np.pad(weights, ((0, 0), (0, pad))).reshape(b_count, -1, _BLOCK)
    e = np.pad(sorted_error, (0, pad)).reshape(-1, _BLOCK)
    block_count = np.cumsum(w.sum(axis=2), axis=1)  # (B, blocks) copies up to each block's end
    block_mass = np.cumsum((w * e[None]).sum(axis=2), axis=1)
    rows = np.arange(b_count)[:, None]
    block = np.stack([np.searchsorted(c, keep, side="left") for c in block_count])  # (B, K)
    count_before = np.where(block > 0, block_count[rows, block - 1], 0.0)
    mass_before = np.where(block > 0, block_mass[rows, block - 1], 0.0)
    inner_w = w[rows, block]  # (B, K, _BLOCK)
    inner_e = e[block]
    inner_count = count_before[..., None] + np.cumsum(inner_w, axis=2)
    need = keep[None, :, None] - count_before[..., None]  # copies still to take in the block
    taken = np.clip(need - (inner_count - count_before[..., None] - inner_w), 0.0, inner_w)
    mass = mass_before + (taken * inner_e).sum(axis=2)
    with np.errstate(invalid="ignore", divide="ignore"):
        return mass / keep[None, :]


def _area(curves: np.ndarray) -> np.ndarray:
    return simpson(curves, x=SPARSIFICATION_PERCENT, axis=-1)


def _weighted_pearson(x: np.ndarray, y: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Pearson's rho per replicate from per-hand sums; ``x, y (N, J)``, ``counts (B, N)``."""
    w = counts.astype(np.float64)
    n = w.sum(axis=1) * x.shape[1]
    sx, sy = w @ x.sum(1), w @ y.sum(1)
    sxx, syy, sxy = w @ (x * x).sum(1), w @ (y * y).sum(1), w @ (x * y).sum(1)
    cov = sxy - sx * sy / n
    var_x = sxx - sx * sx / n
    var_y = syy - sy * sy / n
    with np.errstate(invalid="ignore", divide="ignore"):
        return cov / np.sqrt(var_x * var_y)


def bootstrap_intervals(
    counts: np.ndarray,
    error_mm: np.ndarray | None = None,
    uncertainty: np.ndarray | None = None,
    nll: np.ndarray | None = None,
    covered: dict[float, np.ndarray] | None = None,
    confidence: float = 0.95,
) -> dict[str, object]:
    """Percentile intervals over the replicates in ``counts (B, N)``.

    ``error_mm``/``uncertainty (N, 21)`` give ``ausc``, ``ause`` and ``pearson``; ``nll (N,)``
    gives ``nll`` (mean per hand); ``covered`` maps each nominal level to ``(N, J)`` booleans
    and gives ``coverage`` (level -> interval) and ``calibration_error``.
    """
    out: dict[str, object] = {}
    if error_mm is not None and uncertainty is not None:
        n, joints = error_mm.shape
        e, u = pool(error_mm), pool(uncertainty)
        hand = np.tile(np.arange(n), joints)  # hand of each pooled (joint-major) item
        by_unc = np.argsort(u, kind="stable")
        by_err = np.argsort(e, kind="stable")
        ausc, ause = [], []
        for start in range(0, len(counts), _ROWS_PER_CHUNK):
            per_hand = counts[start : start + _ROWS_PER_CHUNK].astype(np.float64)
            curve = _weighted_curves(e[by_unc], np.take(per_hand, hand[by_unc], axis=1))
            oracle = _weighted_curves(e[by_err], np.take(per_hand, hand[by_err], axis=1))
            ausc.append(_area(curve))
            ause.append(_area(curve - oracle))
        out["ausc"] = percentile_interval(np.concatenate(ausc), confidence)
        out["ause"] = percentile_interval(np.concatenate(ause), confidence)
        sel = list(CORRELATION_JOINTS)
        rho = _weighted_pearson(error_mm[:, sel], np.asarray(uncertainty)[:, sel], counts)
        out["pearson"] = percentile_interval(rho, confidence)
    w = counts.astype(np.float64)
    if nll is not None:
        out["nll"] = percentile_interval(w @ nll / w.sum(axis=1), confidence)
    if covered:
        per_level = {}
        for level, hits in covered.items():
            per_level[level] = (w @ hits.sum(axis=1)) / (w.sum(axis=1) * hits.shape[1])
        out["coverage"] = {
            level: percentile_interval(v, confidence) for level, v in per_level.items()
        }
        gaps = np.mean([np.abs(v - level) for level, v in per_level.items()], axis=0)
        out["calibration_error"] = percentile_interval(gaps, confidence)
    return out
