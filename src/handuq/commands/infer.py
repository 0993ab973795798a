"""``handuq infer``: a checkpoint's predictions on a whole dataset, ready for ``handuq evaluate``.

Writes ``OUT/pred.json`` (the challenge format ``[xyz_list, verts_list]``, metres, in the
dataset's own convention: FreiHAND's OpenPose order and OpenCV frame, or HO3D's order and
OpenGL frame) and ``OUT/uncertainty.npz`` with ``joint_cov (N, 21, 3, 3)`` (and ``cov
(N, 63, 63)`` with ``--full-covariance``) in m^2, in the same convention; for HO3D also
``OUT/ho3d_submission.zip`` for the challenge server.

Example::

    handuq infer --checkpoint runs/demo/checkpoints/ours.ckpt --dataset freihand \\
        --root /data/FreiHAND_pub_v2 --split evaluation --out preds/ours
    handuq evaluate --dataset freihand --gt /data/FreiHAND_pub_v2 \\
        --pred preds/ours/pred.json --uncertainty preds/ours/uncertainty.npz --out eval/ours
"""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = "predict a whole FreiHAND / HO3D / synthetic split for handuq evaluate"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", required=True, help="a handuq checkpoint (.ckpt)")
    parser.add_argument("--dataset", choices=("freihand", "ho3d", "synthetic"), required=True)
    parser.add_argument("--root", required=True, help="the dataset folder")
    parser.add_argument("--split", default="evaluation", help="evaluation (default) or training")
    parser.add_argument("--full-covariance", action="store_true", help="also write cov (N,63,63)")
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--device", default="cpu", help="cpu, cuda, cuda:1, ...")
    parser.add_argument("--out", required=True, help="output folder")


def run(args: argparse.Namespace) -> int:
    import numpy as np
    import orjson

    from handuq.data.dataset import HandDataset
    from handuq.data.ho3d import (
        ho3d_prediction_lists,
        openpose_to_ho3d_covariance,
        write_ho3d_submission,
    )
    from handuq.errors import InputError
    from handuq.fileio import atomic_open, atomic_path
    from handuq.inference import predict_dataset
    from handuq.models import load_model
    from handuq.training.config import DatasetConfig
    from handuq.training.datamodule import build_dataset

    model = load_model(args.checkpoint, map_location=args.device)
    config = DatasetConfig(kind=args.dataset, root=args.root, split=args.split)
    dataset: HandDataset = build_dataset(config, model.crop_size, train=False)
    if len(dataset) == 0:
        raise InputError(args.root, f"the {args.split} split holds no samples")
    predictions = predict_dataset(
        model, dataset, batch_size=args.batch_size, device=args.device,
        full_covariance=args.full_covariance, progress=True, description="infer",
    )  # fmt: skip
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    ho3d = args.dataset == "ho3d"
    if ho3d:
        lists = ho3d_prediction_lists(predictions.joints_m, predictions.vertices_m)
        write_ho3d_submission(
            predictions.joints_m, predictions.vertices_m, out / "ho3d_submission.zip"
        )
    else:
        lists = [predictions.joints_m.tolist(), predictions.vertices_m.tolist()]
    with atomic_open(out / "pred.json", "wb") as handle:
        handle.write(orjson.dumps(lists))
    if predictions.joint_cov_m2 is not None:
        arrays = {"joint_cov": predictions.joint_cov_m2}
        if predictions.cov_m2 is not None:
            arrays["cov"] = predictions.cov_m2
        if ho3d:
            arrays = {k: openpose_to_ho3d_covariance(v) for k, v in arrays.items()}
        with atomic_path(out / "uncertainty.npz") as tmp, open(tmp, "wb") as handle:
            np.savez(handle, **arrays)
    print(f"{len(dataset)} hands -> {out}")
    return 0
