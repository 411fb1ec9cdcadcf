"""What every benchmark target shares: the machine, CPU of child processes, JSON output."""

from __future__ import annotations

import json
import math
import os
import platform
import resource
from pathlib import Path
from typing import Any

import numpy as np


def machine() -> dict:
    """Python, CPU count (and the cores this process may use), processor."""
    return {
        "python": platform.python_version(),
        "cpus": os.cpu_count(),
        "cores_usable": len(os.sched_getaffinity(0)),
        "processor": platform.machine(),
        "load_average_1min": round(os.getloadavg()[0], 2),
    }


def children_cpu() -> float:
    """CPU seconds (user + system) of every child process that has ended and been reaped."""
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def descendants(pid: int | None = None) -> list[int]:
    """Every live descendant of ``pid`` (default: this process), from ``/proc``."""
    found: list[int] = []
    pending = [os.getpid() if pid is None else pid]
    while pending:
        parent = pending.pop()
        try:
            tasks = list(Path(f"/proc/{parent}/task").iterdir())
        except OSError:
            continue
        for task in tasks:
            try:
                children = [int(p) for p in (task / "children").read_text().split()]
            except OSError:
                continue
            found.extend(children)
            pending.extend(children)
    return found


def process_cpu(pids: list[int]) -> float:
    """CPU seconds (user + system) so far of the processes ``pids`` (gone ones count 0)."""
    tick = os.sysconf("SC_CLK_TCK")
    total = 0
    for pid in pids:
        try:
            fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        total += int(fields[11]) + int(fields[12])  # utime, stime (fields 14, 15)
    return total / tick


def verdict(value: float | None, bound: float, at_most: bool = True) -> str:
    """``met`` or ``missed`` (``not measured`` without a value)."""
    if value is None:
        return "not measured"
    return "met" if (value <= bound if at_most else value >= bound) else "missed"


def rounded(value: float | None, digits: int = 4) -> float | None:
    """``value`` to ``digits`` significant digits; ``None`` stays ``None``."""
    if value is None or not math.isfinite(value):
        return None
    return float(f"{value:.{digits}g}")


def clean(value: Any) -> Any:
    """JSON-safe: numpy scalars to Python, non-finite floats to ``null``."""
    if isinstance(value, dict):
        return {str(k): clean(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [clean(v) for v in value]
    if isinstance(value, np.ndarray):
        return clean(value.tolist())
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def to_json(report: dict) -> str:
    """The report as strict JSON (no NaN), indented by 2."""
    return json.dumps(clean(report), indent=2, allow_nan=False)
