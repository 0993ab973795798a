"""``handuq predict`` refuses images it cannot read before it imports torch or loads the
checkpoint and the detector."""

import subprocess
import sys

_CHECK = (
    "import sys\n"
    "from handuq.cli import main\n"
    "code = main(['predict', *sys.argv[2:], '--out', sys.argv[1]])\n"
    "print(code, sorted(m for m in sys.modules if m.split('.')[0] in ('torch', 'onnxruntime')))\n"
)


def _predict(tmp_path, *argv):
    return subprocess.run([sys.executable, "-c", _CHECK, str(tmp_path / "out"), *argv],
                          capture_output=True, text=True, timeout=120)  # fmt: skip


def test_unreadable_images_are_refused_before_torch_is_imported(tmp_path):
    """Catches the checkpoint or the detector loaded before the images are read (the refusal
    then took 4.5-6.5 s on the 2-core machine; now about 0.3 s, ``benchmarks/refusal_time.py``)."""
    (tmp_path / "text.png").write_text("not an image")
    (tmp_path / "empty.jpg").write_bytes(b"")
    result = _predict(tmp_path, str(tmp_path / "text.png"), str(tmp_path / "empty.jpg"),
                      "--checkpoint", str(tmp_path / "missing.ckpt"))  # fmt: skip
    assert result.stdout.splitlines()[-1] == "2 []", result.stdout + result.stderr
    assert result.stderr.splitlines()[-3:] == [
        "handuq predict: 2 failure(s):",
        f"  {tmp_path / 'text.png'}: not an image file (PIL knows no such format)",
        f"  {tmp_path / 'empty.jpg'}: not an image file (PIL knows no such format)",
    ]


def test_a_readable_image_still_loads_the_checkpoint(tmp_path):
    """The checkpoint is read for the first readable image: a missing one is refused then."""
    from PIL import Image

    Image.new("RGB", (64, 64), (120, 90, 60)).save(tmp_path / "hand.png")
    result = _predict(tmp_path, str(tmp_path / "hand.png"), "--whole-image",
                      "--checkpoint", str(tmp_path / "missing.ckpt"))  # fmt: skip
    assert result.stdout.splitlines()[-1].startswith("2 ["), result.stdout + result.stderr
    assert "missing.ckpt" in result.stderr and "Traceback" not in result.stderr
