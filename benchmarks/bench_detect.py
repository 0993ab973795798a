"""The hand detector on synthetic photos with known hands; agreement with MediaPipe; timings.

Run::

    OMP_NUM_THREADS=2 taskset -c 0,1 python benchmarks/bench_detect.py --scenes 200 \
        --mediapipe-python /tmp/mpvenv/bin/python --out benchmarks/RESULTS_detect.md

``--mediapipe-python``: a Python with ``mediapipe==0.10.14`` installed (never handuq's venv);
it runs ``benchmarks/mediapipe_reference.py`` on the same images. Scenes:
:func:`handuq.data.detection_scenes.detection_scenes` (seed 0, 512 x 512). Timings: median
over the scenes, this machine's CPU threads as given by the environment.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np
from PIL import Image

from handuq.data.detection_scenes import detection_scenes
from handuq.evaluation.detection import box_iou_xyxy, score_detections
from handuq.inference.detect import HandDetector

REFERENCE = Path(__file__).with_name("mediapipe_reference.py")


def _mediapipe_agreement(python: str, scenes: list, found: list) -> dict[str, float]:
    """Box IoU and side agreement of our hands with MediaPipe's own pipeline's."""
    with tempfile.TemporaryDirectory() as folder:
        for i, scene in enumerate(scenes):
            Image.fromarray(scene.image_rgb).save(Path(folder) / f"{i:04d}.png")
        result = Path(folder) / "mediapipe.json"
        subprocess.run([python, str(REFERENCE), folder, str(result)], check=True)
        reference = json.loads(result.read_text())
    ious, sides, counts = [], [], [0, 0]
    for i, hands in enumerate(found):
        theirs = reference["images"][f"{i:04d}.png"]
        counts[0] += len(hands)
        counts[1] += len(theirs)
        for hand in theirs:
            points = np.asarray(hand["landmarks_px"])
            box = (*points.min(0), *points.max(0))
            overlaps = [box_iou_xyxy(box, h.box_xyxy_px) for h in hands]
            ious.append(max(overlaps, default=0.0))
            if overlaps:
                mine = hands[int(np.argmax(overlaps))]
                sides.append(mine.is_right == (hand["label"] == "Left"))  # theirs is mirrored
    return {
        "hands_ours": counts[0],
        "hands_mediapipe": counts[1],
        "mean_iou": float(np.mean(ious)),
        "share_iou_0.9": float(np.mean(np.asarray(ious) >= 0.9)),
        "side_agreement": float(np.mean(sides)),
        "mediapipe_median_s": float(np.median(reference["seconds"])),
    }


def _predict_seconds(preset: str, scenes: list, detector: HandDetector) -> float:
    """Median seconds of detection plus HaMeR on every found hand, per photo."""
    from handuq.inference.images import HandBox, Predictor
    from handuq.models import build_model

    predictor = Predictor(build_model(preset))
    times = []
    for scene in scenes:
        start = time.perf_counter()
        hands = detector.detect(scene.image_rgb)
        predictor.predict(
            [scene.image_rgb], boxes=[[HandBox(h.box_xyxy_px, h.is_right) for h in hands]]
        )
        times.append(time.perf_counter() - start)
    return float(np.median(times))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--mediapipe-python")
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    scenes = detection_scenes(args.scenes, seed=args.seed)
    detector = HandDetector()
    found, seconds = [], []
    for scene in scenes:
        start = time.perf_counter()
        found.append(detector.detect(scene.image_rgb))
        seconds.append(time.perf_counter() - start)
    scores = score_detections(scenes, found)
    lines = [
        f"# Hand detector: {args.scenes} synthetic 512 x 512 scenes (seed {args.seed})",
        "",
        f"- hands {scores.hands}; recall at IoU 0.5 {scores.recall:.3f}; mean IoU "
        f"{scores.mean_iou:.3f}; false hands per hand-free image "
        f"{scores.false_per_empty_image:.3f}",
        f"- side accuracy: back views {scores.side_accuracy_back:.3f} "
        f"({scores.back_hands_matched} matched), palm views {scores.side_accuracy_palm:.3f} "
        f"({scores.palm_hands_matched} matched), all views {scores.side_accuracy_all:.3f}",
        f"- detection seconds per image: median {np.median(seconds):.4f}, "
        f"95th percentile {np.percentile(seconds, 95):.4f}",
    ]
    if args.mediapipe_python:
        agreement = _mediapipe_agreement(args.mediapipe_python, scenes, found)
        lines.append(f"- agreement with mediapipe 0.10.14: {json.dumps(agreement)}")
    for preset in ("tiny", "wide-cnn"):
        seconds_per_photo = _predict_seconds(preset, scenes[: min(20, len(scenes))], detector)
        lines.append(
            f"- predict per photo (detection + {preset}): median {seconds_per_photo:.3f} s"
        )
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out:
        args.out.write_text(text)


if __name__ == "__main__":
    main()
