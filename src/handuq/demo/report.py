"""The demo's ``report.md``: the paper's tables from this run's numbers, and its figures.

Every number is read from ``OUT/eval/<variant>/metrics.json`` of the same run; the report names
the command and seed that produced it and compares each of the paper's claims with our result.
Its text is the template ``report.md`` beside this module (``report_backbone.md`` for the
shipped backbone's paragraph), filled by :class:`string.Template`: the tables and numbers are
made here.
"""

from __future__ import annotations

import platform
from collections.abc import Callable, Sequence
from importlib import resources
from pathlib import Path
from string import Template

import numpy as np
import torch

from handuq.demo.figures import make_figures
from handuq.demo.layout import DemoLayout, DemoResult, load_predictions
from handuq.demo.presets import (
    MAIN_HEADS,
    RECOMMENDED,
    UNCERTAINTY_HEADS,
    VARIANTS,
    VIDEO_CHECKPOINTS,
)
from handuq.demo.video import METHODS, scored_output
from handuq.evaluation.table import (
    CALIBRATION_ERROR,
    COVERAGE_DIGITS,
    NLL,
    POSE_METRICS,
    UNCERTAINTY_METRICS,
    correlation_table,
    coverage_label,
    format_number,
    markdown_table,
)
from handuq.evaluation.uncertainty import joint_errors_mm, pearson
from handuq.fileio import atomic_open, write_json
from handuq.topology import OUT_DIM
from handuq.uncertainty.loss_settings import LAMBDA_MSE, LAMBDA_NLL
from handuq.uncertainty.parameter_table import millions, table_rows

__all__ = ["claims", "render_report", "write_report"]

_BY_NAME = {v.name: v for v in VARIANTS}
PAPER_TABLE_2 = {  # FreiHAND: AUSC, AUSE, Pearson (paper Table 2)
    "diagonal": (655, 54.6, 0.393),
    "full": (648, 47.6, 0.453),
    "ours": (642, 42.2, 0.569),
}
TABLE_1_FEATURES = 1024  # d_f of the paper's Table 1
_TRAINING = {  # how the fine-tunes train, by ``preset.freeze_backbone``
    True: "with the backbone frozen (its features of the training crops computed once; the pose"
    " decoder, MANO head and uncertainty head trained on them, no augmentation)",
    False: "with every weight trained (HaMeR's augmentation)",
}
_UNCERTAINTY_START = {  # where the heads' uncertainty decoders start, by ``uncertainty_init``
    "fresh": "each uncertainty decoder starts from a random initialisation (as the paper's"
    " release)",
    "pose_decoder": "each uncertainty decoder starts as a copy of the backbone's pose decoder",
}


def _label(name: str) -> str:
    return _BY_NAME[name].display if name in _BY_NAME else name


def _uncertainty_rows(metrics: dict[str, dict], names: Sequence[str]) -> list[list[str]]:
    return [
        [_label(n), *(c.cell(metrics[n]) for c in UNCERTAINTY_METRICS)]
        for n in names
        if n in metrics
    ]


_UNCERTAINTY_HEADER = ("Method", *(c.header for c in UNCERTAINTY_METRICS))
_POSE_HEADER = ("Method", *(c.header for c in POSE_METRICS))


def _pose_rows(metrics: dict[str, dict], names: Sequence[str]) -> list[list[str]]:
    return [
        [_label(n), *(format_number(metrics[n].get(c.key), c.digits) for c in POSE_METRICS)]
        for n in names
        if n in metrics
    ]


def _calibration_rows(metrics: dict[str, dict]) -> list[list[str]]:
    rows = []
    for name, m in metrics.items():
        recal = m.get("recalibration")
        if not recal:
            continue
        before, after = recal["before"], recal["after_global"]
        rows.append(
            [
                _label(name),
                *_calibration_cells(before),
                format_number(recal["scale"], 3),
                *_calibration_cells(after),
                format_number(
                    recal["after_per_joint"]["calibration_error"], CALIBRATION_ERROR.digits
                ),
            ]
        )
    return rows


_LEVELS = ("0.68", "0.95")  # the coverage levels the table shows


def _calibration_cells(block: dict) -> list[str]:
    return [
        format_number(block["nll"], NLL.digits),
        *(format_number(block["coverage"].get(level), COVERAGE_DIGITS) for level in _LEVELS),
        format_number(block["calibration_error"], CALIBRATION_ERROR.digits),
    ]


