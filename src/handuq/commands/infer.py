"""``handuq infer``: a checkpoint's predictions on a whole dataset, ready for ``handuq evaluate``.

Writes ``OUT/pred.json`` (the challenge format ``[xyz_list, verts_list]``, metres, in the
dataset's own convention: FreiHAND's OpenPose order and OpenCV frame, or HO3D's order and
OpenGL frame) and ``OUT/uncertainty.npz`` with ``joint_cov (N, 21, 3, 3)`` (and ``cov
(N, 63, 63)`` with ``--full-covariance``) in m^2, in the same convention, and ``pred_sha256``,
the SHA-256 of the ``pred.json`` bytes it belongs to (``handuq evaluate`` refuses a pair whose
digests differ). A head with a vertex Gaussian (the MANO tangent heads) adds ``vertex_cov (N,
778, 3, 3)`` (wrist-relative), and with ``--full-covariance`` ``vertex_factor (N, 2334, R)``
(float32, about 1.2 MB a hand) and ``vertex_noise (N,)``, which ``handuq evaluate`` scores on
the mesh. For HO3D also
``OUT/ho3d_submission.zip`` for the challenge server.

The arguments and the output folder are checked before the model runs; predictions or
covariances holding NaN or infinities are refused (nothing written). ``pred.json`` is written
last, so a run stopped part-way leaves the previous ``pred.json``, which a new
``uncertainty.npz`` does not match.

Example::

    handuq infer --checkpoint runs/demo/checkpoints/ours.ckpt --dataset freihand \\
        --root /data/FreiHAND_pub_v2 --split evaluation --out preds/ours
    handuq evaluate --dataset freihand --gt /data/FreiHAND_pub_v2 \\
        --pred preds/ours/pred.json --uncertainty preds/ours/uncertainty.npz --out eval/ours
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from handuq.commands.arguments import add_flag, path_text
from handuq.errors import HandUQError

if TYPE_CHECKING:
    import numpy as np

    from handuq.inference.datasets import DatasetPredictions

HELP = "predict a whole FreiHAND / HO3D / synthetic split for handuq evaluate"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--checkpoint", type=path_text, required=True, help="a handuq checkpoint (.ckpt)"
    )
    parser.add_argument("--dataset", choices=("freihand", "ho3d", "synthetic"), required=True)
    parser.add_argument("--root", type=path_text, required=True, help="the dataset folder")
    parser.add_argument(
        "--split", default="evaluation", help="evaluation (default), training (HO3D: train)"
    )
    add_flag(parser, "--full-covariance", "also write cov (N,63,63)")
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--device", default="cpu", help="cpu, cuda, cuda:1, ...")
    parser.add_argument("--out", type=path_text, required=True, help="output folder")


def _check_arguments(args: argparse.Namespace) -> None:
    """Refuse, in one line naming the argument, what would fail only after the model ran."""
    from handuq.commands.predict import check_device
    from handuq.data.freihand import SPLITS
    from handuq.data.ho3d import HO3D_SPLITS
    from handuq.fileio import check_writable_folder

    splits = HO3D_SPLITS if args.dataset == "ho3d" else SPLITS
    if args.split not in splits:
        raise HandUQError(
            f"--split {args.split!r}: --dataset {args.dataset} has the splits " + ", ".join(splits)
        )
    if args.batch_size < 1:
        raise HandUQError(f"--batch-size {args.batch_size}: must be a positive integer")
    check_device(args.device)
    check_writable_folder(args.out)


def run(args: argparse.Namespace) -> int:
    from handuq.data.dataset import HandDataset
    from handuq.errors import InputError
    from handuq.inference.datasets import predict_dataset
    from handuq.models import load_model
    from handuq.training.config import DatasetConfig
    from handuq.training.datamodule import build_dataset

    _check_arguments(args)
    model = load_model(args.checkpoint, map_location=args.device)
    config = DatasetConfig(kind=args.dataset, root=args.root, split=args.split)
    dataset: HandDataset = build_dataset(config, model.crop_size, train=False)
    if len(dataset) == 0:
        raise InputError(args.root, f"the {args.split} split holds no samples")
    predictions = predict_dataset(
        model, dataset, batch_size=args.batch_size, device=args.device,
        full_covariance=args.full_covariance, progress=sys.stderr.isatty(), description="infer",
    )  # fmt: skip
    bad = predictions.first_non_finite()
    if bad is not None:
        sample, name = bad
        raise InputError(
            args.checkpoint, f"{name}: NaN or infinite prediction; nothing written", sample
        )
    _write(Path(args.out), predictions, ho3d=args.dataset == "ho3d")
    print(f"{len(dataset)} hands -> {args.out}")
    return 0


def _write(out: Path, predictions: DatasetPredictions, ho3d: bool) -> None:
    """``ho3d_submission.zip`` (HO3D), ``uncertainty.npz`` (with ``pred_sha256``, or a stale
    one removed for a deterministic model), then ``pred.json``, each atomically."""
    import hashlib

    import numpy as np

    from handuq.data.ho3d import ho3d_prediction_lists, write_ho3d_submission
    from handuq.fileio import atomic_open, json_bytes, write_npz
    from handuq.geometry import handuq_to_ho3d_covariance

    out.mkdir(parents=True, exist_ok=True)
    if ho3d:
        lists = ho3d_prediction_lists(predictions.joints_m, predictions.vertices_m)
        write_ho3d_submission(
            predictions.joints_m, predictions.vertices_m, out / "ho3d_submission.zip"
        )
    else:
        lists = [predictions.joints_m.tolist(), predictions.vertices_m.tolist()]
    pred_bytes = json_bytes(lists)
    if predictions.joint_cov_m2 is None:
        (out / "uncertainty.npz").unlink(missing_ok=True)  # it belonged to an earlier pred.json
    else:
        arrays = {"joint_cov": predictions.joint_cov_m2}
        if predictions.cov_m2 is not None:
            arrays["cov"] = predictions.cov_m2
        if ho3d:
            arrays = {k: handuq_to_ho3d_covariance(v) for k, v in arrays.items()}
        arrays.update(_vertex_arrays(predictions, ho3d))
        arrays["pred_sha256"] = np.array(hashlib.sha256(pred_bytes).hexdigest())
        write_npz(out / "uncertainty.npz", arrays)
    with atomic_open(out / "pred.json", "wb") as handle:
        handle.write(pred_bytes)


def _vertex_arrays(predictions: DatasetPredictions, ho3d: bool) -> dict[str, np.ndarray]:
    """The ``uncertainty.npz`` entries of a vertex Gaussian (``vertex_cov``, and with the full
    covariance ``vertex_factor`` and ``vertex_noise``) in the dataset's frame; none without."""
    import numpy as np

    from handuq.geometry import OPENGL_TO_OPENCV, flip_covariance, flip_factor

    if predictions.vertex_cov_m2 is None:
        return {}
    blocks, factor = predictions.vertex_cov_m2, predictions.vertex_factor_m
    if ho3d:  # vertices keep their order; only the frame turns
        blocks = flip_covariance(blocks, OPENGL_TO_OPENCV)
        if factor is not None:
            factor = flip_factor(factor, OPENGL_TO_OPENCV)
    arrays = {"vertex_cov": blocks}
    if factor is not None:
        # float32: the factor is 2334 x R a hand (1.2 MB at R = 131 in float32, twice in float64)
        arrays |= {"vertex_factor": factor.astype(np.float32),
                   "vertex_noise": predictions.vertex_noise_m2}  # fmt: skip
    return arrays
