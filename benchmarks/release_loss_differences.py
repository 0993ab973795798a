"""How far each of handuq's own loss settings moves the ``paper`` preset's loss from the release's.

On the release's fixed inputs (``tests/training/release_losses/``), every term goes through
``HandPoseLightning.step`` as ``tests/training/test_release_loss.py`` runs it: first with the
preset (the release's values), then with one of handuq's settings over it. Prints a Markdown
table: the setting, the term it moves, the release's value, handuq's, and the relative change.

    .venv/bin/python benchmarks/release_loss_differences.py
"""

from __future__ import annotations

import importlib.util
import sys
from dataclasses import replace
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

# (setting over the preset, variant, scenario, term of terms.json)
CASES = [
    ({"uncertainty_target": "centroid"}, "diag", "offset_3cm", "loss_keypoints_3d"),
    ({"uncertainty_target": "centroid"}, "ours", "offset_3cm", "loss_keypoints_3d"),
    ({"uncertainty_target": "centroid"}, "ours", "offset_3cm", "loss_sample_mean_keypoints_3d"),
    (
        {"uncertainty_target": "centroid"},
        "ours_wo_linear",
        "offset_3cm",
        "loss_sample_mean_keypoints_3d",
    ),
    ({"nll": "paper"}, "diag", "same_frame", "loss_keypoints_3d"),
    ({"nll": "paper"}, "full", "same_frame", "loss_keypoints_3d"),
    ({"nll": "paper"}, "full", "fractional_conf3d", "loss_keypoints_3d"),
    ({"discriminator_norm": "real"}, "diag", "same_frame", "loss_disc"),
    ({"adversarial": 0.0}, "diag", "same_frame", "total"),
]


def _release_test_module():  # noqa: ANN202 - a module
    path = REPO / "tests" / "training" / "test_release_loss.py"
    spec = importlib.util.spec_from_file_location("test_release_loss", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _value(fixture, terms: dict, name: str) -> float:  # noqa: ANN001 - the test module
    if name == "total":
        return terms["loss"].item()
    if name in fixture.ADVERSARIAL:
        return terms[fixture.ADVERSARIAL[name]].item()
    return terms[fixture.TERM[name][0]].item()


def main() -> int:
    fixture = _release_test_module()
    from handuq.training.config import preset_config

    preset = preset_config("paper").loss
    print("| handuq's setting over the preset | variant | scenario | term | release | handuq "
          "| relative change |")  # fmt: skip
    print("|---|---|---|---|---:|---:|---:|")
    for setting, variant, scenario, name in CASES:
        release = _value(fixture, fixture._step(variant, scenario), name)
        ours = _value(fixture, fixture._step(variant, scenario, replace(preset, **setting)), name)
        ((key, value),) = setting.items()
        print(
            f"| `loss.{key}: {value}` | {variant} | {scenario} | `{name}` | {release:.6g} "
            f"| {ours:.6g} | {ours / release - 1:+.3g} |"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
