"""The ``slow-refusals`` class: refusals of a bad config or input that must come before torch,
Lightning or a model is loaded, within a second (they took 4.5-9.7 s)."""

from __future__ import annotations

from .cases import Case, Fx, case, fifo, put
from .commands import predict_argv, pretrain_argv, train_argv

_LIMIT_S = 1.0
# what is wrong -> (the override, the commands whose preset it breaks)
_BAD_CONFIG = {
    "a NaN learning rate": ("optim.lr=nan", ("train", "pretrain")),
    "an unknown head": ("model.head=nope", ("train", "pretrain")),
    "an unknown model preset": ("model.preset=nope", ("train", "pretrain")),
    "an unknown scene": ("data.train.0.scene=nope", ("pretrain",)),  # its data is rendered
    "a negative seed": ("trainer.seed=-1", ("train", "pretrain")),
    "a zero batch size": ("data.batch_size=0", ("train", "pretrain")),
    "the release NLL with a head the release lacks": ("loss.nll=release", ("train",)),
    "an unknown key": ("optim.learning_rate=1e-4", ("train", "pretrain")),
}


def slow_refusals_cases(fx: Fx) -> list[Case]:
    k = "slow-refusals"
    cases = []
    for what, (override, commands) in _BAD_CONFIG.items():
        argvs = {
            "train": train_argv(fx, "{C}/out", overrides=[override]),
            "pretrain": pretrain_argv("{C}/out", overrides=[override]),
        }
        for command in commands:
            cases.append(case(f"{command} with {what}", k, argvs[command], max_seconds=_LIMIT_S))
    images = {
        "a text file named .png": put("bad.png", "not an image"),
        "an empty .jpg": put("bad.jpg", b""),
        "a truncated PNG header": put("bad.png", b"\x89PNG\r\n\x1a\n\x00\x00"),
        "a FIFO named .png": fifo("bad.png"),
    }
    for what, setup in images.items():
        name = "bad.jpg" if "jpg" in what else "bad.png"
        argv = predict_argv(fx, "{C}/out", images=[f"{{C}}/{name}"])
        cases.append(case(f"predict {what}", k, argv, setup=setup, max_seconds=_LIMIT_S))
    argv = predict_argv(fx, "{C}/out", images=["{C}/missing.png"])
    cases.append(case("predict a missing image", k, argv, max_seconds=_LIMIT_S))
    return cases