_CALIBRATION_HEADER = (
    "Method", NLL.header, *map(coverage_label, _LEVELS), CALIBRATION_ERROR.header,
    "fitted scale s", f"{NLL.name} after", *(f"{coverage_label(v)} after" for v in _LEVELS),
    f"{CALIBRATION_ERROR.name} after", f"{CALIBRATION_ERROR.name} after (per joint)",
)  # fmt: skip


_SHARED_WEIGHT_HEADER = (
    "Variant", "||W - W_0|| / ||W_0||", "rho", "rho within joints",
    "Diagonal's v through W: rho", "within joints", "through W_0: rho", "within joints",
    "Diagonal's per-hand mean: rho", "within joints",
)  # fmt: skip
_CONTROLS = ("diagonal_through_trained_w", "diagonal_through_initial_w", "diagonal_per_hand_mean")


def _shared_weight_cells(name: str, m: dict) -> list[str]:
    """How far ``name``'s ``W`` moved, its rho, and the controls' rho, as table cells."""
    report = m["shared_weight"]
    cells = [_label(name), format_number(report["relative_change"], 3)]
    cells += [format_number(m.get(key), 3) for key in ("pearson", "pearson_within_joint")]
    for control in _CONTROLS:
        values = report["controls"][control]
        cells += [format_number(values[k], 3) for k in ("pearson", "pearson_within_joint")]
    return cells


def _shared_weight_rows(metrics: dict[str, dict]) -> list[list[str]]:
    return [_shared_weight_cells(n, m) for n, m in metrics.items() if m.get("shared_weight")]


def _better(a: float, b: float, lower_is_better: bool) -> bool:
    return a < b if lower_is_better else a > b


def claims(metrics: dict[str, dict]) -> list[tuple[str, str, bool | None]]:
    """The paper's claims checked against this run: ``(claim, our numbers, holds)``."""
    results: list[tuple[str, str, bool | None]] = []

    def compare(claim: str, winner: str, others: Sequence[str]) -> None:
        if winner not in metrics or any(o not in metrics for o in others):
            results.append((claim, "not run", None))
            return
        checks, parts = [], []
        for key, lower in (("ausc", True), ("ause", True), ("pearson", False)):
            w = float(metrics[winner][key])
            vs = [float(metrics[o][key]) for o in others]
            checks.append(all(_better(w, v, lower) for v in vs))
            parts.append(f"{key} {w:.3g} vs " + ", ".join(f"{v:.3g}" for v in vs))
        results.append((claim, "; ".join(parts), all(checks)))

    compare("Ours beats Diagonal and Full on AUSC, AUSE and Pearson (Table 2)", "ours",
            ("diagonal", "full"))  # fmt: skip
    compare("The linear layer W improves uncertainty (Table 4)", "ours", ("ours_wo_linear",))
    compare("N = 25 samples beats N = 1 (Table 7)", "ours", ("ours_n1",))
    if "ours" in metrics and "deterministic" in metrics:
        ours = float(metrics["ours"]["pa_mpjpe_mm"])
        det = float(metrics["deterministic"]["pa_mpjpe_mm"])
        results.append(
            (
                "Uncertainty modelling keeps pose accuracy: Ours within 5 % of Deterministic "
                "PA-MPJPE (Table 3)",
                f"{ours:.2f} mm vs {det:.2f} mm",
                ours <= 1.05 * det,
            )
        )
    return results


def _head_parameter_rows() -> list[list[str]]:
    return [
        [r.kind, r.formula, millions(r.paper_count), millions(r.measured_count), r.note]
        for r in table_rows(TABLE_1_FEATURES, OUT_DIM)
    ]


def _errors_and_traces(out: Path, name: str) -> tuple[np.ndarray, np.ndarray, dict] | None:
    """``name``'s root-aligned joint errors ``(N, 21)`` mm, covariance traces ``(N, 21)`` m^2
    and its saved arrays; ``None`` without predictions or covariances."""
    try:
        arrays = load_predictions(DemoLayout(out), name)
    except FileNotFoundError:
        return None
    if "joint_cov_m2" not in arrays:
        return None
    error = joint_errors_mm(arrays["gt_joints_m"], arrays["joints_m"], "root")
    return error, np.trace(arrays["joint_cov_m2"], axis1=-2, axis2=-1), arrays


