"""The reports of a run: the per-class summary, ``results.json`` and ``results.md``."""

from __future__ import annotations

import datetime
import json
import os
import platform
from pathlib import Path
from typing import Any

from .cases import CLASSES


def summary(results: list[dict[str, Any]]) -> list[tuple[str, int, int]]:
    rows = []
    for klass in CLASSES:
        mine = [r for r in results if r["class"] == klass]
        if mine:
            rows.append((klass, len(mine), sum(r["status"] != "ok" for r in mine)))
    return rows


def cell(text: str) -> str:
    return text.replace("\\", "\\\\").replace("|", "\\|").replace("\n", "\\n").replace("`", "'")


def markdown(results: list[dict[str, Any]], command: str) -> str:
    broken = [r for r in results if r["status"] != "ok"]
    lines = [
        "# Hostile-input battery (`benchmarks/hostile_inputs.py`)",
        "",
        f"- date: {datetime.datetime.now().astimezone().isoformat(timespec='seconds')}",
        f"- machine: {os.cpu_count()}-core CPU ({platform.machine()}, "
        f"{platform.platform()}), shared; Python {platform.python_version()}",
        f"- command: `{command}`",
        f"- cases: {len(results)} tried, {len(broken)} BROKEN",
        "",
        "| class | tried | broken |",
        "|---|---:|---:|",
        *(f"| {k} | {n} | {b} |" for k, n, b in summary(results)),
        f"| **all** | **{len(results)}** | **{len(broken)}** |",
        "",
        "## BROKEN cases",
        "",
        "| class | case | exit | first stderr line | why BROKEN |",
        "|---|---|---:|---|---|",
        *(table_row(r, with_problems=True) for r in broken),
        "",
        "## All cases",
        "",
        "| result | class | case | expected | exit | s | first stderr line |",
        "|---|---|---|---|---:|---:|---|",
        *(table_row(r) for r in results),
        "",
    ]
    return "\n".join(lines)


def table_row(result: dict[str, Any], with_problems: bool = False) -> str:
    rc = "-" if result["rc"] is None else str(result["rc"])
    line = cell(result["stderr_line"][:200])
    if with_problems:
        why = cell("; ".join(result["problems"]))
        return f"| {result['class']} | {cell(result['name'])} | {rc} | `{line}` | {why} |"
    return (
        f"| {result['status']} | {result['class']} | {cell(result['name'])} | "
        f"{result['expect']} | {rc} | {result['seconds']} | `{line}` |"
    )


def write_reports(out: Path, results: list[dict[str, Any]], command: str) -> None:
    (out / "results.json").write_text(json.dumps(results, indent=1, ensure_ascii=False) + "\n")
    (out / "results.md").write_text(markdown(results, command))
