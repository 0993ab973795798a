"""Synthetic hands in FreiHAND's layout: posed MANO-format meshes rendered on the CPU.

Each sample draws, from its own seed ``(seed, split, index)``:

* a pose from a correlated prior in the PCA space of the hand model: coefficients
  ``c_k ~ N(0, (s_k / |row_k|)^2)`` on the first :data:`NUM_PCA` rows of ``hands_components``,
  where ``s_k = 1.2 * 0.75^k`` rad (:data:`PCA_STD`, times ``SceneConfig.pose_scale``) is
  the size of component ``k``'s contribution (dividing by the row norm makes this hold for
  orthonormal and for scaled bases alike), so fingers move together as in MANO's scans, plus
  a little independent per-joint noise (:data:`POSE_NOISE_RAD`):
  ``hand_pose = hands_mean + c @ rows + noise``;
* shape ``betas ~ N(0, 1)`` (clipped to +-2.5); a FreiHAND-like global rotation
  (:func:`sample_orientation`: fingers up and palm to the camera, tilted, turned in the
  image plane, seen from the back in 30 % of the samples);
* intrinsics ``f = size * U(1.8, 2.6)`` px, principal point near the centre, and a camera
  distance that makes the hand span 45-80 % of the image, its centre a few pixels off-centre;
* skin tone, light direction, a textured background and an aleatoric corruption
  (:mod:`handuq.data.corruption`) with its severity and per-joint visibility.

:class:`SceneConfig` sets the size of the pose prior, the range of views, the share of
clean images and the occluders' size; its defaults are the distributions above. Narrower
settings make easier data (``benchmarks/probe_learnability.py`` measures how much each one
costs a small learner).

Output (FreiHAND v2 names, ``split`` = ``training`` / ``evaluation``)::

    OUT/{split}_xyz.json     (N, 21, 3) joints, m, OpenCV camera frame, OpenPose order
    OUT/{split}_K.json       (N, 3, 3)
    OUT/{split}_mano.json    (N, 1, 61): 48 pose (relative to hands_mean, FreiHAND's
                             flat_hand_mean=False convention), 10 shape, 3 translation
    OUT/{split}_verts.json   (N, 778, 3)
    OUT/{split}_scale.json   (N,) length of the middle finger's MCP-PIP bone, m
    OUT/{split}_synth.json   {"visibility": (N, 21), "severity": (N,), "corruption": [...],
                             "scene": the SceneConfig's fields}
    OUT/{split}/rgb/%08d.jpg

Deterministic: the same arguments give the same bytes, whatever ``workers`` (samples are
processed in fixed chunks, each from its own seed; JPEGs by PIL at a fixed quality). Atomic:
everything is written into a hidden sibling folder that is renamed onto ``OUT`` at the end.
"""

from __future__ import annotations

import io
import multiprocessing
import os
import shutil
from collections.abc import Callable
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np
from PIL import Image
from scipy.spatial.transform import Rotation

from handuq.data.corruption import (
    apply_corruption,
    joint_visibility,
    sample_corruption,
    tissue_tolerance,
)
from handuq.data.render import SKIN_TONES_RGB, procedural_background, render_mesh
from handuq.errors import InputError
from handuq.fileio import write_json
from handuq.geometry import project_points
from handuq.hand.mano_io import ManoData
from handuq.topology import NUM_BETAS

__all__ = [
    "NUM_PCA",
    "PCA_STD",
    "SceneConfig",
    "SynthSample",
    "generate_dataset",
    "render_scenes",
    "sample_orientation",
    "scene_joints",
    "sample_parameters",
]

