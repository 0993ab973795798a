"""The shared fixtures under ``OUT/fixtures``: building them (a synthetic set, tiny and
broken checkpoints, the pickle payloads and the check that ``pickle.load`` runs them,
``infer`` predictions, a 2-step pre-training run, images, ``.npz`` bombs) and reading them
back for the cases' setups."""

from __future__ import annotations

import functools
import io
import os
import shutil
import struct
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import numpy as np

from .cases import PAYLOAD_SHELL, npy_bytes
from .commands import PRETRAIN_SETS, sets

FIXTURE_SCRIPT = r"""
import os, pickle, sys
from pathlib import Path

import numpy as np
import torch

from handuq.hand import procedural_mano
from handuq.models import build_model, load_model, save_model_checkpoint
from handuq.models.checkpoint import model_state_dict

root, shell = Path(sys.argv[1]), sys.argv[2]


class Payload:
    def __reduce__(self):
        return (os.system, (shell,))


torch.manual_seed(0)
model = build_model("tiny", head="ours")
save_model_checkpoint(model, root / "ours.ckpt")
shipped = load_model("handuq-tiny-synth")
torch.save({"state_dict": model_state_dict(shipped)}, root / "hamer_style.ckpt")
with torch.no_grad():
    first = next(model.parameters())
    kept = first.detach().clone()
    first.view(-1)[0] = float("nan")
    save_model_checkpoint(model, root / "nan_weight.ckpt")
    first.view(-1)[0] = float("inf")
    save_model_checkpoint(model, root / "inf_weight.ckpt")
    first.copy_(kept)
    next(model.uncertainty_head.parameters()).view(-1)[0] = float("nan")
    save_model_checkpoint(model, root / "nan_head.ckpt")
payload = {"state_dict": {"x": torch.zeros(1)}, "handuq": Payload()}
torch.save(payload, root / "evil_legacy.ckpt", _use_new_zipfile_serialization=False)
torch.save(payload, root / "evil_zip.ckpt")
(root / "evil_plain.ckpt").write_bytes(pickle.dumps(payload))
arrays = procedural_mano().as_dict()
with open(root / "mano.pkl", "wb") as handle:
    pickle.dump(arrays, handle, protocol=2)
np.savez(root / "mano.npz", **arrays)
with open(root / "evil_mano.pkl", "wb") as handle:
    pickle.dump(dict(arrays, kintree_table=Payload()), handle, protocol=2)
"""


def run_checked(argv: list[str], log: Path, env: dict[str, str] | None = None) -> None:
    with open(log, "wb") as handle:
        result = subprocess.run(
            argv,
            stdout=handle,
            stderr=subprocess.STDOUT,
            env=env,
            stdin=subprocess.DEVNULL,
            check=False,
        )
    if result.returncode != 0:
        tail = log.read_text(errors="replace")[-3000:]
        raise RuntimeError(f"fixture step failed ({result.returncode}): {argv[:3]}...\n{tail}")


def build_fixtures(root: Path, handuq: str, logs: Path) -> None:
    """Everything the cases read, in ``root`` (reused when a previous build completed)."""
    if (root / ".complete").exists():
        print(f"reusing the fixtures in {root}")
        return
    if root.exists():
        shutil.rmtree(root)
    root.mkdir(parents=True)
    logs.mkdir(parents=True, exist_ok=True)
    start = time.monotonic()
    env = fixture_env()
    run_checked(
        [
            handuq,
            "synth",
            "--out",
            str(root / "data"),
            "--n",
            "16",
            "--n-eval",
            "16",
            "--size",
            "64",
            "--quiet",
        ],
        logs / "fixture-synth.log",
        env,
    )
    run_checked(
        [sys.executable, "-c", FIXTURE_SCRIPT, str(root), PAYLOAD_SHELL],
        logs / "fixture-torch.log",
        env,
    )
    check_payload_runs(root, logs, env)
    run_checked(
        [
            handuq,
            "infer",
            "--checkpoint",
            str(root / "ours.ckpt"),
            "--dataset",
            "synthetic",
            "--root",
            str(root / "data"),
            "--out",
            str(root / "pred"),
        ],
        logs / "fixture-infer.log",
        env,
    )
    pretrain_fixture(root, handuq, logs, env)
    image_fixtures(root)
    npz_fixtures(root)
    (root / ".complete").write_text("")
    print(f"built the fixtures in {root} ({time.monotonic() - start:.0f} s)")


