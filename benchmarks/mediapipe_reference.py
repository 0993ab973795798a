"""MediaPipe's own pipeline on PNGs, run by a Python with mediapipe==0.10.14 (not handuq's):
``python mediapipe_reference.py IMAGE_DIR OUT.json``. Writes, per image, each hand's 21
landmarks (pixels, centres at integers) and MediaPipe's handedness label and score, and the
seconds of each ``process`` call."""

import json
import sys
import time
from pathlib import Path

import mediapipe as mp
import numpy as np
from PIL import Image

paths = sorted(Path(sys.argv[1]).glob("*.png"))
out, seconds = {}, []
solution = mp.solutions.hands.Hands(
    static_image_mode=True, max_num_hands=4, model_complexity=1, min_detection_confidence=0.5
)
with solution as hands:
    for path in paths:
        rgb = np.asarray(Image.open(path).convert("RGB"))
        start = time.perf_counter()
        result = hands.process(rgb)
        seconds.append(time.perf_counter() - start)
        height, width = rgb.shape[:2]
        found = []
        pairs = zip(result.multi_hand_landmarks or [], result.multi_handedness or [], strict=True)
        for landmarks, handedness in pairs:
            points = [[p.x * width - 0.5, p.y * height - 0.5] for p in landmarks.landmark]
            label = handedness.classification[0]
            found.append({"landmarks_px": points, "label": label.label, "score": label.score})
        out[path.name] = found
Path(sys.argv[2]).write_text(json.dumps({"images": out, "seconds": seconds}))
