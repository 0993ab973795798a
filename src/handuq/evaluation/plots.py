"""Figures of an evaluation (matplotlib, Agg backend), one function per PNG.

Each function takes ``{method name: MethodResult.curves}`` (or one method's curves) and a path,
draws, saves atomically through :mod:`handuq.fileio` and returns nothing.
"""

from __future__ import annotations

import os

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.colors import LogNorm  # noqa: E402

from handuq.evaluation.uncertainty import CORRELATION_JOINTS, pool  # noqa: E402
from handuq.fileio import atomic_path  # noqa: E402

__all__ = [
    "plot_calibration",
    "plot_error_uncertainty_histogram",
    "plot_pck",
    "plot_sparsification",
]

Curves = dict[str, np.ndarray]
_DPI = 120


def _save(figure, path: str | os.PathLike[str]) -> None:
    with atomic_path(path) as tmp:
        figure.savefig(tmp, format="png", dpi=_DPI, bbox_inches="tight")
    plt.close(figure)


def _finish(
    figure,
    ax,
    path: str | os.PathLike[str],
    labels: tuple[str, str],
    xlim: tuple[float, float] | None = None,
    ylim: tuple[float, float] | None = None,
) -> None:
    """Label the axes (x, y), set the limits given, add the grid and the legend, and save."""
    ax.set_xlabel(labels[0])
    ax.set_ylabel(labels[1])
    if xlim is not None:
        ax.set_xlim(*xlim)
    if ylim is not None:
        ax.set_ylim(*ylim)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    _save(figure, path)


def plot_sparsification(methods: dict[str, Curves], path: str | os.PathLike[str]) -> None:
    """Sparsification curves of every method (solid), each with its oracle (dashed, same
    colour): mean error of the kept joints against the percentage kept."""
    figure, ax = plt.subplots(figsize=(5.5, 4))
    for index, (name, curves) in enumerate(methods.items()):
        colour = f"C{index}"
        ax.plot(curves["percent"], curves["sparsification"], color=colour, label=name)
        ax.plot(curves["percent"], curves["oracle"], color=colour, ls="--", label=f"{name} oracle")
    labels = ("joints kept (%), least uncertain first", "mean joint error (mm)")
    _finish(figure, ax, path, labels, xlim=(100, 0))


def plot_error_uncertainty_histogram(
    curves: Curves, path: str | os.PathLike[str], title: str = ""
) -> None:
    """2-D histogram of per-joint error (x, mm) against predicted uncertainty (y), joints 1-20
    pooled as for Pearson's rho (the paper's Fig. 5); log colour scale."""
    error = pool(curves["error_mm"], CORRELATION_JOINTS)
    uncertainty = pool(curves["uncertainty"], CORRELATION_JOINTS)
    x_max = np.percentile(error, 99.5)
    y_max = np.percentile(uncertainty, 99.5)
    figure, ax = plt.subplots(figsize=(5, 4))
    *_, image = ax.hist2d(
        error,
        uncertainty,
        bins=80,
        range=[[0, max(x_max, 1e-12)], [0, max(y_max, 1e-300)]],
        norm=LogNorm(),
        cmap="viridis",
    )
    figure.colorbar(image, ax=ax, label="joints")
    ax.set_xlabel("joint error (mm)")
    ax.set_ylabel("predicted uncertainty")
    ax.set_title(title)
    _save(figure, path)


def plot_calibration(methods: dict[str, Curves], path: str | os.PathLike[str]) -> None:
    """Observed against nominal coverage of the per-joint 3-D ellipsoids (diagonal: ideal).
    Methods without a predicted distribution are skipped."""
    figure, ax = plt.subplots(figsize=(4.5, 4.5))
    ax.plot([0, 1], [0, 1], color="grey", ls=":", label="ideal")
    for index, (name, curves) in enumerate(methods.items()):
        if "calibration_observed" in curves:
            ax.plot(
                curves["calibration_nominal"],
                curves["calibration_observed"],
                color=f"C{index}",
                label=name,
            )
    _finish(figure, ax, path, ("nominal coverage", "observed coverage"), xlim=(0, 1), ylim=(0, 1))


def plot_pck(methods: dict[str, Curves], path: str | os.PathLike[str]) -> None:
    """PCK curves of the Procrustes-aligned joints (solid) and vertices (dashed), 0-50 mm."""
    figure, ax = plt.subplots(figsize=(5.5, 4))
    for index, (name, curves) in enumerate(methods.items()):
        colour = f"C{index}"
        ax.plot(curves["thresholds_mm"], curves["pck_j"], color=colour, label=f"{name} joints")
        if "pck_v" in curves:
            ax.plot(
                curves["thresholds_mm"],
                curves["pck_v"],
                color=colour,
                ls="--",
                label=f"{name} vertices",
            )
    _finish(figure, ax, path, ("threshold (mm)", "fraction within threshold"), ylim=(0, 1))
