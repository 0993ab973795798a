"""A run's learning curve: held-out pose errors beside the constants a model must beat.

:class:`LearningCurve` appends one row to ``RUN/curve.csv`` after every validation and
redraws ``RUN/curve.png``. Columns: ``step``, ``samples`` (training samples seen),
``hours`` (wall-clock training hours over every launch of the run), ``pa_mpjpe_mm`` and
``mpjpe_mm`` (root-relative) of the model on the validation set, the constants
``procrustes_mean_pa_mpjpe_mm`` and ``mean_pose_mpjpe_mm``
(:func:`handuq.evaluation.baselines.constant_pose_baselines`), and the ratios ``pa_ratio``
(model / Procrustes mean) and ``mpjpe_ratio`` (model / mean pose). A resumed run keeps the
rows up to its checkpoint's step (it drops later ones: it trains those steps again) and
continues the hours from the moment the checkpoint was written (the callback's state in it;
a checkpoint without that state continues from its last row's hours).
"""

from __future__ import annotations

import csv
import io
import os
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import lightning.pytorch as pl

from handuq.errors import InputError
from handuq.fileio import SMALL_BYTES, atomic_open, atomic_path, open_bounded

__all__ = ["CURVE_COLUMNS", "LearningCurve", "checkpoint_hours", "plot_curve", "read_curve"]

CURVE_COLUMNS = (
    "step", "samples", "hours", "pa_mpjpe_mm", "mpjpe_mm", "procrustes_mean_pa_mpjpe_mm",
    "mean_pose_mpjpe_mm", "pa_ratio", "mpjpe_ratio",
)  # fmt: skip


def read_curve(path: str | os.PathLike[str]) -> list[dict[str, float]]:
    """The rows of a ``curve.csv`` as floats (an empty list if there is no file)."""
    path = Path(path)
    if not path.exists():
        return []
    with open_bounded(path, SMALL_BYTES) as handle:
        try:
            text = handle.read().decode("utf-8")
            rows = list(csv.DictReader(io.StringIO(text, newline="")))
            return [{k: float(v) for k, v in row.items()} for row in rows]
        except (ValueError, TypeError, csv.Error) as error:  # a cell that is not a number
            raise InputError(path, f"not a learning curve ({error})") from None


def plot_curve(rows: list[dict[str, float]], path: str | os.PathLike[str], title: str) -> None:
    """Draw PA-MPJPE and root-relative MPJPE against the step, with both constants dashed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = [r["step"] for r in rows]
    figure, axes = plt.subplots(1, 2, figsize=(9, 3.4), constrained_layout=True)
    panels = (
        ("pa_mpjpe_mm", "procrustes_mean_pa_mpjpe_mm", "PA-MPJPE (mm)", "Procrustes mean"),
        ("mpjpe_mm", "mean_pose_mpjpe_mm", "root-relative MPJPE (mm)", "mean training pose"),
    )
    for axis, (key, constant, label, constant_label) in zip(axes, panels, strict=True):
        axis.plot(steps, [r[key] for r in rows], "o-", ms=3, label="model")
        axis.plot(steps, [r[constant] for r in rows], "--", color="grey", label=constant_label)
        axis.plot(steps, [0.6 * r[constant] for r in rows], ":", color="grey",
                  label=f"0.6 x {constant_label}")  # fmt: skip
        axis.set_xlabel("step")
        axis.set_ylabel(label)
        axis.set_ylim(bottom=0)
        axis.grid(alpha=0.3)
        axis.legend(fontsize=7)
    figure.suptitle(title, fontsize=9)
    with atomic_path(path) as tmp:
        figure.savefig(tmp, dpi=110, format="png")
    plt.close(figure)


class LearningCurve(pl.Callback):
    """Writes ``curve.csv`` and ``curve.png`` into ``run_dir`` after each validation.

    Args:
        run_dir: the run folder.
        baselines: the constants (keys of :func:`constant_pose_baselines`), fixed for the run.
        batch_size: the global batch (for the ``samples`` column).
        title: the plot's title.
    """

    def __init__(
        self, run_dir: str | os.PathLike[str], baselines: dict[str, float], batch_size: int,
        title: str = "",
    ) -> None:  # fmt: skip
        self.csv_path = Path(run_dir) / "curve.csv"
        self.png_path = Path(run_dir) / "curve.png"
        self.baselines = baselines
        self.batch_size = batch_size
        self.title = title
        self._hours_before = 0.0
        self._restored_hours: float | None = None
        self._started = time.monotonic()

    def hours(self) -> float:
        """Wall-clock training hours of the run so far, over every launch."""
        return self._hours_before + (time.monotonic() - self._started) / 3600.0

    def state_dict(self) -> dict[str, float]:
        return {"hours": self.hours()}

    def load_state_dict(self, state_dict: dict[str, float]) -> None:
        self._restored_hours = float(state_dict["hours"])

    def on_train_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        # after a resume's restore: global_step and the restored state are the checkpoint's
        rows = read_curve(self.csv_path)
        kept = [r for r in rows if r["step"] <= trainer.global_step]
        if trainer.is_global_zero and len(kept) < len(rows):
            self._write(kept)  # rows of steps the resumed run will train again
        if self._restored_hours is not None:
            self._hours_before = self._restored_hours
        else:
            self._hours_before = kept[-1]["hours"] if kept else 0.0
        self._started = time.monotonic()

    def on_validation_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        if trainer.sanity_checking or not trainer.is_global_zero:
            return
        metrics = trainer.callback_metrics
        if "val/pa_mpjpe_mm" not in metrics:
            return
        step = trainer.global_step
        pa, rr = float(metrics["val/pa_mpjpe_mm"]), float(metrics["val/mpjpe_mm"])
        hours = self.hours()
        row = {
            "step": step,
            "samples": step * self.batch_size,
            "hours": round(hours, 4),
            "pa_mpjpe_mm": round(pa, 3),
            "mpjpe_mm": round(rr, 3),
            "procrustes_mean_pa_mpjpe_mm": round(self.baselines["procrustes_mean_pa_mpjpe_mm"], 3),
            "mean_pose_mpjpe_mm": round(self.baselines["mean_pose_mpjpe_mm"], 3),
            "pa_ratio": round(pa / self.baselines["procrustes_mean_pa_mpjpe_mm"], 4),
            "mpjpe_ratio": round(rr / self.baselines["mean_pose_mpjpe_mm"], 4),
        }
        self._write([r for r in read_curve(self.csv_path) if r["step"] < step] + [row])

    def _write(self, rows: list[dict[str, float]]) -> None:
        text = io.StringIO()
        writer = csv.DictWriter(text, fieldnames=CURVE_COLUMNS, lineterminator="\n")
        writer.writeheader()
        for r in rows:
            writer.writerow({k: _plain(r[k]) for k in CURVE_COLUMNS})
        with atomic_open(self.csv_path, "w") as handle:
            handle.write(text.getvalue())
        if rows:
            plot_curve(rows, self.png_path, self.title)


def _plain(value: float) -> int | float:
    return int(value) if float(value).is_integer() else value


def checkpoint_hours(checkpoint: Mapping[str, Any], rows: list[dict[str, float]]) -> float | None:
    """The run's wall-clock training hours when ``checkpoint`` (a read Lightning checkpoint) was
    written: the :class:`LearningCurve` state it carries, else the hours of the last of ``rows``
    (the curve's rows at or before its step), else ``None``."""
    state = (checkpoint.get("callbacks") or {}).get(LearningCurve.__qualname__)
    if isinstance(state, dict) and "hours" in state:
        return round(float(state["hours"]), 4)
    return rows[-1]["hours"] if rows else None
