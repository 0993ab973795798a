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
everything is written into a hidden sibling folder ``.OUT.partial-PID`` that is renamed onto
``OUT`` at the end and removed on any error or stop signal (:mod:`handuq.signals`). Memory does
not grow with the number of samples: the labels are streamed to the JSON files chunk by chunk.
"""

from __future__ import annotations

import contextlib
import io
import os
import shutil
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from PIL import Image
from scipy.spatial.transform import Rotation

from handuq import signals
from handuq.data.corruption import (
    apply_corruption,
    joint_visibility,
    sample_corruption,
    tissue_tolerance,
)
from handuq.data.output_folder import (
    check_free_space,
    check_new_folder,
    partial_folder,
    remove_stale_partials,
)
from handuq.data.render import SKIN_TONES_RGB, procedural_background, render_mesh
from handuq.data.scenes import DEFAULT_SCENE, SCENE_RANGES, SceneConfig
from handuq.data.workers import in_processes
from handuq.errors import InputError
from handuq.fileio import json_bytes
from handuq.geometry import project_points
from handuq.hand.mano_io import ManoData
from handuq.topology import NUM_BETAS

__all__ = [
    "MAX_SIZE_PX",
    "MIN_SIZE_PX",
    "NUM_PCA",
    "PCA_STD",
    "SCENE_RANGES",
    "SceneConfig",
    "SynthSample",
    "estimated_bytes",
    "generate_dataset",
    "remove_stale_partials",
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
MIN_SIZE_PX = 32
MAX_SIZE_PX = 2048  # the renderer holds about 100 bytes per pixel of each image in flight
# Lower bounds of a sample's size on disk (measured: 27 kB of JSON labels; JPEGs of 0.27 bytes
# per pixel at 512 px, more at smaller sizes), so that only a run that cannot fit is refused.
LABEL_BYTES_PER_SAMPLE = 25_000
JPEG_BYTES_PER_PIXEL = 0.25
SPLIT_CODES = {"training": 0, "evaluation": 1}
_WORKER: dict = {}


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


@dataclass(frozen=True)
class _Job:
    """What the chunks of one run share; ``root`` is the hidden folder being written, ``out``
    the folder it becomes."""

    seed: int
    n_train: int
    n_eval: int
    size_px: int
    root: Path
    out: Path
    scene: SceneConfig

    def splits(self) -> list[tuple[str, int]]:
        """``(split, number of samples)`` of the splits with samples."""
        return [(s, n) for s, n in (("training", self.n_train), ("evaluation", self.n_eval)) if n]

    def chunks(self) -> Iterator[tuple[str, int, int]]:
        """``(split, start, stop)`` of every chunk, in the order of the output files."""
        for split, n in self.splits():
            for start in range(0, n, CHUNK):
                yield split, start, min(start + CHUNK, n)

    def num_chunks(self) -> int:
        return sum(-(-n // CHUNK) for _, n in self.splits())


def _load_layer(mano: ManoData) -> None:
    """Build the hand layer once per process."""
    import torch

    from handuq.hand import HandLayer

    torch.set_num_threads(1)
    _WORKER["mano"] = mano
    _WORKER["layer"] = HandLayer(mano, flat_hand_mean=True)


def _worker_init(mano: ManoData) -> None:
    """Start a rendering process: the stop-signal policy of pool workers (the main process
    alone acts on a stop signal and ends its workers), then the hand layer."""
    signals.pool_worker_init()
    _load_layer(mano)


def _render_chunk(job: _Job, split: str, start: int, stop: int) -> list[dict]:
    """Render samples ``start..stop`` of ``split``; write JPEGs; return the annotations."""
    rngs = [np.random.default_rng([job.seed, SPLIT_CODES[split], i]) for i in range(start, stop)]
    rendered = render_scenes(_WORKER["layer"], _WORKER["mano"], rngs, job.size_px, job.scene)
    records = []
    for k, (image, record) in enumerate(rendered):
        buffer = io.BytesIO()
        Image.fromarray(image).save(buffer, format="JPEG", quality=JPEG_QUALITY)
        # Plain write: the whole output folder is renamed into place at the end (atomic).
        path = job.root / split / "rgb" / f"{start + k:08d}.jpg"
        try:
            path.write_bytes(buffer.getvalue())
        except OSError as error:
            raise _naming(error, path) from error
        record.pop("hand_pose")
        records.append(record)
    return records


def _naming(error: OSError, path: Path) -> OSError:
    """``error`` naming ``path``: a failed write (a full disk) names no file of its own."""
    return OSError(error.errno, error.strerror or str(error), str(path))


def _round(array: np.ndarray) -> np.ndarray:
    return np.round(np.asarray(array, dtype=np.float64), 7)


_LABEL_FILES = ("xyz", "K", "mano", "verts", "scale")  # OUT/{split}_{name}.json
_SIDE_KEYS = ("visibility", "severity", "corruption")  # entries of OUT/{split}_synth.json


def _label_rows(records: list[dict]) -> dict[str, object]:
    """One chunk's rows of every label file and side-file entry."""
    xyz = _round(np.stack([r["xyz"] for r in records]))
    corruption = [r["corruption"] for r in records]
    return {
        "xyz": xyz,
        "K": _round(np.stack([r["K"] for r in records])),
        "mano": _round(np.stack([r["mano"] for r in records])),
        "verts": _round(np.stack([r["verts"] for r in records])),
        "scale": _round(np.linalg.norm(xyz[:, 10] - xyz[:, 9], axis=1)),
        "visibility": np.stack([r["visibility"] for r in records]).astype(np.int64),
        "severity": np.array([c["severity"] for c in corruption]),
        "corruption": corruption,
    }