def _slices(out: Path, names: Sequence[str]) -> list[list[str]]:
    """Mean error and uncertainty of visible vs occluded joints (synthetic side labels)."""
    rows = []
    for name in names:
        loaded = _errors_and_traces(out, name)
        if loaded is None or "extra_visibility" not in loaded[2]:
            continue
        error_mm, trace, arrays = loaded
        error, sigma = error_mm[:, 1:], 1e3 * np.sqrt(trace)[:, 1:]
        visible = arrays["extra_visibility"][:, 1:] > 0.5
        cells = [_label(name)]
        for mask in (visible, ~visible):
            for values in (error[mask], sigma[mask]):
                cells.append(format_number(float(values.mean()) if mask.any() else None, 2))
        rows.append(cells)
    return rows


def per_joint_constant_pearson(out: Path, name: str) -> float | None:
    """The paper's pooled rho of ``name``'s uncertainty replaced by its per-joint means over
    the held-out hands (what an uncertainty that depends only on the joint scores)."""
    loaded = _errors_and_traces(out, name)
    if loaded is None:
        return None
    error, trace, _ = loaded
    return pearson(error, np.broadcast_to(trace.mean(axis=0), trace.shape))


def _template(name: str) -> Template:
    return Template(resources.files("handuq.demo").joinpath(name).read_text(encoding="utf-8"))


def _backbone_section(result: DemoResult) -> str:
    """What the backbone's manifest says it measured, on these views and on FreiHAND-like
    ones (empty for a backbone given as a path)."""
    manifest = result.backbone_manifest
    if manifest is None:
        return ""
    keys = ("pa_mpjpe_mm", "procrustes_mean_pa_mpjpe_mm", "pa_ratio", "mpjpe_mm",
            "mean_pose_mpjpe_mm", "mpjpe_ratio")  # fmt: skip
    rows = []
    for key, label in (("heldout", "its training views"), ("heldout_freihand_views",
                                                              "FreiHAND-like views")):  # fmt: skip
        m = manifest.get(key)
        if m:
            rows.append([label, str(m["hands"]), *(format_number(m[k], 2) for k in keys)])
    header = ("Views", "Hands", "PA-MPJPE", "Procrustes mean", "ratio", "RR-MPJPE",
              "mean pose", "ratio")  # fmt: skip
    stages = manifest.get("stages") or [manifest]
    return _template("report_backbone.md").substitute(
        name=manifest["name"],
        steps=sum(int(stage["steps"]) for stage in stages),
        stages=len(stages),
        distinct_hands=sum(int(stage["distinct_hands_seen"]) for stage in stages),
        scene=manifest["training_data"]["scene"],
        table=markdown_table(header, rows),
    )


_VIDEO_LABELS = {  # METHODS without their mode (a method not here shows its name only)
    "per_frame": "Per frame (no fusion)",
    "per_frame_diagonal": "Per frame (no fusion)",
    "one_euro_mediapipe": "1 euro, MediaPipe's settings",
    "one_euro_tuned": "1 euro, tuned on validation",
    "savgol_tuned": "Savitzky-Golay, tuned on validation",
    "kalman_constant": "Kalman, constant covariance (no uncertainty)",
    "kalman_diagonal": "Kalman, the head's covariance",
    "kalman_blocks": "Kalman, the head's per-joint blocks",
    "kalman_full": "Kalman, the head's full covariance",
    "kalman_full_floor": "Kalman, the head's full covariance plus the constant one",
}
_VIDEO_HEADER = (
    "Method", "Checkpoint", "RR-MPJPE", "corrupted", "clean", "PA-MPJPE",
    "accel. error (mm/frame²)", "jitter (mm/frame²)", "bone-length spread", "cov@95 joints",
    "cov@95 bones", "ID switches", "side flips",
)  # fmt: skip


def _video_label(method: str) -> str:
    base = method.removesuffix("_causal").removesuffix("_offline")
    return f"{_VIDEO_LABELS[base]} (`{method}`)" if base in _VIDEO_LABELS else f"`{method}`"