NUM_PCA = 12
PCA_STD = 1.2 * 0.75 ** np.arange(NUM_PCA)  # rad, norm of each component's 45-d contribution
POSE_NOISE_RAD = 0.05
# The hand model's frame (fingers along -x, palm normal -y, thumb +z) to the camera's (OpenCV):
# fingers up (-y), palm facing the camera (-z), thumb to the image's right.
CANONICAL_VIEW = Rotation.from_matrix([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
CHUNK = 32
JPEG_QUALITY = 92
SPLIT_CODES = {"training": 0, "evaluation": 1}
_WORKER: dict = {}


@dataclass(frozen=True)
class SceneConfig:
    """What the generator draws besides the hand itself (defaults: FreiHAND-like data).

    ``pose_scale`` multiplies the pose prior's component sizes :data:`PCA_STD`;
    ``in_plane_deg``: turn about the optical axis, uniform in +-this; ``tilt_std_deg``: std of
    the tilt about a random axis in the image plane (clipped at 2.2 std); ``back_view_rate``:
    share of hands seen from the back; ``clean_fraction``: share of images without aleatoric
    corruption; ``occluder_scale``: multiplies the occluders' radii
    (:func:`handuq.data.corruption.sample_corruption`).
    """

    pose_scale: float = 1.0
    in_plane_deg: float = 90.0
    tilt_std_deg: float = 35.0
    back_view_rate: float = 0.3
    clean_fraction: float = 0.25
    occluder_scale: float = 1.0

    def __post_init__(self) -> None:
        for item in fields(self):
            if not np.isfinite(getattr(self, item.name)):
                raise ValueError(f"{item.name} must be finite, got {getattr(self, item.name)}")
        for name in ("pose_scale", "tilt_std_deg", "occluder_scale"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if not 0 <= self.in_plane_deg <= 180:
            raise ValueError(f"in_plane_deg must be in [0, 180], got {self.in_plane_deg}")
        for name in ("back_view_rate", "clean_fraction"):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"{name} must be in [0, 1], got {getattr(self, name)}")

    def describe(self) -> str:
        """The fields that differ from the defaults, ``name=value`` (``defaults`` if none)."""
        changed = [
            f"{f.name}={getattr(self, f.name):g}"
            for f in fields(self)
            if getattr(self, f.name) != f.default
        ]
        return ", ".join(changed) or "defaults"


DEFAULT_SCENE = SceneConfig()


@dataclass
class SynthSample:
    """The drawn scene of one sample (before posing)."""

    global_orient: np.ndarray  # (3,) axis-angle
    hand_pose: np.ndarray  # (45,) full axis-angle pose
    betas: np.ndarray  # (10,)
    K: np.ndarray  # (3, 3)
    fill: float  # hand extent / image size
    offset_px: np.ndarray  # (2,) hand centre offset from the principal point
    tone: np.ndarray  # (3,) skin albedo
    light_dir: np.ndarray  # (3,)


def sample_orientation(rng: np.random.Generator, scene: SceneConfig = DEFAULT_SCENE) -> np.ndarray:
    """``(3,)`` axis-angle global orientation: a FreiHAND-like view of the hand.

    ``R = R_in_plane R_tilt R_back R_canonical``; uniformly random orientations (as a first
    version had) make the view, not the articulation, the hard part of the task, which a
    small model cannot learn on a CPU budget; capture set-ups such as FreiHAND's see the hand
    from the front hemisphere too. The same draws are made whatever ``scene`` says.
    """
    heading = rng.uniform(0.0, 2.0 * np.pi)
    tilt = np.deg2rad(np.clip(rng.standard_normal(), -2.2, 2.2) * scene.tilt_std_deg)
    tilt_rot = Rotation.from_rotvec(tilt * np.array([np.cos(heading), np.sin(heading), 0.0]))
    in_plane = Rotation.from_rotvec(
        [0.0, 0.0, np.deg2rad(rng.uniform(-scene.in_plane_deg, scene.in_plane_deg))]
    )
    back = Rotation.from_rotvec([0.0, np.pi if rng.random() < scene.back_view_rate else 0.0, 0.0])
    return (in_plane * tilt_rot * back * CANONICAL_VIEW).as_rotvec()


def sample_parameters(
    rng: np.random.Generator,
    hands_components: np.ndarray,
    hands_mean: np.ndarray,
    size_px: int,
    scene: SceneConfig = DEFAULT_SCENE,
) -> SynthSample:
    """Draw one scene (see the module docstring for the distributions)."""
    rows = hands_components[:NUM_PCA]
    std = scene.pose_scale * PCA_STD
    coeffs = rng.standard_normal(NUM_PCA) * std / np.linalg.norm(rows, axis=1)
    pose = hands_mean + coeffs @ rows
    pose = pose + POSE_NOISE_RAD * rng.standard_normal(pose.shape)
    betas = np.clip(rng.standard_normal(NUM_BETAS), -2.5, 2.5)
    orient = sample_orientation(rng, scene)
    focal = size_px * rng.uniform(1.8, 2.6)
    centre = (size_px - 1) / 2.0 + rng.uniform(-0.03, 0.03, 2) * size_px
    K = np.array([[focal, 0.0, centre[0]], [0.0, focal, centre[1]], [0.0, 0.0, 1.0]])
    tone = SKIN_TONES_RGB[rng.integers(0, len(SKIN_TONES_RGB))] * rng.uniform(0.92, 1.08, 3)
    light = np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), -rng.uniform(0.3, 1.5)])
    return SynthSample(
        global_orient=orient,
        hand_pose=pose,
        betas=betas,
        K=K,
        fill=float(rng.uniform(0.45, 0.8)),
        offset_px=rng.uniform(-0.06, 0.06, 2) * size_px,
        tone=np.clip(tone, 0.0, 1.0),
        light_dir=light,
    )


