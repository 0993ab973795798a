"""The demo's figures: the evaluation toolkit's plots per study, and qualitative panels.

A qualitative panel (paper Fig. 4) shows, for a few held-out hands, the input crop with the
ground-truth skeleton, then for each uncertainty variant its predicted skeleton with every
joint's 95 % ellipse (the linearised projection of its 3-D Gaussian through the crop camera)
coloured by sigma = sqrt(trace Sigma_j), and last the per-joint error against sigma.

The sampled-skeleton figure shows what the per-joint ellipses cannot: whole hands drawn from
each variant's full Gaussian, projected on the image. Independent coordinates (Diagonal) give
skeletons whose bones stretch and shrink; a covariance that links each joint to its parent
gives draws that still look like hands.

The video figures (the "Hands in video" stage): one held-out track's error and sigma per frame,
per-frame output against the fused one, with its corrupted frames shaded; and its video with
the fused hands drawn, as an ``.mp4`` clip and a GIF of its first seconds.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from matplotlib.collections import PolyCollection  # noqa: E402
from matplotlib.colors import Normalize  # noqa: E402
from matplotlib.patches import Polygon  # noqa: E402
from PIL import Image  # noqa: E402

from handuq.data.dataset import IMAGE_MEAN, IMAGE_STD  # noqa: E402
from handuq.data.sequences import write_video  # noqa: E402
from handuq.demo.layout import DemoLayout, eval_dataset, load_curves, load_predictions  # noqa: E402
from handuq.demo.presets import MAIN_HEADS, RECOMMENDED, VARIANTS  # noqa: E402
from handuq.evaluation.plots import (  # noqa: E402
    plot_calibration,
    plot_error_uncertainty_histogram,
    plot_pck,
    plot_sparsification,
)
from handuq.fileio import atomic_path  # noqa: E402
from handuq.geometry import (  # noqa: E402
    default_intrinsics,
    project_covariance,
    project_points,
)
from handuq.inference.overlay import ellipse_polygon, far_first_triangles  # noqa: E402
from handuq.inference.track_output import draw_frame  # noqa: E402
from handuq.inference.tracker import TrackedHand  # noqa: E402
from handuq.inference.video import open_frames  # noqa: E402
from handuq.models import load_model  # noqa: E402
from handuq.topology import BONES, JOINT_NAMES  # noqa: E402

__all__ = [
    "crop_intrinsics",
    "make_figures",
    "plot_video_track",
    "qualitative_panel",
    "sampled_skeletons",
    "write_overlay",
]

_LABELS = {v.name: v.display for v in VARIANTS}
# the sampled-skeleton figure's: skeletons of Diagonal and the tree, whole hands of MANO's own
SAMPLED_VARIANTS = ("diagonal", RECOMMENDED, "mano_tangent")
_MESH_DRAW_ALPHA = 0.05  # each drawn mesh's fill: where many draws agree the colour is dense
GIF_SECONDS = 3.0  # the overlay GIF's length
GIF_WIDTH_PX = 320
GIF_STEP = 2  # every second frame of the video
GIF_COLOURS = 64  # one palette for every frame, without dithering (a third smaller)


def _curves(layout: DemoLayout, names: Sequence[str]) -> dict[str, dict[str, np.ndarray]]:
    return {
        _LABELS.get(name, name): load_curves(layout, name)
        for name in names
        if layout.curves(name).is_file()
    }


def crop_intrinsics(crop_size: int) -> torch.Tensor:
    """The model's crop camera: HaMeR's focal scaled to the crop, centred principal point."""
    return default_intrinsics(torch.tensor([crop_size, crop_size], dtype=torch.float64))


def _crop_rgb(img: torch.Tensor) -> np.ndarray:
    rgb = img.permute(1, 2, 0).numpy() * IMAGE_STD + IMAGE_MEAN
    return np.clip(rgb, 0.0, 1.0)


def _draw_skeleton(ax, joints_px: np.ndarray, colour: str, **style: object) -> None:  # noqa: ANN001
    """The bones of ``joints_px (21, 2)``; ``style``: matplotlib line options."""
    style = {"linewidth": 1.2, **style}
    for parent, child in BONES:
        ax.plot(*joints_px[[parent, child]].T, color=colour, **style)


@torch.no_grad()
def qualitative_panel(out: Path, samples: Sequence[int], path: Path) -> Path | None:
    """Draw the panel for held-out ``samples`` with each variant of :data:`MAIN_HEADS`."""
    layout = DemoLayout(out)
    checkpoints = [(n, layout.checkpoint(n)) for n in MAIN_HEADS]
    checkpoints = [(n, c) for n, c in checkpoints if c.is_file()]
    if not checkpoints or not samples:
        return None
    models = {name: load_model(ckpt).eval() for name, ckpt in checkpoints}
    crop = next(iter(models.values())).crop_size
    dataset = eval_dataset(layout.data, crop)
    K = crop_intrinsics(crop)
    columns = 2 + len(models)
    figure, axes = plt.subplots(
        len(samples), columns, figsize=(2.6 * columns, 2.6 * len(samples)), squeeze=False
    )
    for row, index in enumerate(samples):
        sample = dataset[index]
        image = _crop_rgb(sample["img"])
        img = sample["img"][None]
        ax = axes[row, 0]
        ax.imshow(image)
        ax.set_title(f"held-out #{index}", fontsize=8)
        gt = sample["joints_2d_crop"].numpy()
        _draw_skeleton(ax, (gt + 0.5) * crop - 0.5, "white")
        sigmas, errors = {}, {}
        predictions = {name: model(img) for name, model in models.items()}
        sigma_max = 1e-9
        for name, output in predictions.items():
            cov = output.distribution.joint_covariance[0].double()
            sigmas[name] = 1e3 * torch.sqrt(torch.diagonal(cov, dim1=-2, dim2=-1).sum(-1)).numpy()
            sigma_max = max(sigma_max, float(sigmas[name].max()))
            pred = output.joints_m[0].double().numpy()
            truth = sample["joints_m"].double().numpy()
            errors[name] = 1e3 * np.linalg.norm((pred - pred[0]) - (truth - truth[0]), axis=-1)
        norm = Normalize(vmin=0.0, vmax=sigma_max)
        for column, (name, output) in enumerate(predictions.items(), start=1):
            ax = axes[row, column]
            ax.imshow(image)
            points = (output.joints_m[0] + output.cam_t[0]).double()
            joints_px = project_points(points, K).numpy()
            cov_2d = project_covariance(points, output.distribution.joint_covariance[0].double(), K)
            _draw_skeleton(ax, joints_px, "black")
            colours = plt.cm.plasma(norm(sigmas[name]))
            for joint in range(len(JOINT_NAMES)):
                outline = ellipse_polygon(joints_px[joint], cov_2d[joint].numpy(), 0.95)
                ax.add_patch(Polygon(outline, closed=True, fill=False, edgecolor=colours[joint]))
            ax.set_xlim(-0.5, crop - 0.5)
            ax.set_ylim(crop - 0.5, -0.5)
            ax.set_title(_LABELS.get(name, name), fontsize=8)
        ax = axes[row, -1]
        for column, name in enumerate(predictions):
            ax.scatter(errors[name][1:], sigmas[name][1:], s=8, color=f"C{column}", label=name)
        ax.set_xlabel("error (mm)", fontsize=7)
        ax.set_ylabel("sigma (mm)", fontsize=7)
        ax.tick_params(labelsize=6)
        if row == 0:
            ax.legend(fontsize=6)
        for ax in axes[row, :-1]:
            ax.set_axis_off()
    figure.colorbar(
        plt.cm.ScalarMappable(norm=Normalize(0, 1), cmap="plasma"),
        ax=axes[:, 1:-1].ravel().tolist(),
        label="sigma / row max",
        shrink=0.6,
    )
    with atomic_path(path) as tmp:
        figure.savefig(tmp, format="png", dpi=110, bbox_inches="tight")
    plt.close(figure)
    return path


@torch.no_grad()
def sampled_skeletons(
    out: Path, index: int, path: Path, variants: Sequence[str] = SAMPLED_VARIANTS, count: int = 20
) -> Path | None:
    """Draw ``count`` skeletons sampled from each of ``variants`` for held-out hand ``index``
    (orange), projected on its crop over the ground truth (white), with the mean prediction
    (black) on top. A head whose draws are hands (``covers_vertices``) draws whole MANO hands:
    each draw's mesh filled faintly (blue) under its skeleton."""
    layout = DemoLayout(out)
    names = [n for n in variants if layout.checkpoint(n).is_file()]
    if not names:
        return None
    figure, axes = plt.subplots(1, len(names), figsize=(4.6 * len(names), 4.8), squeeze=False)
    for ax, name in zip(axes[0], names, strict=True):
        model = load_model(layout.checkpoint(name)).eval()
        crop = model.crop_size
        sample = eval_dataset(layout.data, crop)[index]
        K = crop_intrinsics(crop)
        output = model(sample["img"][None])
        generator = torch.Generator().manual_seed(index)
        distribution = output.distribution.to(torch.float64)
        offset = output.cam_t[0].double()
        ax.imshow(_crop_rgb(sample["img"]))
        _draw_skeleton(ax, (sample["joints_2d_crop"].numpy() + 0.5) * crop - 0.5, "white")
        hands = model.uncertainty_head.readout.covers_vertices
        if hands:  # whole hands: every draw's mesh, far triangles first
            draws, meshes = distribution.hands((count,), generator=generator)
            faces = model.hand_layer.faces.cpu().numpy()
            for mesh in meshes[:, 0]:
                _draw_mesh(ax, project_points(mesh + offset, K).numpy(), (mesh + offset)[:, 2]
                           .numpy(), faces)  # fmt: skip
        else:
            draws = distribution.rsample((count,), generator=generator)
        for draw in draws[:, 0]:
            joints_px = project_points(draw + offset, K).numpy()
            _draw_skeleton(ax, joints_px, "tab:orange", linewidth=0.6, alpha=0.5)
        mean_px = project_points(output.joints_m[0].double() + offset, K).numpy()
        _draw_skeleton(ax, mean_px, "black", linewidth=2.2, zorder=4)
        ax.set_xlim(-0.5, crop - 0.5)
        ax.set_ylim(crop - 0.5, -0.5)
        what = "hands (MANO)" if hands else "draws"
        ax.set_title(f"{_LABELS.get(name, name)}: {count} {what}", fontsize=8)
        ax.set_axis_off()
    with atomic_path(path) as tmp:
        figure.savefig(tmp, format="png", dpi=150, bbox_inches="tight")
    plt.close(figure)
    return path


