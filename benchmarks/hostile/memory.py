"""The ``memory`` class: Inputs whose memory grows with a claim, not the work: big maps, pickle
billion laughs, lying headers."""

from __future__ import annotations

import io
import pickle
import tarfile
import zipfile

import numpy as np

from .cases import Case, Fx, case, put
from .commands import evaluate_argv, mano_argv, sets

CLAIMED_SHAPE = (2**40, 63, 63)  # 31,752 TiB of float64, claimed by a 200-byte header


def lying_npy(shape: tuple[int, ...] = CLAIMED_SHAPE) -> bytes:
    """A ``.npy`` header claiming ``shape`` float64, then 64 bytes of data."""
    buffer = io.BytesIO()
    header = {"descr": "<f8", "fortran_order": False, "shape": shape}
    np.lib.format.write_array_header_1_0(buffer, header)
    return buffer.getvalue() + bytes(64)


def lying_npz(name: str, shape: tuple[int, ...] = CLAIMED_SHAPE) -> bytes:
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w") as archive:
        archive.writestr(f"{name}.npy", lying_npy(shape))
    return buffer.getvalue()


def map_csv(rows: int) -> bytes:
    """``rows`` random rows of 63 numbers: every 3 rows of full rank on joints 1-20."""
    values = np.random.default_rng(rows).normal(size=(rows, 63))
    return "\n".join(",".join(f"{v:.6g}" for v in row) for row in values).encode() + b"\n"


def laughs(depth: int) -> object:
    """A list of two references to a list of two references ... ``depth`` deep: ``2**depth``
    values once walked, a few hundred bytes pickled."""
    value: object = [0.0]
    for _ in range(depth):
        value = [value, value]
    return value


def shard(labels: bytes) -> bytes:
    """A one-sample HaMeR shard: ``0.jpg`` (not decoded before the labels are read) and
    ``0.data.pyd`` holding ``labels``."""
    buffer = io.BytesIO()
    with tarfile.open(fileobj=buffer, mode="w") as tar:
        for name, payload in (("0.jpg", b"\xff\xd8\xff\xd9"), ("0.data.pyd", labels)):
            info = tarfile.TarInfo(name)
            info.size = len(payload)
            tar.addfile(info, io.BytesIO(payload))
    return buffer.getvalue()


def laughs_pyd(depth: int, padding: int = 0) -> bytes:
    """A ``data.pyd`` of one hand with every key, its ``keypoints_2d`` :func:`laughs`."""
    hand = {
        "keypoints_2d": laughs(depth),
        "keypoints_3d": np.zeros((21, 4)),
        "center": np.full(2, 48.0),
        "scale": np.full(2, 0.2),
        "hand_pose": np.zeros(48),
        "betas": np.zeros(10),
        "right": 1.0,
        "has_hand_pose": 1.0,
        "has_betas": 1.0,
        "extra_info": {"pad": "x" * padding},
    }
    return pickle.dumps([hand], protocol=4)


def lying_shard() -> bytes:
    """A shard whose ``0.data.pyd`` header claims 458 TiB."""
    data = bytearray(shard(b"labels"))
    header = 512 * 2  # the second member's header
    data[header + 124 : header + 136] = b"\x80" + (458 * 2**40).to_bytes(11, "big")  # base-256
    checksum = sum(data[header : header + 148]) + 8 * 32 + sum(data[header + 156 : header + 512])
    data[header + 148 : header + 156] = b"%06o\x00 " % checksum
    return bytes(data)


def hamer_train(fx: Fx) -> list[str]:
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
                "trainer.accelerator=cpu",
                "trainer.progress_bar=false",
            ]
        ),
        "--max-steps",
        "1",
        "--out",
        "{C}/out",
    ]


def memory_cases(fx: Fx) -> list[Case]:
    k = "memory"
    cases = [
        case(
            f"evaluate --map of {rows} rows",
            k,
            evaluate_argv(fx, "{C}/out", "--map", "m={C}/map.csv"),
            setup=put("map.csv", lambda rows=rows: map_csv(rows)),
            expect="ok",
            timeout=300.0,
        )
        for rows in (3_000, 6_000)
    ]
    lying = {
        "evaluate --uncertainty": (
            "unc.npz",
            lying_npz("cov"),
            evaluate_argv(fx, "{C}/out", unc="{C}/unc.npz"),
        ),
        "evaluate --uncertainty joint_cov": (
            "unc.npz",
            lying_npz("joint_cov", (2**40, 21, 3, 3)),
            evaluate_argv(fx, "{C}/out", unc="{C}/unc.npz"),
        ),
        "evaluate --map .npy": (
            "map.npy",
            lying_npy((2**44, 63)),
            evaluate_argv(fx, "{C}/out", "--map", "m={C}/map.npy"),
        ),
        "evaluate --map .npz": (
            "map.npz",
            lying_npz("map", (2**44, 63)),
            evaluate_argv(fx, "{C}/out", "--map", "m={C}/map.npz"),
        ),
        "convert-mano .npz": (
            "in.npz",
            lying_npz("v_template", (2**44, 3)),
            mano_argv(fx, "{C}/out.npz", source="{C}/in.npz"),
        ),
        "train hamer_tar member size": ("s.tar", lying_shard(), hamer_train(fx)),
    }
    cases += [
        case(f"{label}: a header claiming terabytes", k, argv, setup=put(rel, data),
             outputs=("out", "out.npz"), timeout=60.0)
        for label, (rel, data, argv) in lying.items()
    ]  # fmt: skip
    cases += [
        case(
            f"train hamer_tar data.pyd billion laughs ({size})",
            k,
            hamer_train(fx),
            setup=put("s.tar", lambda d=depth, p=padding: shard(laughs_pyd(d, p))),
            timeout=60.0,
        )
        for size, depth, padding in (("1 kB", 40, 0), ("2 MB", 60, 2 * 2**20))
    ]
    return cases
