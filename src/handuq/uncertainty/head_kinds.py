"""The registered head kinds and the facts a run config is checked against, read from the head
modules' source (:mod:`handuq.uncertainty.heads`) without importing them: they import torch,
which takes seconds, and a config is checked before anything heavy loads.

Each ``@register_head`` class of the package is read with its class-level ``kind``,
``in_release`` and ``recommended`` literals, inheriting those it does not set from its base
classes in the package (:class:`~handuq.uncertainty.heads.base.UncertaintyHead` supplies the
defaults). The order is the registry's: the paper's release heads first, then handuq's, each
group in module order. ``tests/uncertainty/test_head_kinds.py`` checks the result against the
imported registry :data:`~handuq.uncertainty.heads.HEADS`.
"""

from __future__ import annotations

import ast
import functools
import importlib.util
from dataclasses import dataclass
from pathlib import Path

__all__ = ["HeadFacts", "head_facts", "head_kinds", "recommended_head", "release_heads"]

_FACTS = ("kind", "in_release", "recommended")


@dataclass(frozen=True)
class HeadFacts:
    """What a run config needs to know of one registered head kind."""

    kind: str
    in_release: bool  # the paper's release has it: it can train with loss.nll release
    recommended: bool  # the head the README recommends


def _registered(node: ast.ClassDef) -> bool:
    return any(
        (isinstance(d, ast.Name) and d.id == "register_head")
        or (isinstance(d, ast.Attribute) and d.attr == "register_head")
        for d in node.decorator_list
    )


def _own_facts(node: ast.ClassDef) -> dict[str, object]:
    """The literals ``kind``, ``in_release`` and ``recommended`` that the class body sets."""
    facts: dict[str, object] = {}
    for statement in node.body:
        if isinstance(statement, ast.Assign) and len(statement.targets) == 1:
            target, value = statement.targets[0], statement.value
        elif isinstance(statement, ast.AnnAssign) and statement.value is not None:
            target, value = statement.target, statement.value
        else:
            continue
        if isinstance(target, ast.Name) and target.id in _FACTS:
            facts[target.id] = ast.literal_eval(value)
    return facts


@functools.cache
def head_facts() -> dict[str, HeadFacts]:
    """``kind -> HeadFacts`` of every registered head, in the registry's order."""
    spec = importlib.util.find_spec("handuq.uncertainty.heads")
    assert spec is not None and spec.submodule_search_locations is not None
    folder = Path(next(iter(spec.submodule_search_locations)))
    classes: dict[str, tuple[ast.ClassDef, list[str]]] = {}
    registered: list[str] = []
    for path in sorted(folder.glob("*.py")):
        for node in ast.parse(path.read_text(encoding="utf-8")).body:
            if isinstance(node, ast.ClassDef):
                bases = [b.id for b in node.bases if isinstance(b, ast.Name)]
                classes[node.name] = (node, bases)
                if _registered(node):
                    registered.append(node.name)

    def resolved(name: str) -> dict[str, object]:
        node, bases = classes[name]
        facts: dict[str, object] = {}
        for base in reversed(bases):
            if base in classes:
                facts.update(resolved(base))
        return {**facts, **_own_facts(node)}

    heads = [HeadFacts(**resolved(name)) for name in registered]  # type: ignore[arg-type]
    heads.sort(key=lambda head: not head.in_release)
    return {head.kind: head for head in heads}


def head_kinds() -> tuple[str, ...]:
    """Every registered head kind, in the registry's order."""
    return tuple(head_facts())


def release_heads() -> tuple[str, ...]:
    """The kinds that the paper's release has (those that can train with ``loss.nll release``)."""
    return tuple(kind for kind, head in head_facts().items() if head.in_release)


def recommended_head() -> str:
    """The kind of the one head marked ``recommended``, a new run's default."""
    (kind,) = (kind for kind, head in head_facts().items() if head.recommended)
    return kind