def _draw_mesh(ax, vertices_px: np.ndarray, depth_m: np.ndarray, faces: np.ndarray) -> None:  # noqa: ANN001
    """One drawn hand's mesh, filled faintly, far triangles first."""
    triangles, _ = far_first_triangles(vertices_px, depth_m, faces)
    ax.add_collection(PolyCollection(
        triangles, facecolors="tab:blue", edgecolors="none", alpha=_MESH_DRAW_ALPHA, zorder=1
    ))  # fmt: skip


def _shade(ax, frames: np.ndarray, flags: np.ndarray, **style: object) -> None:  # noqa: ANN001
    """Shade each run of consecutive ``frames`` where ``flags`` holds (matplotlib options)."""
    on = np.flatnonzero(flags)
    if not len(on):
        return
    for run in np.split(on, np.flatnonzero(np.diff(on) != 1) + 1):
        ax.axvspan(frames[run[0]] - 0.5, frames[run[-1]] + 0.5, linewidth=0, **style)


def plot_video_track(trace: dict[str, Any], path: Path) -> Path:
    """One held-out track (:meth:`handuq.demo.video.TrackTrace.to_dict`): its RR error and
    predicted sigma (mm) per frame, per-frame output against the fused one, with the
    corrupted frames shaded (the occluded ones darker)."""
    frames = np.asarray(trace["frames"])
    figure, axes = plt.subplots(2, 1, figsize=(7.5, 4.6), sharex=True)
    outputs = (("per_frame", "per frame", "tab:grey"), ("fused", trace["method"], "tab:blue"))
    for ax, key, label in ((axes[0], "error_mm", "RR error (mm)"),
                           (axes[1], "sigma_mm", "predicted sigma (mm)")):  # fmt: skip
        _shade(ax, frames, np.asarray(trace["corrupted"]), color="tab:orange", alpha=0.15)
        _shade(ax, frames, np.asarray(trace["occluded"]), color="tab:orange", alpha=0.2)
        for output, name, colour in outputs:
            ax.plot(frames, trace[key][output], color=colour, linewidth=1.2, label=name)
        ax.set_ylabel(label, fontsize=8)
        ax.tick_params(labelsize=7)
    for ax in axes:
        ax.set_ylim(bottom=0.0)
    axes[0].legend(fontsize=7, loc="upper right")
    axes[0].set_title(
        f"held-out video {trace['video']}, track #{trace['track_id']} (shaded: corrupted, "
        "darker: occluded)", fontsize=8,
    )  # fmt: skip
    axes[1].set_xlabel("frame", fontsize=8)
    with atomic_path(path) as tmp:
        figure.savefig(tmp, format="png", dpi=120, bbox_inches="tight")
    plt.close(figure)
    return path


