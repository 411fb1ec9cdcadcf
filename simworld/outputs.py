"""Run outputs (docs/outputs.md): ``summary.json`` and ``timeseries.npz``."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from simworld.rundir import write_atomically


def _clean(value: Any) -> Any:
    """JSON-safe: numpy scalars to Python, non-finite floats to ``null``."""
    if isinstance(value, dict):
        return {str(k): _clean(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_clean(v) for v in value]
    if isinstance(value, np.ndarray):
        return _clean(value.tolist())
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, complex):
        return [_clean(value.real), _clean(value.imag)]
    return value


def write_summary(directory: Path, summary: dict) -> Path:
    """Write ``summary.json`` (strict JSON: no NaN) and return its path."""
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / "summary.json"
    write_atomically(path, json.dumps(_clean(summary), indent=2, allow_nan=False) + "\n")
    return path


def write_timeseries(directory: Path, series: dict[str, np.ndarray]) -> Path:
    """Write ``timeseries.npz``: key ``t`` plus one array per metric (and states)."""
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / "timeseries.npz"
    np.savez_compressed(path, **series)
    return path
