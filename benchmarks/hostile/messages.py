"""The ``messages`` class: Errors that must name the file, member and sample in one line, with no
third-party warning around them."""

from __future__ import annotations

import io
import pickle
import tarfile
from collections.abc import Callable
from typing import Any

import numpy as np

from .cases import Case, Fx, case, npy_bytes, put
from .commands import evaluate_argv, predict_argv, sets


def hamer_hand(**changes: Any) -> dict[str, Any]:
    """One valid hand of a HaMeR ``data.pyd`` (a 40 px box in a 96 x 80 image), with
    ``changes`` applied."""
    rng = np.random.default_rng(0)
    xy = np.array([48.0, 40.0]) + rng.uniform(-18.0, 18.0, (21, 2))
    hand: dict[str, Any] = {
        "keypoints_2d": np.concatenate([xy, np.ones((21, 1))], axis=1).astype(np.float32),
        "keypoints_3d": np.concatenate(
            [rng.uniform(-0.08, 0.08, (21, 3)), np.ones((21, 1))], axis=1
        ).astype(np.float32),
        "center": np.array([48.0, 40.0], dtype=np.float32),
        "scale": np.full(2, 0.2, dtype=np.float32),
        "hand_pose": rng.normal(0.0, 0.3, 48).astype(np.float32),
        "betas": rng.normal(0.0, 0.5, 10).astype(np.float32),
        "right": np.float32(1.0),
        "has_hand_pose": np.float32(1.0),
        "has_betas": np.float32(1.0),
        "extra_info": {"fitting_loss": np.array({"reprojection_loss": np.float64(100.0)})},
    }
    hand.update(changes)
    return hand


def jpeg() -> bytes:
    from PIL import Image

    buffer = io.BytesIO()
    Image.new("RGB", (96, 80), (120, 90, 60)).save(buffer, format="JPEG")
    return buffer.getvalue()


def hamer_shard(key: str = "0", **changes: Any) -> Callable[[], bytes]:
    """A one-image HaMeR shard: ``KEY.jpg`` and ``KEY.data.pyd`` with one hand (``changes``
    applied), built at setup."""

    def build() -> bytes:
        buffer = io.BytesIO()
        labels = pickle.dumps([hamer_hand(**changes)], protocol=4)
        with tarfile.open(fileobj=buffer, mode="w") as tar:
            for name, payload in ((f"{key}.jpg", jpeg()), (f"{key}.data.pyd", labels)):
                info = tarfile.TarInfo(name)
                info.size = len(payload)
                tar.addfile(info, io.BytesIO(payload))
        return buffer.getvalue()

    return build


def hamer_train_argv() -> list[str]:
    """One step of ``train --preset tiny`` on the shard ``{C}/s.tar``."""
    return [
        "train",
        "--preset",
        "tiny",
        *sets(
            [
                "data.train.0.kind=hamer_tar",
                "data.train.0.root={C}/s.tar",
                "data.val=[]",
                "data.batch_size=1",
                "data.num_workers=0",
                "trainer.accelerator=cpu",
                "trainer.progress_bar=false",
            ]
        ),
        "--max-steps",
        "1",
        "--out",
        "{C}/out",
    ]


def hamer_case(name: str, klass: str, expect: str = "refuse", **changes: Any) -> Case:
    return case(
        f"train hamer_tar data.pyd {name}",
        klass,
        hamer_train_argv(),
        setup=put("s.tar", hamer_shard(**changes)),
        expect=expect,
        timeout=300.0,
    )


def messages_cases(fx: Fx) -> list[Case]:
    k = "messages"
    huge = np.full((21, 3), 1e300)
    cases = [
        case(
            "evaluate --map of 1e300 values",
            k,
            evaluate_argv(fx, "{C}/out", "--map", "m={C}/map.csv"),
            setup=put("map.csv", "\n".join([",".join(["1e300"] * 63)] * 3) + "\n"),
        ),
        case(
            "evaluate --map with one 1e300 among bones",
            k,
            evaluate_argv(fx, "{C}/out", "--map", "m={C}/map.npy"),
            setup=put("map.npy", lambda: npy_bytes(np.eye(63)[3:6] + np.eye(63)[6:9] * 1e300)),
        ),
        case(
            "evaluate --map 1e-300 values",
            k,
            evaluate_argv(fx, "{C}/out", "--map", "m={C}/map.npy"),
            setup=put("map.npy", lambda: npy_bytes(np.eye(63)[3:6] * 1e-300)),
            expect="either",
        ),
        hamer_case("has_betas = 10**400", k, has_betas=10**400),
        hamer_case("scale = [0, 0]", k, scale=np.zeros(2)),
        hamer_case("scale = 0 (one number)", k, scale=0.0),
        hamer_case("keypoints_2d = 1e300", k, keypoints_2d=huge),
        hamer_case("keypoints_3d = -1e300", k, keypoints_3d=np.full((21, 4), -1e300)),
        hamer_case("center = 1e300", k, center=np.full(2, 1e300)),
        hamer_case("hand_pose = 1e300", k, hand_pose=np.full(48, 1e300)),
        hamer_case("scale = 1e300", k, scale=np.full(2, 1e300)),
        hamer_case("reprojection_loss = 10**400", k,
                   extra_info={"fitting_loss": {"reprojection_loss": 10**400}}),
    ]  # fmt: skip
    for label, key in (("a newline", "a\nb"), ("an escape sequence", "a\x1b[2Jb")):
        cases.append(
            case(
                f"train hamer_tar member name holding {label}, bad labels",
                k,
                hamer_train_argv(),
                setup=put("s.tar", hamer_shard(key, scale=np.zeros(2))),
                timeout=300.0,
            )
        )
        cases += [
            case(
                f"evaluate --map file name holding {label}",
                k,
                evaluate_argv(fx, "{C}/out", "--map", f"m={{C}}/{key}.csv"),
                setup=put(f"{key}.csv", "1, 2, x\n"),
            ),
            case(
                f"evaluate --uncertainty file name holding {label}",
                k,
                evaluate_argv(fx, "{C}/out", unc=f"{{C}}/{key}.npz"),
                setup=put(f"{key}.npz", b"not a zip"),
            ),
            case(
                f"predict an image whose name holds {label}",
                k,
                predict_argv(fx, "{C}/out", images=[f"{{C}}/{key}.png"]),
                setup=put(f"{key}.png", b"not a png"),
            ),
        ]
    return cases