def _place(scene: SynthSample, vertices_m: np.ndarray, size_px: int) -> np.ndarray:
    """Translation ``(3,)`` putting the mesh centre on the ray through the chosen pixel."""
    centre = vertices_m.mean(0)
    extent = max(np.ptp(vertices_m[:, 0]), np.ptp(vertices_m[:, 1]), 1e-3)
    depth = scene.K[0, 0] * extent / (scene.fill * size_px)
    pixel = np.array([scene.K[0, 2] + scene.offset_px[0], scene.K[1, 2] + scene.offset_px[1], 1.0])
    return depth * np.linalg.solve(scene.K, pixel) - centre


def _worker_init(mano: ManoData) -> None:
    """Build the hand layer once per process."""
    import torch

    from handuq.hand import HandLayer

    torch.set_num_threads(1)
    _WORKER["mano"] = mano
    _WORKER["layer"] = HandLayer(mano, flat_hand_mean=True)


def _posed_scenes(
    layer: object,
    mano: ManoData,
    rngs: list[np.random.Generator],
    size_px: int,
    config: SceneConfig,
) -> tuple[list[SynthSample], np.ndarray, np.ndarray, np.ndarray]:
    """Draw each generator's scene and pose it: scenes, ``joints (N, 21, 3)``,
    ``vertices (N, 778, 3)`` placed in the camera frame and the placing translations
    ``(N, 3)`` (float64, metres)."""
    import torch

    scenes = [
        sample_parameters(rng, mano.hands_components, mano.hands_mean, size_px, config)
        for rng in rngs
    ]
    with torch.no_grad():
        out = layer.forward_axis_angle(  # type: ignore[attr-defined]
            torch.tensor(np.stack([s.global_orient for s in scenes]), dtype=torch.float32),
            torch.tensor(np.stack([s.hand_pose for s in scenes]), dtype=torch.float32),
            torch.tensor(np.stack([s.betas for s in scenes]), dtype=torch.float32),
        )
    joints = out.joints_m.double().numpy()
    verts = out.vertices_m.double().numpy()
    trans = np.stack([_place(scene, v, size_px) for scene, v in zip(scenes, verts, strict=True)])
    return scenes, joints + trans[:, None], verts + trans[:, None], trans


def scene_joints(
    layer: object,
    mano: ManoData,
    rngs: list[np.random.Generator],
    size_px: int,
    config: SceneConfig,
) -> np.ndarray:
    """``(N, 21, 3)`` camera-frame joints (m) of the samples the generators would render,
    without rendering them (what :func:`render_scenes` labels them with)."""
    return _posed_scenes(layer, mano, rngs, size_px, config)[1]


