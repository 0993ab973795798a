"""Frames from real video files (written by PyAV's own encoders) and image folders: order, time
stamps, a variable frame rate, and bad input (not a video, no video stream, no frame, too large,
damaged part way)."""

from fractions import Fraction

import av
import numpy as np
import pytest
from PIL import Image

from handuq.errors import InputError
from handuq.inference.video import VideoDamaged, open_frames


def _frame(i: int, size=(48, 64)) -> np.ndarray:
    """A textured frame whose mean brightness encodes ``i`` (robust to lossy coding)."""
    texture = np.random.default_rng(i).integers(-12, 13, (*size, 1))
    return np.clip(20 + 10 * i + texture, 0, 255).repeat(3, axis=-1).astype(np.uint8)


def write_video(path, n, fps=10, times_s=None, codec="libx264", size=(48, 64), options=None):
    """``n`` frames; ``times_s`` gives each frame's time stamp (a variable frame rate)."""
    fmt = {".mkv": "matroska", ".webm": "webm", ".avi": "avi"}.get(path.suffix, "mp4")
    with av.open(str(path), "w", format=fmt, options=options or {}) as container:
        stream = container.add_stream(codec, rate=fps)
        stream.height, stream.width = size
        stream.pix_fmt = "yuv420p"
        stream.codec_context.time_base = stream.time_base = Fraction(1, 1000)
        container.start_encoding()  # the header, also for a video of no frame
        for i in range(n):
            frame = av.VideoFrame.from_ndarray(_frame(i, size), format="rgb24")
            t = i / fps if times_s is None else times_s[i]
            frame.pts, frame.time_base = round(t * 1000), Fraction(1, 1000)
            for packet in stream.encode(frame):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return path


@pytest.mark.parametrize("suffix, codec", [(".mp4", "libx264"), (".mkv", "libx264"),
                                           (".webm", "libvpx-vp9"), (".avi", "mpeg4")])  # fmt: skip
def test_every_frame_in_order_with_its_time(tmp_path, suffix, codec):
    path = write_video(tmp_path / f"clip{suffix}", 12, fps=10, codec=codec)
    with open_frames(path) as frames:
        assert (frames.width, frames.height) == (64, 48)
        read = list(frames)
    assert [f.index for f in read] == list(range(12))
    np.testing.assert_allclose([f.time_s for f in read], np.arange(12) / 10, atol=2e-3)
    brightness = [f.rgb.mean() for f in read]
    np.testing.assert_allclose(brightness, 20 + 10 * np.arange(12), atol=3)
    assert all(f.rgb.shape == (48, 64, 3) and f.rgb.dtype == np.uint8 for f in read)


def test_a_variable_frame_rate_keeps_the_time_stamps(tmp_path):
    times = [0.0, 0.05, 0.2, 0.21, 0.5, 0.9]
    path = write_video(tmp_path / "vfr.mkv", len(times), fps=20, times_s=times)
    with open_frames(path) as frames:
        np.testing.assert_allclose([f.time_s for f in frames], times, atol=1e-3)


def test_a_folder_of_frames_in_natural_order(tmp_path):
    for i in (0, 1, 2, 10):  # frame10 after frame2, not between frame1 and frame2
        Image.fromarray(_frame(i)).save(tmp_path / f"frame{i}.png")
    (tmp_path / "notes.txt").write_text("not a frame")
    with open_frames(tmp_path, fps=25) as frames:
        read = list(frames)
    assert [round((f.rgb.mean() - 20) / 10) for f in read] == [0, 1, 2, 10]
    np.testing.assert_allclose([f.time_s for f in read], np.arange(4) / 25)


def test_a_frame_of_another_size_in_a_folder_is_named(tmp_path):
    Image.fromarray(_frame(0)).save(tmp_path / "a.png")
    Image.fromarray(_frame(1, (32, 32))).save(tmp_path / "b.png")
    with open_frames(tmp_path) as frames, pytest.raises(InputError, match=r"b\.png.*32 x 32"):
        list(frames)


def test_not_a_video(tmp_path):
    path = tmp_path / "notes.mp4"
    path.write_text("hello")
    with pytest.raises(InputError, match="notes.mp4: not a readable video"):
        open_frames(path)


def test_no_video_stream(tmp_path):
    path = tmp_path / "sound.mp4"
    with av.open(str(path), "w") as container:
        stream = container.add_stream("aac", rate=8000)
        silence = np.zeros((2, 1024), np.float32)
        frame = av.AudioFrame.from_ndarray(silence, format="fltp", layout="stereo")
        frame.sample_rate = 8000
        for packet in [*stream.encode(frame), *stream.encode()]:
            container.mux(packet)
    with pytest.raises(InputError, match="sound.mp4: holds no video stream"):
        open_frames(path)


def test_zero_frames(tmp_path):
    path = write_video(tmp_path / "empty.mkv", 0)
    with pytest.raises(InputError, match="empty.mkv: .*(no decodable frame|not a readable)"):
        with open_frames(path) as frames:
            list(frames)


def test_frames_over_max_pixels_are_refused_before_decoding(tmp_path, monkeypatch):
    path = write_video(tmp_path / "big.mp4", 3)
    decoded = []
    monkeypatch.setattr(av.VideoFrame, "to_ndarray", lambda *a, **k: decoded.append(1))
    with pytest.raises(InputError, match=r"big.mp4: frames of 64 x 48 = 3,072 pixels exceed"):
        open_frames(path, max_pixels=3000)
    assert decoded == []


def test_a_damaged_video_keeps_the_frames_before_the_damage(tmp_path):
    """A Matroska file cut part way: the frames before the cut decode, then one line names
    the first frame that could not be read."""
    size = (96, 128)
    path = write_video(tmp_path / "cut.mkv", 22, size=size)
    data = path.read_bytes()
    cut = tmp_path / "cut_half.mkv"
    cut.write_bytes(data[: len(data) // 2] + b"\x00" * 4096)
    read = []
    with open_frames(cut) as frames:
        try:
            for frame in frames:
                read.append(frame)
            damaged = None
        except VideoDamaged as error:
            damaged = error
    assert 0 < len(read) < 22
    np.testing.assert_allclose([f.rgb.mean() for f in read], 20 + 10 * np.arange(len(read)), atol=4)
    assert damaged is not None and damaged.frames_read == len(read)
    assert f"frame {len(read)}: cannot decode (its data are damaged)" in str(damaged)


def test_a_fifo_is_not_read(tmp_path):
    import os

    fifo = tmp_path / "pipe.mp4"
    os.mkfifo(fifo)
    with pytest.raises(InputError, match="pipe.mp4: is a FIFO"):
        open_frames(fifo)
