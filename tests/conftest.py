"""Shared by every test: under ``pytest -n 2 --dist loadgroup`` (``make test``) each worker
computes with one thread, and the tests that share an expensive fixture run in one worker, so
that it is built once: those of one file that read a module-scoped fixture, and every test of
the demo's session run."""

import os

import pytest

if os.environ.get("PYTEST_XDIST_WORKER"):
    # two workers on two cores: one math thread each, and in the commands they start
    for _variable in ("OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(_variable, "1")

# session fixtures costing minutes: every test that reads one runs in the same worker
_ONE_WORKER_SESSION_FIXTURES = ("demo_out",)


def _group(item: pytest.Item) -> str | None:
    fixtures = getattr(item, "_fixtureinfo", None)
    if fixtures is None:
        return None
    for name in _ONE_WORKER_SESSION_FIXTURES:
        if name in fixtures.name2fixturedefs:
            return name
    for definitions in fixtures.name2fixturedefs.values():
        if definitions[-1].scope in ("module", "class"):
            return item.nodeid.split("::")[0]  # its file
    return None


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    for item in items:
        group = _group(item)
        if group is not None:
            item.add_marker(pytest.mark.xdist_group(group))