def render_scenes(
    layer: object,
    mano: ManoData,
    rngs: list[np.random.Generator],
    size_px: int,
    config: SceneConfig,
) -> list[tuple[np.ndarray, dict]]:
    """Draw and render one sample per generator: ``(image (S, S, 3) uint8, record)`` each.

    ``layer`` is a :class:`handuq.hand.HandLayer` over ``mano`` (``flat_hand_mean=True``).
    The record holds ``xyz (21, 3)``, ``K (3, 3)``, ``mano (1, 61)`` (FreiHAND's layout),
    ``verts (778, 3)``, ``visibility (21,)``, ``corruption`` (its summary) and the full
    articulated ``hand_pose (45,)``. Every generator makes the same draws in the same order
    whatever ``config`` says, so a sample's seed fixes it.
    """
    faces = np.asarray(mano.f, dtype=np.int64)
    scenes, all_joints, all_verts, all_trans = _posed_scenes(layer, mano, rngs, size_px, config)
    rendered = []
    posed = zip(rngs, scenes, all_joints, all_verts, all_trans, strict=True)
    for rng, scene, joints, verts, trans in posed:
        joints_2d = project_points(joints, scene.K)
        background = procedural_background(rng, (size_px, size_px))
        albedo = np.clip(scene.tone * (1.0 + 0.04 * rng.standard_normal((len(verts), 1))), 0, 1)
        image, raster = render_mesh(verts, faces, scene.K, background, albedo, scene.light_dir)
        corruption = sample_corruption(
            rng, size_px, clean_fraction=config.clean_fraction, occluder_scale=config.occluder_scale
        )
        image, occluders = apply_corruption(image, corruption, joints_2d, rng)
        tolerance = tissue_tolerance(joints, verts)
        visibility = joint_visibility(joints, joints_2d, raster.depth_m, occluders, tolerance)
        record = {
            "xyz": joints,
            "K": scene.K,
            "mano": np.concatenate(
                [scene.global_orient, scene.hand_pose - mano.hands_mean, scene.betas, trans]
            )[None],
            "verts": verts,
            "visibility": visibility,
            "corruption": corruption.summary(),
            "hand_pose": scene.hand_pose,
        }
        rendered.append((np.rint(image * 255.0).astype(np.uint8), record))
    return rendered


def _render_chunk(task: tuple[int, str, int, int, int, str, SceneConfig]) -> list[dict]:
    """Render samples ``start..stop`` of ``split``; write JPEGs; return the annotations."""
    seed, split, start, stop, size_px, image_dir, config = task
    rngs = [np.random.default_rng([seed, SPLIT_CODES[split], i]) for i in range(start, stop)]
    rendered = render_scenes(_WORKER["layer"], _WORKER["mano"], rngs, size_px, config)
    records = []
    for k, (image, record) in enumerate(rendered):
        buffer = io.BytesIO()
        Image.fromarray(image).save(buffer, format="JPEG", quality=JPEG_QUALITY)
        # Plain write: the whole output folder is renamed into place at the end (atomic).
        (Path(image_dir) / f"{start + k:08d}.jpg").write_bytes(buffer.getvalue())
        record.pop("hand_pose")
        records.append(record)
    return records


def _round(array: np.ndarray) -> np.ndarray:
    return np.round(np.asarray(array, dtype=np.float64), 7)


def _write_split(root: Path, split: str, records: list[dict], scene: SceneConfig) -> None:
    xyz = _round(np.stack([r["xyz"] for r in records]))
    write_json(root / f"{split}_xyz.json", xyz)
    write_json(root / f"{split}_K.json", _round(np.stack([r["K"] for r in records])))
    write_json(root / f"{split}_mano.json", _round(np.stack([r["mano"] for r in records])))
    write_json(root / f"{split}_verts.json", _round(np.stack([r["verts"] for r in records])))
    write_json(root / f"{split}_scale.json", _round(np.linalg.norm(xyz[:, 10] - xyz[:, 9], axis=1)))
    corruption = [r["corruption"] for r in records]
    side = {
        "visibility": np.stack([r["visibility"] for r in records]).astype(np.int64),
        "severity": np.array([c["severity"] for c in corruption]),
        "corruption": corruption,
        "scene": asdict(scene),
    }
    write_json(root / f"{split}_synth.json", side)


