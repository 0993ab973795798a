"""Frames in order, streamed: a video file through PyAV's decoder (FFmpeg: mp4, mkv, webm,
avi, mov, ...) or a folder of images sorted by name.

Example::

    from handuq.inference.video import open_frames

    with open_frames("clip.mp4") as frames:
        for frame in frames:  # one decoded frame at a time
            frame.index, frame.time_s, frame.rgb  # (H, W, 3) uint8

Time stamps: a video's frames carry their presentation times (``pts * time_base``), so a
variable frame rate is kept; a frame without one, or one not after its predecessor, is placed
one nominal frame period after it. A folder's images are ``index / fps`` apart.

Bad input: the file is opened through the one regular-file reader
(:func:`handuq.fileio.open_regular_file`); a file that is not a video, holds no video stream
or no frame, or whose frames exceed ``max_pixels`` is refused before any frame is decoded. A
video damaged part way yields every frame decoded before the damage, then raises
:class:`VideoDamaged` naming the first frame it could not decode: a frame the decoder marks
corrupt, a decoding error, or a file that ends before the duration its header states (a
truncated file). An MP4 whose index (``moov``) was at its end and is cut off cannot be read
at all.
"""

from __future__ import annotations

import os
import re
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import IO

import av
import numpy as np

from handuq.errors import InputError
from handuq.fileio import open_regular_file
from handuq.inference.inputs import load_image
from handuq.inference.limits import DEFAULT_MAX_PIXELS, MIN_SIDE_PX

__all__ = ["DEFAULT_FPS", "Frame", "FrameSource", "VideoDamaged", "open_frames"]

DEFAULT_FPS = 30.0
IMAGE_SUFFIXES = frozenset({".jpg", ".jpeg", ".png", ".bmp", ".webp", ".tif", ".tiff"})


class VideoDamaged(InputError):
    """A video that stops decoding part way; ``frames_read`` frames were good."""

    def __init__(self, path: str | os.PathLike[str], frames_read: int, reason: str) -> None:
        super().__init__(path, f"frame {frames_read}: cannot decode ({reason}); "
                         f"{frames_read} frames before it were read")  # fmt: skip
        self.frames_read = frames_read


@dataclass(frozen=True)
class Frame:
    """One frame: ``index`` from 0, ``time_s`` its time stamp, ``rgb (H, W, 3)`` uint8."""

    index: int
    time_s: float
    rgb: np.ndarray


def _natural_key(name: str) -> list[object]:
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", name)]


