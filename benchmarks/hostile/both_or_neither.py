"""The ``both-or-neither`` class: Outputs that come in sets (predict's JSON with its PNG) on a full
or failing disk: all of a set or none.

The battery has no full-disk setup (a case cannot limit its process's file size), so a failing
disk is stood for by a second output that cannot be written (a folder, a FIFO, a link where the
PNG or the JSON goes); ``tests/commands/test_predict.py`` fills the disk (ENOSPC) on either
file. An empty path argument (``predict ''``: the current folder) is refused in one line."""

from __future__ import annotations

from .cases import Case, Fx, case, chain, copy, fifo, folder, link, put
from .commands import infer_argv, predict_argv

BLOCKERS = {  # what stands where one output of img.png goes
    "a folder": folder,
    "a FIFO": fifo,
    "a symbolic link": lambda rel: chain(
        put("elsewhere.txt", "the user's file\n"), link(rel, "{C}/elsewhere.txt")
    ),
    "a dangling symbolic link": lambda rel: link(rel, "{C}/nowhere"),
}


def both_or_neither_cases(fx: Fx) -> list[Case]:
    k = "both-or-neither"
    cases = []
    for blocker, make in BLOCKERS.items():
        for blocked, other in (("png", "json"), ("json", "png")):
            cases.append(
                case(
                    f"predict --full-covariance with {blocker} where img.{blocked} goes",
                    k,
                    predict_argv(fx, "{C}/out", "--full-covariance"),
                    setup=make(f"out/img.{blocked}"),
                    protected=("elsewhere.txt",),
                    absent=(f"{{C}}/out/img.{other}",),
                )
            )
    cases.append(
        case(
            "predict two images, the second's PNG blocked by a folder",
            k,
            predict_argv(fx, "{C}/out", "--full-covariance", images=["{C}/a.png", "{C}/b.png"]),
            setup=chain(
                copy("a.png", fx.p("img.png")), copy("b.png", fx.p("img.png")), folder("out/b.png")
            ),
            absent=("{C}/out/b.json",),
        )
    )
    cases.append(
        case(
            "predict a folder over old outputs, the PNG blocked",
            k,
            predict_argv(fx, "{C}/out", images=["{C}/photos"]),
            setup=chain(
                copy("photos/img.png", fx.p("img.png")),
                put("out/img.json", "[]\n"),
                folder("out/img.png"),
            ),
            protected=("out/img.json",),
        )
    )
    ckpt = fx.p("ours.ckpt")
    empty = {
        "predict ''": ["predict", "", "--checkpoint", ckpt, "--out", "{C}/out"],
        "predict '' among images": predict_argv(fx, "{C}/out", images=[fx.p("img.png"), ""]),
        "predict --out ''": predict_argv(fx, ""),
        "predict --boxes ''": predict_argv(fx, "{C}/out", "--boxes", ""),
        "predict --checkpoint ''": [
            "predict", fx.p("img.png"), "--checkpoint", "", "--out", "{C}/out"
        ],
        "track ''": ["track", "", "--checkpoint", ckpt, "--out", "{C}/out"],
        "track --out ''": ["track", fx.p("img.png"), "--checkpoint", ckpt, "--out", ""],
        "infer --root ''": [
            "infer", "--checkpoint", ckpt, "--dataset", "synthetic", "--root", "",
            "--out", "{C}/out",
        ],
        "infer --checkpoint ''": [
            "infer", "--checkpoint", "", "--dataset", "synthetic", "--root", fx.p("data"),
            "--out", "{C}/out",
        ],
        "infer --out ''": infer_argv(fx, ""),
    }  # fmt: skip
    cases += [  # the case folder, the working directory, holds a photo: what '' would read
        case(
            f"{name} (an empty path)",
            k,
            argv,
            setup=copy("photo.png", fx.p("img.png")),
            absent=("{C}/out",),
        )
        for name, argv in empty.items()
    ]
    return cases