def _video_row(method: str, pooled: dict) -> list[str]:
    """One method's cells: its fused output (the model's own for no fusion)."""
    out = scored_output(pooled)
    rr, pa = out.get("rr_mpjpe_mm") or {}, out.get("pa_mpjpe_mm") or {}
    coverage = (out.get("coverage") or {}).get("wrist_relative") or {}
    identity = pooled["identity"]
    return [
        _video_label(method), _label(VIDEO_CHECKPOINTS[METHODS[method][0]]),
        *(format_number(rr.get(group), 2) for group in ("all", "corrupted", "clean")),
        format_number(pa.get("all"), 2),
        *(format_number(out.get(key), 2)
          for key in ("accel_error_mm", "jitter_mm", "bone_length_spread_mm")),
        *(format_number(coverage.get(key), 3) for key in ("joint_pooled", "bone_pooled")),
        str(identity["id_switches"]), str(identity["side_flips"]),
    ]  # fmt: skip


def _video_table(video: dict | None, mode: str) -> str:
    """The methods fusing in ``mode`` (``causal``, ``offline``), after the per-frame output."""
    metrics = (video or {}).get("metrics", {})
    methods = [m for m in METHODS if METHODS[m][2] in ("none", mode) and m in metrics]
    return markdown_table(_VIDEO_HEADER, [_video_row(m, metrics[m]) for m in methods])


def _video_figures(video: dict | None) -> str:
    """The figure of the study's track and its overlay GIF, where the stage drew them."""
    if video is None or video.get("track") is None:
        return ""
    track, figures = video["track"], video["figures"]
    return (
        f"![Held-out video {track['video']}, track #{track['track_id']}: RR error and sigma "
        f"per frame, per-frame output against `{track['method']}`; corrupted frames shaded]"
        f"({figures['track']})\n\n"
        f"![The same video with `{track['method']}`'s hands and their 95 % ellipses (first "
        f"seconds; the whole clip: `video/overlay.mp4`)]({figures['overlay']})\n\n"
    )


def _video_fields(result: DemoResult) -> dict[str, str]:
    """The template's fields of the "Hands in video" section."""
    video, sizes = result.video, result.preset.video
    gt = ((video or {}).get("metrics", {}).get("per_frame") or {}).get("gt") or {}
    return {
        "video_fps": str(video["fps"]) if video else "-",
        "video_train": str(sizes.n_train),
        "video_val": str(sizes.n_val),
        "video_eval": str(sizes.n_eval),
        "video_frames": str(sizes.frames),
        "video_gt_jitter": format_number(gt.get("jitter_mm"), 2),
        "video_gt_spread": format_number(gt.get("bone_length_spread_mm"), 2),
        "video_causal_table": _video_table(video, "causal"),
        "video_offline_table": _video_table(video, "offline"),
        "video_figures": _video_figures(video),
    }


def _constant_row(label: str, prefix: str, baselines: dict[str, float]) -> list[str]:
    values = {"pa_mpjpe_mm": baselines.get(f"{prefix}_pa_mpjpe_mm")}
    if prefix == "mean_pose":
        values["mpjpe_mm"] = baselines.get("mean_pose_mpjpe_mm")
    return [label] + [format_number(values.get(c.key), c.digits) for c in POSE_METRICS]