def generate_dataset(
    out: str | os.PathLike[str],
    n_train: int,
    n_eval: int = 0,
    seed: int = 0,
    size_px: int = 224,
    workers: int = 1,
    mano: str | os.PathLike[str] | None = None,
    progress: Callable[[int], None] | None = None,
    scene: SceneConfig = DEFAULT_SCENE,
) -> Path:
    """Render ``n_train`` training and ``n_eval`` evaluation samples into ``out``.

    ``out`` must not exist or be an empty folder. ``mano``: a MANO ``.pkl`` / ``.npz`` (``None``:
    the embedded procedural hand). ``progress`` is called after each chunk with the number of
    samples it finished (the calls add up to ``n_train + n_eval``). ``scene``: the view, pose
    and corruption distributions. Returns ``out``.
    """
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise InputError(out, "output folder exists and is not empty; choose a new one")
    if n_train < 0 or n_eval < 0 or n_train + n_eval == 0:
        raise InputError(
            out, f"need n_train, n_eval >= 0 and at least one sample, got {n_train}, {n_eval}"
        )
    if size_px < 32:
        raise InputError(out, f"the image size must be at least 32 px, got {size_px}")
    if seed < 0:
        raise InputError(out, f"the seed must be >= 0, got {seed}")
    from handuq.hand import load_mano, procedural_mano

    mano_data = procedural_mano() if mano is None else load_mano(mano)
    remove_stale_partials(out)
    tmp = out.parent / f"{_partial_prefix(out)}{os.getpid()}"
    try:
        if tmp.exists():
            shutil.rmtree(tmp)
        tmp.mkdir(parents=True)
    except OSError as error:
        raise InputError(out, f"cannot create the output folder ({error.strerror})") from None
    tasks = []
    for split, n in (("training", n_train), ("evaluation", n_eval)):
        image_dir = tmp / split / "rgb"
        if n:
            image_dir.mkdir(parents=True)
        tasks += [
            (seed, split, s, min(s + CHUNK, n), size_px, str(image_dir), scene)
            for s in range(0, n, CHUNK)
        ]
    try:
        results = _run_tasks(tasks, workers, mano_data, progress)
        for split in ("training", "evaluation"):
            records = [
                r
                for task, chunk in zip(tasks, results, strict=True)
                if task[1] == split
                for r in chunk
            ]
            if records:
                _write_split(tmp, split, records, scene)
        if out.exists():
            out.rmdir()
        os.replace(tmp, out)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return out


def _partial_prefix(out: Path) -> str:
    return f".{out.name}.partial-"


def remove_stale_partials(out: str | os.PathLike[str]) -> list[Path]:
    """Remove the hidden ``.OUT.partial-PID`` folders of runs whose process no longer exists
    (a run killed before it could clean up); returns what was removed."""
    out = Path(out)
    removed = []
    if not out.parent.is_dir():
        return removed
    for folder in out.parent.glob(f"{_partial_prefix(out)}*"):
        pid = folder.name.rsplit("-", 1)[-1]
        if pid.isdigit() and not _process_exists(int(pid)):
            shutil.rmtree(folder, ignore_errors=True)
            removed.append(folder)
    return removed


def _process_exists(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _run_tasks(
    tasks: list[tuple], workers: int, mano: ManoData, progress: Callable[[int], None] | None
) -> list[list[dict]]:
    if workers <= 1:
        import torch

        threads = torch.get_num_threads()
        try:
            _worker_init(mano)
            results = []
            for task in tasks:
                results.append(_render_chunk(task))
                if progress is not None:
                    progress(task[3] - task[2])
        finally:
            torch.set_num_threads(threads)
            _WORKER.clear()
        return results
    # fork (where available) shares the imported modules; spawn re-imports torch per worker.
    method = "fork" if "fork" in multiprocessing.get_all_start_methods() else "spawn"
    context = multiprocessing.get_context(method)
    results = []
    with context.Pool(workers, initializer=_worker_init, initargs=(mano,)) as pool:
        for task, chunk in zip(tasks, pool.imap(_render_chunk, tasks), strict=True):
            results.append(chunk)
            if progress is not None:
                progress(task[3] - task[2])
    return results
