"""The one name lookup of every registry."""

from __future__ import annotations

import pytest

from handuq.demo.presets import DEMO_PRESETS, get_demo_preset
from handuq.models.presets import MODEL_PRESETS, get_preset
from handuq.registry import lookup
from handuq.training.config import TRAINING_PRESETS, preset_config
from handuq.uncertainty.heads import HEADS, make_head


def test_lookup_returns_the_entry_or_lists_the_valid_names():
    registry = {"a": 1, "b": 2}
    assert lookup(registry, "b", "letter") == 2
    with pytest.raises(ValueError, match=r"^unknown letter 'c'; valid: a, b$"):
        lookup(registry, "c", "letter")


@pytest.mark.parametrize(
    ("registry", "get", "what"),
    [
        (MODEL_PRESETS, get_preset, "model preset"),
        (TRAINING_PRESETS, preset_config, "training preset"),
        (DEMO_PRESETS, get_demo_preset, "demo preset"),
        (HEADS, lambda kind: make_head(kind, 8), "head kind"),
    ],
)
def test_every_registry_is_read_through_lookup(registry, get, what):
    for name in registry:
        assert get(name) is not None
    valid = ", ".join(registry)
    with pytest.raises(ValueError, match=f"^unknown {what} 'banana'; valid: {valid}$"):
        get("banana")


def test_training_presets_are_fresh_copies():
    config = preset_config("tiny")
    config.optim.lr = 123.0
    assert preset_config("tiny").optim.lr != 123.0
