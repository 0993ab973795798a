"""The wheel: built from a copy of the source without a warning from the build backend, it
carries every module, the shipped weights with their manifests, and the detector's licence.

About 3 s (a copy of ``src/`` with its 25 MB of weights, one build), built with
``--no-build-isolation`` by the test environment's own setuptools (``.[dev]``), so no network.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "src" / "handuq"


@pytest.fixture(scope="module")
def wheel(tmp_path_factory):
    """``(the wheel's file names, its METADATA, the build's output)``, built from a copy of
    the sources (a build in the checkout would leave ``build/`` there and pack stale files)."""
    pytest.importorskip("setuptools", minversion="77")  # PEP 639 licence fields
    tree = tmp_path_factory.mktemp("source")
    for name in ("pyproject.toml", "README.md", "LICENSE"):
        shutil.copy(ROOT / name, tree / name)
    skipped = shutil.ignore_patterns("__pycache__", "*.egg-info", "*.pyc")
    shutil.copytree(ROOT / "src", tree / "src", ignore=skipped)
    command = [sys.executable, "-m", "pip", "wheel", ".", "--no-deps", "--no-build-isolation",
               "--no-index", "-w", "dist"]  # fmt: skip
    result = subprocess.run(command, cwd=tree, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stdout + result.stderr
    [built] = (tree / "dist").glob("handuq-*.whl")
    with zipfile.ZipFile(built) as archive:
        names = set(archive.namelist())
        [metadata] = [n for n in names if n.endswith(".dist-info/METADATA")]
        return names, archive.read(metadata).decode(), result.stdout + result.stderr


def test_the_build_backend_warns_of_nothing(wheel):
    """Catches: ``project.license`` as a TOML table, deprecated since setuptools 77."""
    output = wheel[2]
    for word in ("deprecated", "BuildBackendWarning", "SetuptoolsDeprecationWarning"):
        assert word not in output, output


def test_the_wheel_carries_every_module_and_every_shipped_weight(wheel):
    names = wheel[0]
    shipped = [p for p in PACKAGE.rglob("*") if p.suffix in {".py", ".json", ".ckpt", ".tflite"}]
    shipped = [p for p in shipped if "__pycache__" not in p.parts]
    missing = sorted(str(p.relative_to(PACKAGE.parent)) for p in shipped
                     if p.relative_to(PACKAGE.parent).as_posix() not in names)  # fmt: skip
    assert missing == []
    weights = {n.removeprefix("handuq/weights/") for n in names if "/weights/" in n}
    expected = {"handuq-wide-synth-tree.ckpt", "handuq-wide-synth-tree.json",
                "detect/palm_detection_full.tflite", "detect/palm_detection_full.json"}  # fmt: skip
    assert expected <= weights


def test_the_wheel_carries_both_licences_and_their_spdx_expression(wheel):
    names, metadata = wheel[0], wheel[1]
    assert "handuq/weights/detect/LICENSE" in names
    licences = [n for n in names if ".dist-info/licenses/" in n]
    shipped = ["LICENSE", "src/handuq/weights/detect/LICENSE"]
    assert sorted(n.rpartition("licenses/")[2] for n in licences) == shipped
    headers = metadata.split("\n\n")[0].splitlines()
    assert "License-Expression: MIT AND Apache-2.0" in headers
    assert [h for h in headers if h.startswith("License-File: ")] == [
        f"License-File: {name}" for name in shipped
    ]
