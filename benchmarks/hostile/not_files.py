"""The ``not-files`` class: Every file argument of every command handed a FIFO, /dev/zero and a
socket."""

from __future__ import annotations

import os
import socket
import tempfile
from collections.abc import Callable
from pathlib import Path

from .cases import Case, Fx, Setup, case, fifo, link
from .commands import (
    demo_argv,
    evaluate_argv,
    export_argv,
    import_argv,
    infer_argv,
    mano_argv,
    predict_argv,
    pretrain_argv,
    synth_argv,
    train_argv,
)


def unix_socket(rel: str) -> Setup:
    """A Unix socket at ``rel``: bound under a short temporary path (a socket's path is at most
    107 bytes), then renamed into the case folder."""

    def setup(cdir: Path) -> None:
        (cdir / rel).parent.mkdir(parents=True, exist_ok=True)
        short = tempfile.mkdtemp(prefix="hq-sock-")
        with socket.socket(socket.AF_UNIX) as sock:
            sock.bind(os.path.join(short, "s"))
        os.rename(os.path.join(short, "s"), cdir / rel)
        os.rmdir(short)

    return setup


NOT_FILES: dict[str, Callable[[str], Setup]] = {
    "a FIFO": fifo,
    "-> /dev/zero": lambda rel: link(rel, "/dev/zero"),
    "a socket": unix_socket,
}


def file_arguments(fx: Fx) -> dict[str, tuple[str, list[str]]]:
    """Every file a command reads, given by an argument: label -> (name in the case folder,
    argv reading it as ``{C}/NAME``)."""
    f = "{C}/"
    return {
        "demo --mano": ("mano.npz", demo_argv("{C}/out", "--mano", f + "mano.npz")),
        "predict IMAGE": ("img.png", predict_argv(fx, "{C}/out", images=[f + "img.png"])),
        "predict --checkpoint": ("m.ckpt", predict_argv(fx, "{C}/out", ckpt=f + "m.ckpt")),
        "predict --boxes": ("boxes.json", predict_argv(fx, "{C}/out", "--boxes", f + "boxes.json")),
        "track VIDEO": (
            "clip.mp4",
            ["track", f + "clip.mp4", "--checkpoint", fx.p("ours.ckpt"), "--out", "{C}/out"],
        ),
        "track --checkpoint": (
            "m.ckpt",
            ["track", fx.p("img.png"), "--checkpoint", f + "m.ckpt", "--out", "{C}/out"],
        ),
        "synth --mano": ("mano.npz", synth_argv("{C}/out", "--mano", f + "mano.npz")),
        "train --config": ("run.yaml", train_argv(fx, "{C}/out", "--config", f + "run.yaml")),
        "pretrain --config": ("run.yaml", pretrain_argv("{C}/out", "--config", f + "run.yaml")),
        "pretrain --export --checkpoint": (
            "m.ckpt",
            [
                "pretrain",
                "--out",
                "{C}/out",
                "--export",
                "{C}/out/w.pt",
                "--checkpoint",
                f + "m.ckpt",
            ],
        ),
        "infer --checkpoint": ("m.ckpt", infer_argv(fx, "{C}/out", ckpt=f + "m.ckpt")),
        "evaluate --gt": ("gt.json", evaluate_argv(fx, "{C}/out", gt=f + "gt.json")),
        "evaluate --pred": ("pred.json", evaluate_argv(fx, "{C}/out", pred=f + "pred.json")),
        "evaluate --uncertainty": ("unc.npz", evaluate_argv(fx, "{C}/out", unc=f + "unc.npz")),
        "evaluate --map CSV": (
            "map.csv",
            evaluate_argv(fx, "{C}/out", "--map", "m=" + f + "map.csv"),
        ),
        "evaluate --map NPY": (
            "map.npy",
            evaluate_argv(fx, "{C}/out", "--map", "m=" + f + "map.npy"),
        ),
        "evaluate --map NPZ": (
            "map.npz",
            evaluate_argv(fx, "{C}/out", "--map", "m=" + f + "map.npz"),
        ),
        "import-checkpoint FILE": ("h.ckpt", import_argv(fx, "{C}/out.ckpt", source=f + "h.ckpt")),
        "convert-mano IN.pkl": ("in.pkl", mano_argv(fx, "{C}/out.npz", source=f + "in.pkl")),
        "convert-mano IN.npz": ("in.npz", mano_argv(fx, "{C}/out.npz", source=f + "in.npz")),
        "export-onnx CKPT": ("m.ckpt", export_argv(fx, "{C}/out.onnx", ckpt=f + "m.ckpt")),
    }


def not_files_cases(fx: Fx) -> list[Case]:
    cases = []
    for label, (rel, argv) in file_arguments(fx).items():
        for kind, make in NOT_FILES.items():
            cases.append(
                case(
                    f"{label} {kind}",
                    "not-files",
                    argv,
                    setup=make(rel),
                    outputs=("out", "out.ckpt", "out.npz", "out.onnx"),
                    timeout=60.0,
                )
            )
    return cases
