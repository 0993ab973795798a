"""``handuq demo``: the paper's study end to end on the embedded defaults.

Stages (each skipped when its output exists, so a rerun resumes): synthetic data in FreiHAND's
layout -> the shipped backbone's features of the training crops (a frozen backbone's, computed
once) -> a fine-tune of each variant from that backbone -> evaluation of every variant on the
held-out split -> ``report.md`` with the paper's tables and figures. The modules, each using
only those before it: ``presets`` (sizes, variants), ``layout`` (the output folder and a run's
result), ``figures``, ``report`` (filling the template ``report.md``), ``run`` (the stages).
See :func:`handuq.demo.run.run_demo`.
"""

from handuq.demo.presets import DEMO_PRESETS, VARIANTS, DemoPreset, Variant
from handuq.demo.run import run_demo

__all__ = ["DEMO_PRESETS", "VARIANTS", "DemoPreset", "Variant", "run_demo"]
