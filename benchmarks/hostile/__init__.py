"""The hostile-input battery of ``benchmarks/hostile_inputs.py`` (its runner): the cases,
one module per class of input, and :func:`all_cases`, every case in the battery's order.

- :mod:`.cases`, :mod:`.commands`: the case machinery, setup helpers and argv builders;
- :mod:`.clean`, :mod:`.output_paths`, :mod:`.checkpoints`, :mod:`.boxes`,
  :mod:`.evaluate_inputs`, :mod:`.readers`, :mod:`.config`, :mod:`.pickle_readers`,
  :mod:`.images`, :mod:`.limits`, :mod:`.malicious`, :mod:`.signals` and the second battery's
  :mod:`.image_modes`, :mod:`.both_or_neither`, :mod:`.locks`, :mod:`.shutdown`,
  :mod:`.slow_refusals`, :mod:`.not_files`, :mod:`.memory`, :mod:`.messages`,
  :mod:`.silent_values`: the cases;
- :mod:`.fixtures`: building and reading the shared fixtures;
- :mod:`.runner`, :mod:`.checks`, :mod:`.report`: running and checking a case, the reports.
"""

from __future__ import annotations

from .both_or_neither import both_or_neither_cases
from .boxes import box_cases
from .cases import Case, Fx
from .checkpoints import checkpoint_cases
from .clean import clean_cases
from .config import config_cases
from .evaluate_inputs import evaluate_pred_cases, uncertainty_json_cases, uncertainty_npz_cases
from .image_modes import image_modes_cases
from .images import image_cases
from .limits import other_limit_cases, synth_limit_cases, training_limit_cases
from .locks import locks_cases
from .malicious import malicious_cases
from .memory import memory_cases
from .messages import messages_cases
from .not_files import not_files_cases
from .output_paths import output_cases
from .pickle_readers import pickle_reader_cases
from .readers import boxes_reader_cases, evaluate_reader_cases
from .shutdown import shutdown_cases
from .signals import signal_cases
from .silent_values import silent_values_cases
from .slow_refusals import slow_refusals_cases


def all_cases(fx: Fx) -> list[Case]:
    return [
        *clean_cases(fx),
        *output_cases(fx),
        *checkpoint_cases(fx),
        *box_cases(fx),
        *evaluate_pred_cases(fx),
        *uncertainty_json_cases(fx),
        *uncertainty_npz_cases(fx),
        *boxes_reader_cases(fx),
        *evaluate_reader_cases(fx),
        *config_cases(fx),
        *pickle_reader_cases(fx),
        *image_cases(fx),
        *synth_limit_cases(),
        *training_limit_cases(fx),
        *other_limit_cases(fx),
        *malicious_cases(fx),
        *signal_cases(fx),
        *image_modes_cases(fx),
        *both_or_neither_cases(fx),
        *locks_cases(fx),
        *shutdown_cases(fx),
        *slow_refusals_cases(fx),
        *not_files_cases(fx),
        *memory_cases(fx),
        *messages_cases(fx),
        *silent_values_cases(fx),
    ]