def _first_null(rows: object) -> int:
    """The index of the first of ``rows`` that JSON would write with a ``null``."""
    return next(i for i, row in enumerate(rows) if b"null" in json_bytes(row))


class _SplitLabels:
    """The JSON files of one split, written chunk by chunk (so memory does not grow with the
    number of samples): each is a JSON array of the samples, byte for byte what writing the
    whole array at once gives; the side file is assembled from its entries' parts at the end.
    A write error names the output file it was for."""

    def __init__(self, root: Path, out: Path, split: str, stack: contextlib.ExitStack) -> None:
        self.root, self.out, self.split = root, out, split
        self.paths = {name: root / f"{split}_{name}.json" for name in _LABEL_FILES}
        self.paths.update({name: root / f".{split}_{name}.part" for name in _SIDE_KEYS})
        self.handles = {name: stack.enter_context(open(p, "wb")) for name, p in self.paths.items()}
        self.empty = True

    @property
    def side_path(self) -> Path:
        return self.root / f"{self.split}_synth.json"

    def _file(self, name: str) -> Path:
        """The file (in the hidden folder) that the rows or entry ``name`` end up in."""
        return self.paths[name] if name in _LABEL_FILES else self.side_path

    def _write(self, name: str, data: bytes) -> None:
        try:
            self.handles[name].write(data)
            self.handles[name].flush()
        except OSError as error:
            raise _naming(error, self._file(name)) from error

    def add(self, records: list[dict], start: int) -> None:
        """Append the samples ``start, start + 1, ...`` (``records``) to every file; a NaN or an
        infinity (which JSON would hold as ``null``) is refused, naming the file and sample."""
        for name, rows in _label_rows(records).items():
            data = json_bytes(rows)
            if b"null" in data:
                raise InputError(
                    self.out / self._file(name).name,
                    f"{name}: a NaN or infinite value (the scene options overflowed?); nothing "
                    "written",
                    start + _first_null(rows),
                )
            self._write(name, (b"[" if self.empty else b",") + data[1:-1])
        self.empty = False

    def finish(self, scene: SceneConfig) -> None:
        """Close every array and write ``{split}_synth.json`` (its parts are removed)."""
        for name in self.paths:
            self._write(name, b"]")
            self.handles[name].close()
        try:
            with open(self.side_path, "wb") as side:
                for separator, name in zip((b'{"', b',"', b',"'), _SIDE_KEYS, strict=True):
                    side.write(separator + name.encode() + b'":')
                    with open(self.paths[name], "rb") as part:
                        shutil.copyfileobj(part, side)
                    self.paths[name].unlink()
                side.write(b',"scene":' + json_bytes(asdict(scene)) + b"}")
        except OSError as error:
            raise _naming(error, self.side_path) from error


