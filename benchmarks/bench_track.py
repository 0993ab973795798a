"""Speed and memory of ``handuq track`` on the CPU: frames per second end to end for one hand in
a 640 x 480 video with the shipped checkpoint, the share of each stage, and the peak memory of
a 10x longer video (streamed: it must not grow).

    .venv/bin/python benchmarks/bench_track.py --out /tmp/bench_track

Stages are timed inside one run by wrapping the functions the tracker calls (decode, detection,
the patch tracking, the model, the fusion, the JSON line); the end-to-end rate is the
command's own wall time over its frames (``--smoother causal --no-overlay``).
"""

from __future__ import annotations

import argparse
import os
import platform
import resource
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

from handuq.data.sequences import SequenceConfig, generate_sequences


def _video(out: Path, frames: int) -> Path:
    data = out / f"one_hand_{frames}"
    if not (data / "sequences.json").is_file():
        config = SequenceConfig(two_hand_rate=0.0, enter_exit_rate=0.0)
        generate_sequences(data, 0, 0, 1, frames=frames, seed=3, config=config, workers=2)
    return data / "evaluation" / "00000.mp4"


def stage_times(video: Path, out: Path) -> dict[str, float]:
    """Seconds per frame of each stage, from one in-process causal run."""
    import handuq.inference.track_output as track_output
    import handuq.inference.tracker as tracker_module
    import handuq.inference.video as video_module
    from handuq.inference.detect import HandDetector
    from handuq.inference.images import Predictor
    from handuq.inference.tracker import DEFAULT_CHECKPOINT, default_motion
    from handuq.temporal.kalman import CausalFilter

    totals: dict[str, float] = defaultdict(float)

    def timed(name, function):
        def wrapper(*args, **kwargs):
            start = time.perf_counter()
            try:
                return function(*args, **kwargs)
            finally:
                totals[name] += time.perf_counter() - start

        return wrapper

    predictor = Predictor.from_checkpoint(DEFAULT_CHECKPOINT)
    detector = HandDetector(max_hands=2)
    predictor.predict = timed("model (crops, network, float64 covariances)", predictor.predict)
    detector.detect = timed("detection", detector.detect)
    tracker_module.follow_patch = timed("patch tracking", tracker_module.follow_patch)
    CausalFilter.update = timed("fusion", CausalFilter.update)
    track_output.TrackOutputs.write = timed("JSON line", track_output.TrackOutputs.write)
    video_module.FrameSource._video_frames = _timed_iterator(
        video_module.FrameSource._video_frames, totals, "decode"
    )
    start = time.perf_counter()
    track_output.track_video(video, predictor, detector, default_motion("causal"), out / "stages",
                             smoother="causal", overlay=False)  # fmt: skip
    wall = time.perf_counter() - start
    frames = sum(1 for _ in (out / "stages" / f"{video.stem}.jsonl").open())
    result = {name: seconds / frames for name, seconds in totals.items()}
    result["all (in process)"] = wall / frames
    return result


def _timed_iterator(method, totals, name):
    def wrapper(self):
        iterator = method(self)
        while True:
            start = time.perf_counter()
            try:
                item = next(iterator)
            except StopIteration:
                totals[name] += time.perf_counter() - start
                return
            totals[name] += time.perf_counter() - start
            yield item

    return wrapper


def command(video: Path, out: Path, extra: list[str]) -> tuple[float, float]:
    """``(wall s, peak RSS MiB)`` of ``handuq track`` in a fresh process."""
    script = (
        "import resource, sys, time\n"
        "from handuq.cli import main\n"
        "start = time.perf_counter()\n"
        "code = main(sys.argv[1:])\n"
        "print(time.perf_counter() - start, "
        "resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)\n"
        "sys.exit(code)\n"
    )
    args = ["track", str(video), "--out", str(out), "--quiet", *extra]
    done = subprocess.run([sys.executable, "-c", script, *args], check=True,
                          capture_output=True, text=True)  # fmt: skip
    wall, rss = done.stdout.strip().splitlines()[-1].split()
    return float(wall), float(rss)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--frames", type=int, default=300)
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    video = _video(args.out, args.frames)
    long_video = _video(args.out, 10 * args.frames)
    print(f"machine: {platform.machine()} {platform.platform()}, {os.cpu_count()} cores; "
          f"load {os.getloadavg()[0]:.2f}")  # fmt: skip
    for name, seconds in stage_times(video, args.out).items():
        print(f"{name:>45s}: {1000 * seconds:7.2f} ms/frame")
    for smoother in ("causal", "offline"):
        wall, rss = command(video, args.out / f"cmd_{smoother}",
                            ["--smoother", smoother, "--no-overlay"])  # fmt: skip
        print(f"handuq track --smoother {smoother} --no-overlay, {args.frames} frames: "
              f"{wall:.1f} s, {args.frames / wall:.1f} frames/s end to end (start-up included),"
              f" peak RSS {rss:.0f} MiB")  # fmt: skip
    for frames, path in ((args.frames, video), (10 * args.frames, long_video)):
        wall, rss = command(path, args.out / f"mem_{frames}", ["--smoother", "causal",
                                                                 "--no-overlay"])  # fmt: skip
        print(f"causal, {frames} frames: {wall:.1f} s, peak RSS {rss:.0f} MiB")
    print(f"self peak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB")


if __name__ == "__main__":
    main()