class FrameSource:
    """An open video or image folder; iterate it once for its frames, then close it.

    Attributes:
        path: the video file or folder; width, height: the frame size, px (a folder's: its
        first image's); fps: the nominal frame rate; num_frames: the frame count the container
        states (``None`` when it states none).
    """

    def __init__(
        self,
        path: Path,
        max_pixels: int,
        fps: float | None,
    ) -> None:
        self.path = path
        self.max_pixels = int(max_pixels)
        self._handle: IO[bytes] | None = None
        self._container: av.container.InputContainer | None = None
        if path.is_dir():
            self._images = sorted(
                (p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES),
                key=lambda p: _natural_key(p.name),
            )
            if not self._images:
                raise InputError(path, "no image files in this folder (.jpg, .png, ...)")
            first = load_image(self._images[0], max_pixels=self.max_pixels)
            self.height, self.width = first.shape[:2]
            self.fps = float(fps or DEFAULT_FPS)
            self.num_frames: int | None = len(self._images)
        else:
            self._images = []
            self._open_video(fps)

    def _open_video(self, fps: float | None) -> None:
        self._handle = open_regular_file(self.path)
        try:
            self._container = av.open(self._handle, mode="r")
        except (av.FFmpegError, ValueError, OSError) as error:
            self.close()
            raise InputError(self.path, f"not a readable video ({_reason(error)})") from None
        streams = self._container.streams.video
        if not streams:
            self.close()
            raise InputError(self.path, "holds no video stream")
        stream = streams[0]
        # slice threads only: with frame threads a damaged frame may come back as a copy of the
        # one before it, depending on the threads' timing (1 in 20 reads of a cut file, loaded)
        stream.thread_type = "SLICE"
        self._stream = stream
        self.width, self.height = int(stream.codec_context.width), int(stream.codec_context.height)
        if self.width * self.height > self.max_pixels:
            self.close()
            raise InputError(
                self.path,
                f"frames of {self.width} x {self.height} = {self.width * self.height:,} pixels "
                f"exceed --max-pixels {self.max_pixels:,}",
            )
        if min(self.width, self.height) < MIN_SIDE_PX:
            self.close()
            raise InputError(
                self.path, f"frames of {self.width} x {self.height} px: a side under {MIN_SIDE_PX}"
            )
        rate = stream.average_rate or stream.base_rate or stream.guessed_rate
        self.fps = float(fps or (float(rate) if rate else DEFAULT_FPS))
        self.num_frames = int(stream.frames) or None

    def __iter__(self) -> Iterator[Frame]:
        if self._images:
            yield from self._image_frames()
        else:
            yield from self._video_frames()

    def _image_frames(self) -> Iterator[Frame]:
        for index, image_path in enumerate(self._images):
            rgb = load_image(image_path, max_pixels=self.max_pixels)
            if rgb.shape[:2] != (self.height, self.width):
                raise InputError(
                    image_path,
                    f"{rgb.shape[1]} x {rgb.shape[0]} px, unlike the folder's first image "
                    f"({self.width} x {self.height})",
                    sample=index,
                )
            yield Frame(index, index / self.fps, rgb)

    def _video_frames(self) -> Iterator[Frame]:
        assert self._container is not None
        index, first_time, last_time = 0, 0.0, -np.inf
        period = 1.0 / self.fps
        decoded = self._container.decode(self._stream)
        while True:
            try:
                frame = next(decoded)
                if frame.is_corrupt:  # the decoder concealed damage: not a frame to trust
                    raise VideoDamaged(self.path, index, "its data are damaged")
                rgb = frame.to_ndarray(format="rgb24")
            except StopIteration:
                break
            except (av.FFmpegError, ValueError, OSError, MemoryError) as error:
                raise VideoDamaged(self.path, index, _reason(error)) from None
            if rgb.shape[:2] != (self.height, self.width):
                raise VideoDamaged(self.path, index, f"frame size changed to {rgb.shape[1]} x "
                                   f"{rgb.shape[0]}")  # fmt: skip
            time_s = frame.time
            if time_s is None or not np.isfinite(time_s) or time_s <= last_time:
                time_s = last_time + period if np.isfinite(last_time) else 0.0
            last_time = float(time_s)
            first_time = last_time if index == 0 else first_time
            yield Frame(index, last_time, rgb)
            index += 1
        if index == 0:
            raise InputError(self.path, "holds no decodable frame")
        stated = self._stated_duration_s()
        step = (last_time - first_time) / (index - 1) if index > 1 else period  # mean period
        if stated is not None and last_time + step < stated - step - 1e-6:
            raise VideoDamaged(self.path, index, f"the file ends at {last_time + step:.3f} s "
                               f"of its stated {stated:.3f} s: truncated")  # fmt: skip

    def _stated_duration_s(self) -> float | None:
        """The video stream's duration as its header states it (``None``: not stated)."""
        stream = self._stream
        if stream.duration and stream.time_base:
            return float(stream.duration * stream.time_base)
        tag = (stream.metadata or {}).get("DURATION")
        if tag:
            try:
                hours, minutes, seconds = tag.split(":")
                return 3600.0 * int(hours) + 60.0 * int(minutes) + float(seconds)
            except ValueError:
                return None
        assert self._container is not None
        if len(self._container.streams) == 1 and self._container.duration:
            return self._container.duration / 1e6
        return None

    def close(self) -> None:
        """Release the decoder and the file (also when iteration stopped early)."""
        if self._container is not None:
            self._container.close()
            self._container = None
        if self._handle is not None:
            self._handle.close()
            self._handle = None

    def __enter__(self) -> FrameSource:
        return self

    def __exit__(
        self,
        kind: type[BaseException] | None,
        error: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        self.close()


def _reason(error: BaseException) -> str:
    text = getattr(error, "strerror", None) or str(error) or type(error).__name__
    return text.splitlines()[0][:200]


def open_frames(
    path: str | os.PathLike[str],
    max_pixels: int = DEFAULT_MAX_PIXELS,
    fps: float | None = None,
) -> FrameSource:
    """Open a video file or an image folder (see the module docstring); ``fps`` overrides the
    nominal rate (a folder's default: :data:`DEFAULT_FPS`)."""
    if fps is not None and not (np.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be a positive number, got {fps}")
    path = Path(path)
    if not path.exists() and not path.is_symlink():
        raise InputError(path, "file not found")
    return FrameSource(path, max_pixels, fps)
