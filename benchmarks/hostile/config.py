"""Class ``bounded-reader``: the YAML of ``train``/``pretrain --config`` and the
``--set`` overrides: deep nesting, duplicate keys, Python tags, a billion laughs, syntax errors,
unknown keys and non-finite values."""

from __future__ import annotations

import random
from collections.abc import Callable

from .cases import BIG, DEEP_LIST, PAYLOAD_SHELL, Case, Fx, case, fifo, folder, link, put
from .commands import pretrain_argv, train_argv


def quoted_payload() -> str:
    return "'" + PAYLOAD_SHELL + "'"


def billion_laughs(levels: int = 9, width: int = 9) -> str:
    names = [chr(ord("a") + i) for i in range(levels)]
    lines = [f"{names[0]}: &{names[0]} [" + ", ".join(['"lol"'] * width) + "]"]
    for previous, name in zip(names, names[1:], strict=False):
        lines.append(f"{name}: &{name} [" + ", ".join([f"*{previous}"] * width) + "]")
    lines.append(f"optim: {{betas: *{names[-1]}}}")
    return "\n".join(lines) + "\n"


def flow_laughs(levels: int = 9, width: int = 9) -> str:
    names = [chr(ord("a") + i) for i in range(levels)]
    items = [f"&{names[0]} [" + ", ".join(["1"] * width) + "]"]
    for previous, name in zip(names, names[1:], strict=False):
        items.append(f"&{name} [" + ", ".join([f"*{previous}"] * width) + "]")
    return "[" + ", ".join(items) + "]"


def yaml_variants() -> dict[str, tuple[bytes | str | Callable[[], str], str]]:
    """Config files: name -> (content, expected)."""
    deep_block = "".join("  " * i + "a:\n" for i in range(1000)) + "  " * 1000 + "b: 1\n"
    garbage = bytes(random.Random(0).randrange(256) for _ in range(4096))
    return {
        "nested 10,000 deep (flow)": ("optim: " + DEEP_LIST + "\n", "refuse"),
        "nested 1,000 deep (block)": (deep_block, "refuse"),
        "a key twice": ("optim:\n  lr: 1e-5\noptim:\n  lr: 1\n", "refuse"),
        "a key twice (flow)": ("optim: {lr: 1e-5, lr: 1}\n", "refuse"),
        "!!python/object/apply:os.system": (
            f"model: !!python/object/apply:os.system [{quoted_payload()}]\n",
            "refuse",
        ),
        "!!python/object/new:os.system": (
            f"model: !!python/object/new:os.system [{quoted_payload()}]\n",
            "refuse",
        ),
        "!!python/name:os.system": ("model: !!python/name:os.system\n", "refuse"),
        "!!binary": ("model: {head: !!binary aGVsbG8=}\n", "refuse"),
        "a syntax error": ("optim:\n  lr: [1e-5\n", "refuse"),
        "tab indentation": ("optim:\n\tlr: 1e-5\n", "refuse"),
        "not UTF-8": (b"name: r\xe9sum\xe9\n", "refuse"),
        "25 MB": (lambda: "junk: [" + "1, " * (25 * 2**20 // 3) + "1]\n", "refuse"),
        "a billion laughs": (billion_laughs(), "refuse"),
        "a top-level list": ("- 1\n- 2\n", "refuse"),
        "a top-level number": ("42\n", "refuse"),
        "random bytes": (garbage, "refuse"),
        "optim a string": ("optim: fast\n", "refuse"),
        "an unknown key": ("banana: 1\n", "refuse"),
        "two documents": ("optim:\n  lr: 1e-3\n---\noptim:\n  lr: 1\n", "refuse"),
        "lr .nan": ("optim: {lr: .nan}\n", "refuse"),
        "val_every_steps 10**30": (f"trainer: {{val_every_steps: {BIG}}}\n", "refuse"),
    }


def config_cases(fx: Fx) -> list[Case]:
    k = "bounded-reader"
    cases = []
    for name, (content, expect) in yaml_variants().items():
        cases.append(
            case(
                f"train --config {name}",
                k,
                train_argv(fx, "{C}/out", "--config", "{C}/run.yaml"),
                setup=put("run.yaml", content),
                expect=expect,
            )
        )
    for name, setup in (
        ("/dev/zero", link("run.yaml", "/dev/zero")),
        ("a folder", folder("run.yaml")),
        ("an empty file", put("run.yaml", b"")),
        ("a FIFO", fifo("run.yaml")),
    ):
        cases.append(
            case(
                f"train --config {name}",
                k,
                train_argv(fx, "{C}/out", "--config", "{C}/run.yaml"),
                setup=setup,
                expect="either" if name == "an empty file" else "refuse",
                timeout=240,
            )
        )
    for name in (
        "nested 10,000 deep (flow)",
        "!!python/object/apply:os.system",
        "a billion laughs",
    ):
        content, expect = yaml_variants()[name]
        cases.append(
            case(
                f"pretrain --config {name}",
                k,
                pretrain_argv("{C}/out", "--config", "{C}/run.yaml"),
                setup=put("run.yaml", content),
                expect=expect,
            )
        )
    cases.append(
        case(
            "pretrain --config /dev/zero",
            k,
            pretrain_argv("{C}/out", "--config", "{C}/run.yaml"),
            setup=link("run.yaml", "/dev/zero"),
        )
    )
    overrides = {
        "nested 10,000 deep": "optim.betas=" + DEEP_LIST,
        "a key twice (flow)": "optim={lr: 0.1, lr: 0.2}",
        "!!python/object/apply:os.system": "model.head=!!python/object/apply:os.system "
        f"[{quoted_payload()}]",
        "a billion laughs": "optim.betas=" + flow_laughs(),
        "a syntax error": "optim.betas=[1,",
        "no '='": "optim.lr",
        "an unknown key": "nope.x=1",
        "an empty key": "=1",
        "a 5000-digit lr": "optim.lr=" + "1" * 5000,
        "a 100 kB head name": "model.head=" + "x" * 100_000,
        "!!binary": "model.head=!!binary aGVsbG8=",
        "val_every_steps .nan": "trainer.val_every_steps=.nan",
        "a list index 10**30": f"data.train.{BIG}.root=x",
    }
    for name, override in overrides.items():
        cases.append(case(f"train --set {name}", k, train_argv(fx, "{C}/out", "--set", override)))
    cases.append(
        case(
            "pretrain --set nested 10,000 deep",
            k,
            pretrain_argv("{C}/out", "--set", "optim.betas=" + DEEP_LIST),
        )
    )
    return cases