def render_report(result: DemoResult, seed: int, command: str, figure_paths: dict[str, str]) -> str:
    """The text of ``report.md`` for ``result`` with figures ``{title: path relative to OUT}``."""
    out, metrics, preset = result.out, result.metrics, result.preset
    names_unc = (*MAIN_HEADS, "ours_exact_nll")
    template = _template("report.md")
    return template.substitute(
        preset=preset.name,
        command=command or "handuq demo",
        seed=seed,
        machine=f"{platform.node() or 'this machine'} ({platform.machine()},"
        f" {torch.get_num_threads()} torch threads)",
        total_seconds=f"{result.seconds.get('total', 0.0):.0f}",
        n_train=preset.n_train,
        n_eval=preset.n_eval,
        image_px=preset.image_px,
        scene=preset.scene.describe(),
        backbone=preset.backbone,
        training=_TRAINING[preset.freeze_backbone],
        finetune_steps=preset.finetune_steps,
        batch_size=preset.batch_size,
        finetune_lr=f"{preset.finetune_lr:g}",
        head_lr=""
        if preset.head_lr_scale == 1
        else f", the uncertainty head at {preset.head_lr_scale:g} times that",
        uncertainty_start=_UNCERTAINTY_START[preset.uncertainty_init],
        lambda_nll=f"{LAMBDA_NLL:g}",
        lambda_mse=f"{LAMBDA_MSE:g}",
        backbone_section=_backbone_section(result),
        claims_table=markdown_table(
            ("Claim", "Our numbers", "Holds here?"),
            [[c, n, {True: "yes", False: "**no**", None: "-"}[h]] for c, n, h in claims(metrics)],
        ),
        d_f=TABLE_1_FEATURES,
        d_o=OUT_DIM,
        parameters_table=markdown_table(
            ("Head", "Formula", "Paper", "Ours (measured)", "Note"), _head_parameter_rows()
        ),
        uncertainty_table=markdown_table(
            _UNCERTAINTY_HEADER, _uncertainty_rows(metrics, names_unc)
        ),
        paper_table_2="; ".join(
            f"{_label(k)} {a} / {b} / {c}" for k, (a, b, c) in PAPER_TABLE_2.items()
        ),
        per_joint_constant_rho=format_number(per_joint_constant_pearson(out, "diagonal"), 3),
        pose_table=markdown_table(
            _POSE_HEADER,
            [
                *_pose_rows(metrics, ("deterministic", *MAIN_HEADS)),
                _constant_row("Mean training pose", "mean_pose", result.baselines),
                _constant_row(
                    "Procrustes mean of the training poses", "procrustes_mean", result.baselines
                ),  # fmt: skip
            ],
        ),
        ablation_uncertainty_table=markdown_table(
            _UNCERTAINTY_HEADER, _uncertainty_rows(metrics, ("ours_wo_linear", "ours"))
        ),
        ablation_pose_table=markdown_table(
            _POSE_HEADER, _pose_rows(metrics, ("ours_wo_linear", "ours"))
        ),
        samples_table=markdown_table(
            ("N", *_UNCERTAINTY_HEADER[1:]),
            [
                [str(_BY_NAME[n].num_samples), *_uncertainty_rows(metrics, (n,))[0][1:]]
                for n in ("ours_n1", "ours_n5", "ours_n10", "ours")
                if n in metrics
            ],
        ),
        calibration_table=markdown_table(_CALIBRATION_HEADER, _calibration_rows(metrics)),
        correlation_table=markdown_table(
            *correlation_table({_label(n): m for n, m in metrics.items()}, _label("diagonal"))
        ),
        recommended=_label(RECOMMENDED),
        shared_weight_table=markdown_table(_SHARED_WEIGHT_HEADER, _shared_weight_rows(metrics)),
        slices_table=markdown_table(
            ("Method", "error, visible", "sigma, visible", "error, occluded", "sigma, occluded"),
            _slices(out, UNCERTAINTY_HEADS),
        ),
        **_video_fields(result),
        gates_table=markdown_table(
            ("Gate", "Value", "Rule", "Result"),
            [
                [g.name, format_number(g.value, 3), g.rule, "pass" if g.passed else "**FAIL**"]
                for g in result.gates
            ],
        ),
        figures="".join(f"![{title}]({path})\n\n" for title, path in figure_paths.items()),
        stage_times_table=markdown_table(
            ("Stage", "Seconds"), [[k, format_number(v, 1)] for k, v in result.seconds.items()]
        ),
    )


def write_report(
    result: DemoResult,
    seed: int,
    command: str,
    figures: Callable[[Path, int], dict[str, str]] | None = None,
) -> Path:
    """Write the figures, ``OUT/report.md`` and ``OUT/summary.json``; returns the report path."""
    layout, metrics, preset = result.layout, result.metrics, result.preset
    figure_paths = (figures or make_figures)(result.out, preset.qualitative)
    with atomic_open(layout.report) as handle:
        handle.write(render_report(result, seed, command, figure_paths))
    write_json(
        layout.summary,
        {
            "command": command,
            "seed": seed,
            "preset": preset.name,
            "backbone": preset.backbone,
            "freeze_backbone": preset.freeze_backbone,
            "head_lr_scale": preset.head_lr_scale,
            "uncertainty_init": preset.uncertainty_init,
            "constants_mm": result.baselines,
            "gates": [vars(g) for g in result.gates],
            "seconds": result.seconds,
            "claims": [{"claim": c, "numbers": n, "holds": h} for c, n, h in claims(metrics)],
        },
        pretty=True,
    )
    return layout.report
