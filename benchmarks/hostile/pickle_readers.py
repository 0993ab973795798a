"""Class ``bounded-reader``: careless MANO pickles and checkpoints (``/dev/zero``, a
folder, empty, a FIFO, text, truncated) for every command that reads one, and careless
``infer --root`` dataset folders."""

from __future__ import annotations

import functools
from collections.abc import Callable
from pathlib import Path

from .cases import DEEP_LIST, Case, Fx, Setup, case, fifo, folder, link, put, root_with
from .commands import (
    demo_argv,
    export_argv,
    import_argv,
    infer_argv,
    mano_argv,
    predict_argv,
    synth_argv,
    train_argv,
)


def pickle_reader_cases(fx: Fx) -> list[Case]:
    k = "bounded-reader"
    mano_bytes = functools.partial(Path(fx.p("mano.pkl")).read_bytes)
    ckpt_bytes = functools.partial(Path(fx.p("ours.ckpt")).read_bytes)
    npz = functools.partial(Path(fx.p("mano.npz")).read_bytes)

    def careless(name: str, source: Callable[[], bytes]) -> dict[str, Setup]:
        return {
            "/dev/zero": link(name, "/dev/zero"),
            "a folder": folder(name),
            "an empty file": put(name, b""),
            "a FIFO": fifo(name),
            "a text file": put(name, "not a pickle\n"),
            "truncated (half the bytes)": put(name, lambda: source()[: len(source()) // 2]),
        }

    cases = []
    for name, setup in careless("in.pkl", mano_bytes).items():
        cases.append(
            case(
                f"convert-mano {name}",
                k,
                mano_argv(fx, "{C}/out.npz", "{C}/in.pkl"),
                setup=setup,
                outputs=("out.npz",),
            )
        )
    cases.append(
        case(
            "convert-mano truncated .npz",
            k,
            mano_argv(fx, "{C}/out.npz", "{C}/in.npz"),
            setup=put("in.npz", lambda: npz()[: len(npz()) // 2]),
            outputs=("out.npz",),
        )
    )
    for name, setup in careless("mano.pkl", mano_bytes).items():
        if name != "a FIFO":
            cases.append(
                case(
                    f"synth --mano {name}",
                    k,
                    synth_argv("{C}/out", "--mano", "{C}/mano.pkl"),
                    setup=setup,
                )
            )
    cases.append(
        case(
            "demo --mano /dev/zero",
            k,
            demo_argv("{C}/out", "--mano", "{C}/mano.pkl"),
            setup=link("mano.pkl", "/dev/zero"),
            timeout=600,
        )
    )
    readers = {
        "import-checkpoint": lambda p: import_argv(fx, "{C}/out.ckpt", p),
        "infer --checkpoint": lambda p: infer_argv(fx, "{C}/out", ckpt=p),
        "predict --checkpoint": lambda p: predict_argv(fx, "{C}/out", ckpt=p),
        "export-onnx": lambda p: export_argv(fx, "{C}/out.onnx", ckpt=p),
        "train --set model.init_checkpoint": lambda p: train_argv(
            fx, "{C}/out", "--set", f"model.init_checkpoint={p}"
        ),
    }
    for command, argv in readers.items():
        for name, setup in careless("in.ckpt", ckpt_bytes).items():
            cases.append(
                case(
                    f"{command} {name}",
                    k,
                    argv("{C}/in.ckpt"),
                    setup=setup,
                    outputs=("out", "out.ckpt", "out.onnx"),
                )
            )
    roots = {
        "/dev/zero": ("/dev/zero", None),
        "a file": ("{C}/root", put("root", "a file\n")),
        "an empty folder": ("{C}/root", folder("root")),
        "evaluation_xyz.json nested 10,000 deep": (
            "{C}/root",
            root_with(
                "root",
                fx.p("data"),
                "evaluation_xyz.json",
                put("root/evaluation_xyz.json", DEEP_LIST),
            ),
        ),
        "evaluation_xyz.json -> /dev/zero": (
            "{C}/root",
            root_with(
                "root",
                fx.p("data"),
                "evaluation_xyz.json",
                link("root/evaluation_xyz.json", "/dev/zero"),
            ),
        ),
        "evaluation_K.json a key twice": (
            "{C}/root",
            root_with(
                "root",
                fx.p("data"),
                "evaluation_K.json",
                put("root/evaluation_K.json", '[{"a": 1, "a": 2}]'),
            ),
        ),
    }
    for name, (root, setup) in roots.items():
        cases.append(
            case(f"infer --root {name}", k, infer_argv(fx, "{C}/out", root=root), setup=setup)
        )
    return cases
