"""Shared helpers for benchmark runners: timing, a printed table and a JSON record under results/.

A runner measures each candidate beside its baseline in the same process and reports the ratio;
absolute rates vary with the machine and its load, the ratio much less::

    rows = [Row("inverse kinematics", "batched", rate, baseline="loop", baseline_rate=base_rate, goal_ratio=5)]
    print(format_table(rows))
    write_results("geometry", rows, extra={"poses": 500_000})
"""

from __future__ import annotations

import json
import os
import platform
import time
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

RESULTS_DIR = Path(__file__).resolve().parent / "results"


@dataclass(frozen=True)
class Row:
    """One measured operation: its rate (items/s) and, optionally, a baseline's rate and a goal ratio."""

    operation: str
    method: str
    rate_per_s: float
    baseline: str = ""
    baseline_rate_per_s: float | None = None
    goal_ratio: float | None = None
    note: str = ""

    @property
    def ratio(self) -> float | None:
        """How many times faster than the baseline (None without one)."""
        if self.baseline_rate_per_s is None or self.baseline_rate_per_s <= 0:
            return None
        return self.rate_per_s / self.baseline_rate_per_s

    @property
    def goal_met(self) -> bool | None:
        """Whether the ratio reaches the goal (None when there is no goal)."""
        if self.goal_ratio is None or self.ratio is None:
            return None
        return self.ratio >= self.goal_ratio


def best_time_s(function: Callable[[], Any], repeats: int = 3) -> float:
    """The shortest wall time (s) of ``repeats`` calls: the least disturbed by other load."""
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        best = min(best, time.perf_counter() - start)
    return best


def interleaved_best_s(functions: Mapping[str, Callable[[], Any]], repeats: int = 3) -> dict[str, float]:
    """The shortest wall time (s) of each function, calling them in turn ``repeats`` times.

    Interleaving lets a method and its baseline see the same machine load, which keeps their ratio
    steady on a shared machine even when absolute times drift.
    """
    best = dict.fromkeys(functions, float("inf"))
    for _ in range(repeats):
        for name, function in functions.items():
            start = time.perf_counter()
            function()
            best[name] = min(best[name], time.perf_counter() - start)
    return best


def _rate(value: float | None) -> str:
    return "-" if value is None else f"{value:,.0f}"


def format_table(rows: list[Row], unit: str = "items/s") -> str:
    """The rows as an aligned text table."""
    header = ["operation", "method", unit, "baseline", f"baseline {unit}", "ratio", "goal", "met"]
    lines = [
        [
            row.operation,
            row.method,
            _rate(row.rate_per_s),
            row.baseline or "-",
            _rate(row.baseline_rate_per_s),
            "-" if row.ratio is None else f"{row.ratio:.1f}x",
            "-" if row.goal_ratio is None else f">= {row.goal_ratio:g}x",
            {None: "-", True: "yes", False: "NO"}[row.goal_met],
        ]
        for row in rows
    ]
    widths = [max(len(str(cell)) for cell in column) for column in zip(header, *lines, strict=True)]
    text_rows = [header, ["-" * width for width in widths], *lines]
    table = "\n".join("  ".join(cell.ljust(width) for cell, width in zip(r, widths, strict=True)) for r in text_rows)
    notes = [f"  {row.operation}: {row.note}" for row in rows if row.note]
    return table + ("\nnotes:\n" + "\n".join(notes) if notes else "")


def write_results(name: str, rows: list[Row], extra: dict[str, Any] | None = None) -> Path:
    """Write ``results/<name>-<UTC timestamp>.json`` and ``results/<name>-latest.json``; return the first."""
    RESULTS_DIR.mkdir(parents=True, exist_ok=True)
    now = datetime.now(UTC)
    record = {
        "benchmark": name,
        "time_utc": now.isoformat(timespec="seconds"),
        "machine": {"python": platform.python_version(), "platform": platform.platform(), "cpus": os.cpu_count()},
        "rows": [asdict(row) | {"ratio": row.ratio, "goal_met": row.goal_met} for row in rows],
        **(extra or {}),
    }
    text = json.dumps(record, indent=2)
    path = RESULTS_DIR / f"{name}-{now.strftime('%Y%m%dT%H%M%SZ')}.json"
    path.write_text(text)
    (RESULTS_DIR / f"{name}-latest.json").write_text(text)
    return path
