"""Class ``output-path``: every writing command pointed at ``/dev/null``, ``/dev``,
``/proc``, ``/sys``, FIFOs, symlinks, a file where a folder goes (and the reverse), read-only
folders and odd names."""

from __future__ import annotations

import os
import re
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from .cases import Case, Fx, Setup, case, chain, copy, fifo, folder, link, put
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


@dataclass(frozen=True)
class Writer:
    """A writing command: its argv for the output path X, whether X is a file or a folder, the
    suffix of a file output, a file it writes inside a folder output, its setup and limit."""

    argv: Callable[[str], list[str]]
    kind: str
    suffix: str = ""
    main_file: str = ""
    setup: Setup | None = None
    timeout: float = 180.0


def writers(fx: Fx) -> dict[str, Writer]:
    run = copy("run", fx.p("pretrain_run"))
    return {
        "synth": Writer(lambda x: synth_argv(x), "folder"),
        "train": Writer(
            lambda x: train_argv(fx, x), "folder", main_file="config.yaml", timeout=240
        ),
        "pretrain": Writer(
            lambda x: pretrain_argv(x), "folder", main_file="config.yaml", timeout=240
        ),
        "pretrain --export": Writer(
            lambda x: ["pretrain", "--out", "{C}/run", "--export", x], "file", ".ckpt", setup=run
        ),
        "infer": Writer(lambda x: infer_argv(fx, x), "folder", main_file="pred.json"),
        "predict": Writer(lambda x: predict_argv(fx, x), "folder", main_file="img.json"),
        "evaluate": Writer(lambda x: evaluate_argv(fx, x), "folder", main_file="metrics.json"),
        "export-onnx": Writer(lambda x: export_argv(fx, x), "file", ".onnx", timeout=300),
        "import-checkpoint": Writer(lambda x: import_argv(fx, x), "file", ".ckpt"),
        "convert-mano": Writer(lambda x: mano_argv(fx, x), "file", ".npz"),
        "demo": Writer(lambda x: demo_argv(x), "folder", main_file="summary.json", timeout=600),
    }


def with_manifest(path: str) -> tuple[str, ...]:
    """A file output and the ``.json`` next to it (``pretrain --export`` writes a manifest)."""
    return (path, os.path.splitext(path)[0] + ".json")


def output_cases(fx: Fx) -> list[Case]:
    return [c for name, w in writers(fx).items() for c in target_cases(name, w)]


def target_cases(cmd: str, w: Writer) -> list[Case]:
    s, file = w.suffix, w.kind == "file"
    tag = re.sub(r"[^a-z]+", "-", cmd)
    cases: list[Case] = []

    def add(target: str, x: str, expect: str, outputs: tuple[str, ...] = (), **options: Any):
        setup = chain(w.setup, options.pop("setup", None))
        cases.append(
            case(
                f"{cmd} -> {target}",
                "output-path",
                w.argv(x),
                setup=setup,
                expect=expect,
                outputs=outputs,
                timeout=w.timeout,
                **options,
            )
        )

    add("/dev/null", "/dev/null", "refuse")
    for system in ("/dev", "/proc", "/sys"):
        x = f"{system}/handuq-hostile-{tag}{s}"
        add(f"{system}/x", x, "refuse", absent=(x,))
    add("a FIFO", f"{{C}}/fifo{s}", "refuse", setup=fifo(f"fifo{s}"))
    if file:
        target = put(f"target{s}", "the user's file\n")
        add(
            "a symlink to a file",
            f"{{C}}/link{s}",
            "refuse",
            setup=chain(target, link(f"link{s}", f"{{C}}/target{s}")),
        )
        add(
            "a dangling symlink",
            f"{{C}}/dangling{s}",
            "refuse",
            setup=link(f"dangling{s}", f"{{C}}/nowhere{s}"),
        )
        add(
            "a folder where the file goes",
            f"{{C}}/out{s}",
            "refuse",
            setup=folder(f"out{s}", keep=True),
        )
    else:
        add(
            "a symlink to a folder",
            "{C}/link",
            "either",
            ("link", "target_dir"),
            setup=chain(folder("target_dir"), link("link", "{C}/target_dir")),
        )
        add(
            "a dangling symlink",
            "{C}/dangling",
            "either",
            ("dangling", "nowhere"),
            setup=link("dangling", "{C}/nowhere"),
        )
        if w.main_file:
            add(
                f"a folder where out/{w.main_file} goes",
                "{C}/out",
                "either",
                ("out",),
                setup=folder(f"out/{w.main_file}", keep=True),
                protected=(f"out/{w.main_file}",),
            )
        else:
            add("a non-empty folder", "{C}/out", "refuse", setup=folder("out", keep=True))
    add(
        "a file where a folder goes",
        f"{{C}}/a_file/out{s}",
        "refuse",
        setup=put("a_file", "a regular file\n"),
    )
    add(
        "in a read-only (0555) folder",
        f"{{C}}/ro/out{s}",
        "either",
        with_manifest(f"ro/out{s}"),
        setup=folder("ro", 0o555),
    )
    name = f"out ü ✋ ½ dir{s}"
    add("a unicode name with spaces", f"{{C}}/{name}", "ok", with_manifest(name))
    name = f"out\nnew line{s}"
    add("a newline in the name", f"{{C}}/{name}", "either", with_manifest(name))
    return cases
