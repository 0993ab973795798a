"""``handuq demo``: the paper's study end to end on the embedded defaults.

Stages (each skipped when its output exists, so a rerun resumes): synthetic data in FreiHAND's
layout -> a deterministic pre-training (our stand-in for pretrained HaMeR) -> a fine-tune of
each variant from it -> evaluation of every variant on the held-out split -> ``report.md`` with
the paper's tables and figures. See :func:`handuq.demo.run.run_demo`.
"""

from handuq.demo.presets import DEMO_PRESETS, VARIANTS, DemoPreset, Variant
from handuq.demo.run import run_demo

__all__ = ["DEMO_PRESETS", "VARIANTS", "DemoPreset", "Variant", "run_demo"]
