"""The argv builders: one valid, small invocation of each ``handuq`` command (after the
``handuq``), to which a case adds or swaps the hostile part."""

from __future__ import annotations

from collections.abc import Iterable

from .cases import Fx


def sets(values: Iterable[str]) -> list[str]:
    return [item for value in values for item in ("--set", value)]


def train_sets(fx: Fx, *extra: str) -> list[str]:
    """A few-step tiny run on the fixture set, no validation, no progress bar."""
    return [
        f"data.train.0.root={fx.p('data')}",
        "data.train.0.subset=16",
        "data.val=[]",
        "data.batch_size=4",
        "trainer.checkpoint_every_steps=2",
        "trainer.log_every_steps=1",
        "trainer.progress_bar=false",
        "trainer.accelerator=cpu",
        "loss.num_samples=4",
        *extra,
    ]


PRETRAIN_SETS = [
    "data.train.0.hands=64",
    "data.val.0.hands=8",
    "data.batch_size=4",
    "data.val_batch_size=8",
    "data.num_workers=0",
    "trainer.val_every_steps=200",
    "trainer.checkpoint_every_steps=2",
    "trainer.accelerator=cpu",
]


def synth_argv(out: str, *extra: str) -> list[str]:
    return ["synth", "--out", out, "--n", "2", "--n-eval", "0", "--size", "32", "--quiet", *extra]


def train_argv(
    fx: Fx, out: str, *extra: str, overrides: Iterable[str] = (), max_steps: str = "1"
) -> list[str]:
    """``max_steps=""``: no ``--max-steps`` (which would win over ``trainer.max_steps``)."""
    steps = ["--max-steps", max_steps] if max_steps else []
    return [
        "train",
        "--preset",
        "tiny",
        *sets(train_sets(fx, *overrides)),
        *steps,
        "--out",
        out,
        *extra,
    ]


def pretrain_argv(out: str, *extra: str, overrides: Iterable[str] = ()) -> list[str]:
    return [
        "pretrain",
        *sets([*PRETRAIN_SETS, *overrides]),
        "--max-steps",
        "1",
        "--out",
        out,
        *extra,
    ]


def infer_argv(fx: Fx, out: str, *extra: str, ckpt: str = "", root: str = "") -> list[str]:
    return [
        "infer",
        "--checkpoint",
        ckpt or fx.p("ours.ckpt"),
        "--dataset",
        "synthetic",
        "--root",
        root or fx.p("data"),
        "--out",
        out,
        *extra,
    ]


def predict_argv(
    fx: Fx, out: str, *extra: str, images: Iterable[str] = (), ckpt: str = ""
) -> list[str]:
    return [
        "predict",
        *(list(images) or [fx.p("img.png")]),
        "--checkpoint",
        ckpt or fx.p("ours.ckpt"),
        "--out",
        out,
        *extra,
    ]


def evaluate_argv(
    fx: Fx, out: str, *extra: str, pred: str = "", unc: str | None = None, gt: str = ""
) -> list[str]:
    """``unc=None``: the fixture's uncertainty.npz; ``unc=""``: no --uncertainty."""
    unc = fx.p("pred", "uncertainty.npz") if unc is None else unc
    return [
        "evaluate",
        "--gt",
        gt or fx.p("data"),
        "--pred",
        pred or fx.p("pred", "pred.json"),
        *(["--uncertainty", unc] if unc else []),
        "--bootstrap",
        "0",
        "--out",
        out,
        *extra,
    ]


def export_argv(fx: Fx, out: str, *extra: str, ckpt: str = "") -> list[str]:
    return ["export-onnx", ckpt or fx.p("ours.ckpt"), out, *extra]


def import_argv(fx: Fx, out: str, source: str = "") -> list[str]:
    return [
        "import-checkpoint",
        source or fx.p("hamer_style.ckpt"),
        "--preset",
        "tiny-cnn",
        "--out",
        out,
    ]


def mano_argv(fx: Fx, out: str, source: str = "") -> list[str]:
    return ["convert-mano", source or fx.p("mano.pkl"), out]


def demo_argv(out: str, *extra: str) -> list[str]:
    return ["demo", "--preset", "tiny", "--no-progress", "--out", out, *extra]