def _write_labels(
    job: _Job, chunks: Iterator[list[dict]], progress: Callable[[int], None] | None
) -> None:
    """Stream the rendered ``chunks`` (in :meth:`_Job.chunks` order) into the label files."""
    with contextlib.ExitStack() as stack:
        labels = {split: _SplitLabels(job.root, job.out, split, stack) for split, _ in job.splits()}
        for (split, start, stop), records in zip(job.chunks(), chunks, strict=True):
            labels[split].add(records, start)
            if progress is not None:
                progress(stop - start)
        for split_labels in labels.values():
            split_labels.finish(job.scene)


def estimated_bytes(n_samples: int, size_px: int) -> int:
    """At least the disk space (bytes) that ``n_samples`` samples of ``size_px`` take: their
    JSON labels and JPEGs (:data:`LABEL_BYTES_PER_SAMPLE`, :data:`JPEG_BYTES_PER_PIXEL`)."""
    return int(n_samples * (LABEL_BYTES_PER_SAMPLE + JPEG_BYTES_PER_PIXEL * size_px**2))


def _check_request(out: Path, n_train: int, n_eval: int, seed: int, size_px: int) -> None:
    """The checks that cost nothing, before anything is loaded or created."""
    check_new_folder(out)
    if n_train < 0 or n_eval < 0 or n_train + n_eval == 0:
        raise InputError(
            out, f"need n_train, n_eval >= 0 and at least one sample, got {n_train}, {n_eval}"
        )
    if not MIN_SIZE_PX <= size_px <= MAX_SIZE_PX:
        raise InputError(
            out, f"the image size must be in [{MIN_SIZE_PX}, {MAX_SIZE_PX}] px, got {size_px}"
        )
    if seed < 0:
        raise InputError(out, f"the seed must be >= 0, got {seed}")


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

    ``out`` must not exist or be an empty folder, on a file system with room for the samples
    (:func:`estimated_bytes`). ``mano``: a MANO ``.pkl`` / ``.npz`` (``None``: the embedded
    procedural hand). ``workers``: processes to render with (no more than there are chunks of
    :data:`CHUNK` samples). ``progress`` is called after each chunk with the number of samples
    it finished (the calls add up to ``n_train + n_eval``). ``scene``: the view, pose and
    corruption distributions. An :class:`OSError` names the file of ``out`` it was for, not
    the hidden folder's. Returns ``out``.
    """
    out = Path(out)
    _check_request(out, n_train, n_eval, seed, size_px)
    with partial_folder(out) as tmp:
        n_samples = n_train + n_eval
        need = estimated_bytes(n_samples, size_px)
        check_free_space(out, tmp, need, f"{n_samples} samples of {size_px} px")
        from handuq.hand import load_mano, procedural_mano

        mano_data = procedural_mano() if mano is None else load_mano(mano)
        job = _Job(seed, n_train, n_eval, size_px, tmp, out, scene)
        for split, _ in job.splits():
            (tmp / split / "rgb").mkdir(parents=True)
        with contextlib.closing(_rendered(job, workers, mano_data)) as chunks:
            _write_labels(job, chunks, progress)
    return out


def _rendered(job: _Job, workers: int, mano: ManoData) -> Iterator[list[dict]]:
    """Every chunk's annotations, in order, rendered here or in ``workers`` processes."""
    workers = min(workers, job.num_chunks())
    if workers <= 1:
        return _render_here(job, mano)
    return _render_in_processes(job, workers, mano)


def _render_here(job: _Job, mano: ManoData) -> Iterator[list[dict]]:
    import torch

    threads = torch.get_num_threads()
    try:
        _load_layer(mano)
        for chunk in job.chunks():
            yield _render_chunk(job, *chunk)
    finally:
        torch.set_num_threads(threads)
        _WORKER.clear()


def _render_in_processes(job: _Job, workers: int, mano: ManoData) -> Iterator[list[dict]]:
    """Every chunk's annotations, in order, rendered by ``workers`` processes
    (:func:`handuq.data.workers.in_processes`)."""
    return in_processes(_render_chunk, job, list(job.chunks()), workers, _worker_init, (mano,))