def fixture_env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("HANDUQ_TRACEBACK", "LOCAL_RANK")}
    env.update(OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    return env


def check_payload_runs(root: Path, logs: Path, env: dict[str, str]) -> None:
    """The control: the standard library's ``pickle.load`` really runs the payload."""
    marker = root / "control.ran"
    code = "import pickle, sys; pickle.load(open(sys.argv[1], 'rb'))"
    run_checked(
        [sys.executable, "-c", code, str(root / "evil_plain.ckpt")],
        logs / "fixture-control.log",
        dict(env, HANDUQ_HOSTILE_MARKER=str(marker)),
    )
    if not marker.exists():
        raise RuntimeError("the payload fixture did not run under pickle.load: no marker")
    marker.unlink()


def pretrain_fixture(root: Path, handuq: str, logs: Path, env: dict[str, str]) -> None:
    """A 2-step pre-training run, cut to config.yaml and checkpoints/last.ckpt."""
    full = root / "pretrain_full"
    run_checked(
        [handuq, "pretrain", *sets(PRETRAIN_SETS), "--max-steps", "2", "--out", str(full)],
        logs / "fixture-pretrain.log",
        env,
    )
    run = root / "pretrain_run"
    (run / "checkpoints").mkdir(parents=True)
    shutil.copyfile(full / "config.yaml", run / "config.yaml")
    shutil.copyfile(full / "checkpoints" / "last.ckpt", run / "checkpoints" / "last.ckpt")
    shutil.rmtree(full)


def image_fixtures(root: Path) -> None:
    from PIL import Image

    source = Image.open(root / "data" / "evaluation" / "rgb" / "00000000.jpg").convert("RGB")
    source.save(root / "img.png")
    source.save(root / "photo.jpg", quality=90)
    Image.new("L", (9000, 9000)).save(root / "big9000.png")
    Image.new("RGB", (4000, 1), (90, 60, 40)).save(root / "wide4000x1.png")
    Image.new("RGB", (1, 4000), (90, 60, 40)).save(root / "tall1x4000.png")
    Image.new("RGB", (1, 1), (90, 60, 40)).save(root / "one_px.png")
    gray = np.asarray(source.convert("L"))
    Image.fromarray(gray.astype(np.uint16) * 257).save(root / "sixteen_bit.png")
    source.convert("CMYK").save(root / "cmyk.jpg")
    source.convert("RGBA").save(root / "rgba.png")
    source.convert("P").save(root / "palette.gif")
    source.convert("L").save(root / "gray.png")
    source.convert("1").save(root / "one_bit.png")
    source.save(root / "animated.gif", save_all=True, append_images=[source.rotate(90)])
    Image.fromarray(gray.astype(np.float32) / 255).save(root / "float.tiff")
    jpeg = (root / "photo.jpg").read_bytes()
    start = max(jpeg.find(b"\xff\xc0"), jpeg.find(b"\xff\xc2"))
    claim = jpeg[: start + 5] + struct.pack(">HH", 65500, 65500) + jpeg[start + 9 :]
    (root / "claim.jpg").write_bytes(claim)


def npy_header(shape: tuple[int, ...]) -> bytes:
    buffer = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        buffer, {"descr": "<f8", "fortran_order": False, "shape": shape}
    )
    return buffer.getvalue()


def npz_fixtures(root: Path) -> None:
    """``bomb.npz``: 1.6 GB of zeros as joint_cov, a few MB on disk; ``claim.npz``: a
    joint_cov header claiming 10**9 samples over one sample's bytes."""
    sha = npy_bytes(np.array(fixture_sha(str(root))))
    chunk = bytes(16 << 20)
    with zipfile.ZipFile(root / "bomb.npz", "w", zipfile.ZIP_DEFLATED) as archive:
        archive.writestr("pred_sha256.npy", sha)
        with archive.open("joint_cov.npy", "w", force_zip64=True) as member:
            count = 1_065_000
            member.write(npy_header((count, 21, 3, 3)))
            remaining = count * 21 * 9 * 8
            while remaining:
                member.write(chunk[: min(remaining, len(chunk))])
                remaining -= min(remaining, len(chunk))
    with zipfile.ZipFile(root / "claim.npz", "w", zipfile.ZIP_DEFLATED) as archive:
        archive.writestr("pred_sha256.npy", sha)
        archive.writestr("joint_cov.npy", npy_header((10**9, 21, 3, 3)) + bytes(21 * 9 * 8))


@functools.cache
def fixture_pred(root: str) -> str:
    return Path(root, "pred", "pred.json").read_text()


@functools.cache
def fixture_joint_cov(root: str) -> np.ndarray:
    with np.load(Path(root, "pred", "uncertainty.npz")) as archive:
        return archive["joint_cov"].copy()


@functools.cache
def fixture_sha(root: str) -> str:
    import hashlib

    return hashlib.sha256(Path(root, "pred", "pred.json").read_bytes()).hexdigest()