def _gif_frame(rgb: np.ndarray) -> Image.Image:
    height, width = rgb.shape[:2]
    size = (GIF_WIDTH_PX, max(1, round(height * GIF_WIDTH_PX / width)))
    return Image.fromarray(rgb).resize(size, Image.Resampling.LANCZOS)


def _save_gif(frames: list[Image.Image], path: Path, duration_ms: int) -> None:
    """``frames`` as a looping GIF with one palette of :data:`GIF_COLOURS` colours drawn from
    ten of them (the others mapped onto it without dithering)."""
    sample = frames[:: max(1, len(frames) // 10)]
    mosaic = Image.fromarray(np.concatenate([np.asarray(frame) for frame in sample]))
    palette = mosaic.quantize(colors=GIF_COLOURS)
    indexed = [frame.quantize(palette=palette, dither=Image.Dither.NONE) for frame in frames]
    with atomic_path(path) as tmp:
        indexed[0].save(tmp, format="GIF", save_all=True, append_images=indexed[1:],
                        duration=duration_ms, loop=0)  # fmt: skip


def write_overlay(
    video: Path, hands: Sequence[list[TrackedHand]], mp4_path: Path, gif_path: Path
) -> None:
    """``video`` with ``hands[i]`` drawn on frame ``i`` (each hand's skeleton and 95 %
    ellipses, its id and side: :func:`~handuq.inference.track_output.draw_frame`), as H.264
    at ``mp4_path`` and its first :data:`GIF_SECONDS` at :data:`GIF_WIDTH_PX` px wide, every
    :data:`GIF_STEP`-th frame, as a looping GIF at ``gif_path``."""
    gif: list[Image.Image] = []
    with open_frames(video) as source:

        def drawn() -> Iterator[np.ndarray]:
            for frame in source:
                now = hands[frame.index]
                rgb = draw_frame(frame.rgb, now, {h.track_id: h.is_right for h in now})
                if frame.index < GIF_SECONDS * source.fps and frame.index % GIF_STEP == 0:
                    gif.append(_gif_frame(rgb))
                yield rgb

        write_video(mp4_path, drawn(), round(source.fps), source.width, source.height)
        _save_gif(gif, gif_path, round(1000.0 * GIF_STEP / source.fps))


def _pick_samples(layout: DemoLayout, count: int) -> list[int]:
    """The most corrupted held-out hands and some clean ones (side labels of the data)."""
    try:
        arrays = load_predictions(layout, RECOMMENDED)
    except FileNotFoundError:
        return list(range(count))
    severity = arrays.get("extra_severity")
    if severity is None:
        return list(range(count))
    order = np.argsort(-severity, kind="stable")
    hard = order[: (count + 1) // 2].tolist()
    easy = order[::-1][: count // 2].tolist()
    return [int(i) for i in hard + easy]


def make_figures(out: Path, qualitative: int = 4) -> dict[str, str]:
    """Write every figure under ``OUT/figures``; returns ``{title: path relative to OUT}``."""
    layout = DemoLayout(out)
    folder = layout.figures
    folder.mkdir(parents=True, exist_ok=True)
    made: dict[str, str] = {}

    def record(title: str, path: Path) -> None:
        made[title] = str(path.relative_to(out))

    main = _curves(layout, MAIN_HEADS)
    if main:
        plot_sparsification(main, folder / "sparsification.png")
        record("Sparsification curves (oracles dashed)", folder / "sparsification.png")
    ablation = _curves(layout, ("ours_wo_linear", "ours"))
    if ablation:
        plot_sparsification(ablation, folder / "sparsification_ablation.png")
        record("Sparsification: with and without W", folder / "sparsification_ablation.png")
    for name in MAIN_HEADS:
        curves = _curves(layout, (name,))
        if curves:
            path = folder / f"histogram_{name}.png"
            plot_error_uncertainty_histogram(next(iter(curves.values())), path, _LABELS[name])
            record(f"Error against uncertainty: {_LABELS[name]}", path)
    calibration = _curves(layout, (*MAIN_HEADS, "ours_wo_linear", "ours_exact_nll"))
    if calibration:
        plot_calibration(calibration, folder / "calibration.png")
        record("Calibration before recalibration", folder / "calibration.png")
    pose = _curves(layout, ("deterministic", *MAIN_HEADS))
    if pose:
        plot_pck(pose, folder / "pck.png")
        record("PCK curves", folder / "pck.png")
    picked = _pick_samples(layout, qualitative)
    panel = qualitative_panel(out, picked, folder / "qualitative.png")
    if panel is not None:
        record("Qualitative results: ellipses are 95 % regions", panel)
    skeletons = sampled_skeletons(out, picked[0] if picked else 0, folder / "sampled_skeletons.png")
    if skeletons is not None:
        record("Skeletons sampled from the full covariance (hardest held-out hand)", skeletons)
    return made
