"""The deterministic baseline: a pose without uncertainty (Table 1's ``d_f d_o`` row)."""

from __future__ import annotations

from torch import Tensor

from handuq.uncertainty.heads.base import UncertaintyHead, register_head

__all__ = ["DeterministicHead"]


@register_head
class DeterministicHead(UncertaintyHead):
    """No uncertainty: returns ``(mean, None)`` (Table 1's ``d_f d_o`` row)."""

    kind = "deterministic"
    in_release = True
    predicts_uncertainty = False

    @classmethod
    def formula(cls, d_f: int, d_o: int) -> tuple[str, int]:
        return "d_f d_o", d_f * d_o

    def distribution(self, features: Tensor, mean: Tensor) -> None:
        return None
