"""Planning a sweep: the command line's seeds and grid, and every run's description,
built and checked before anything runs.

Part of :mod:`flowswarm.sweep` (docs/studies.md).
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import re
import traceback
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

from agent import __version__
from agent.errors import ConfigError, UnstableConsensusError
from agent.spec import RunSpec, load_spec, parse_override

#: Failures of building a description that make a failed row rather than a refusal.
UNRUNNABLE = (UnstableConsensusError,)
#: Most runs one sweep takes.
MAX_RUNS = 1_000_000
# -- the command line's seeds and grid ---------------------------------------------------


def parse_seeds(text: str) -> list[int]:
    """``"0,1,2"``, ``"0-99"`` (both ends included) or mixes like ``"0-3,7"``.

    Raises
    ------
    ValueError
        Anything else: an empty item, a negative or non-integer seed, a range that
        runs backwards, a seed given twice, more than :data:`MAX_RUNS` seeds.
    """
    seeds: list[int] = []
    for part in text.split(","):
        match = re.fullmatch(r"\s*(\d+)\s*(?:-\s*(\d+)\s*)?", part)
        if match is None:
            raise ValueError(
                f"--seeds {text!r}: {part.strip()!r} is not a seed or a range A-B (seeds "
                "are integers >= 0: 0,1,2 or 0-99 or 0-3,7)")
        low = int(match[1])
        high = low if match[2] is None else int(match[2])
        if high < low:
            raise ValueError(f"--seeds {text!r}: the range {part.strip()} runs backwards")
        if len(seeds) + high - low + 1 > MAX_RUNS:
            raise ValueError(f"--seeds {text!r}: more than {MAX_RUNS} seeds")
        seeds.extend(range(low, high + 1))
    twice = sorted({seed for seed in seeds if seeds.count(seed) > 1}) if \
        len(set(seeds)) != len(seeds) else []
    if twice:
        raise ValueError(f"--seeds {text!r}: seed {twice[0]} is given twice")
    return seeds


def split_values(raw: str) -> list[str]:
    """``V1,V2,...`` split at the commas outside brackets, braces and quotes."""
    parts, current, depth, quote = [], [], 0, ""
    for char in raw:
        if quote:
            quote = "" if char == quote else quote
        elif char in "\"'":
            quote = char
        elif char in "[{":
            depth += 1
        elif char in "]}":
            depth -= 1
        elif char == "," and depth == 0:
            parts.append("".join(current).strip())
            current = []
            continue
        current.append(char)
    parts.append("".join(current).strip())
    return parts


def parse_grid(items: Sequence[str]) -> list[tuple[str, list[str]]]:
    """``["consensus.method=pi,ratio", ...]`` -> ``[("consensus.method", ["pi", "ratio"])]``.

    A value is read as TOML, as ``--set`` reads it (``pi`` needs no quotes; a list
    value ``[1, 2]`` may hold commas). Keys are checked against the schema later,
    by :func:`plan_sweep`.
    """
    grid: list[tuple[str, list[str]]] = []
    for item in items:
        name, sep, raw = item.partition("=")
        key = name.strip()
        if not sep or not re.fullmatch(r"[A-Za-z_]\w*\.[A-Za-z_]\w*", key):
            raise ValueError(f"--grid expects section.key=V1,V2,..., got {item!r}")
        values = split_values(raw)
        if any(not value for value in values):
            raise ValueError(f"--grid {item!r}: an empty value (values are separated by "
                             "commas: --grid consensus.method=pi,ratio)")
        if any(key == seen for seen, _ in grid):
            raise ValueError(f"--grid {key} is given twice: list all its values in one "
                             f"--grid {key}=V1,V2,...")
        if len(set(values)) != len(values):
            raise ValueError(f"--grid {item!r}: a value is given twice")
        grid.append((key, values))
    return grid


# -- the plan: every run's description, checked before anything runs --------------------


@lru_cache(maxsize=1)
def code_hash() -> str:
    """A hash of the code that computes a run (the four packages' Python files): a result
    computed by other code, even of the same version, is never taken for this code's."""
    digest = hashlib.sha256()
    root = Path(__file__).resolve().parents[2]  # flowswarm/sweep/plan.py -> the repository
    paths = [path for package in ("topologies", "agent", "simworld")
             for path in sorted((root / package).glob("*.py"))]
    if not paths:
        raise RuntimeError(f"no code to hash under {root}")
    for path in paths:
        digest.update(path.name.encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()[:16]


def run_key(spec: RunSpec) -> str:
    """What identifies a run's result: the complete description, the flowswarm version and
    the code.

    A hash of ``spec.to_dict()`` as canonical JSON with the version and
    :func:`code_hash`, so a changed default, a changed ``--set``, a new version
    or changed code never reuses an old row.
    """
    text = json.dumps({"flowswarm": __version__, "code": code_hash(), "run": spec.to_dict()},
                      sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


@dataclass(frozen=True)
class Run:
    """One run of a sweep: a seed of a grid cell, and its description."""

    index: int  #: position in the sweep: cells in grid order, seeds within a cell
    cell: int
    seed: int
    labels: tuple[tuple[str, str], ...]  #: (grid key, value as given) of the cell
    spec: RunSpec | None  #: ``None`` when the description cannot run (``error`` says why)
    key: str  #: :func:`run_key`, ``""`` without a spec
    error: str = ""


@dataclass(frozen=True)
class Plan:
    """A checked sweep: what it runs, in order."""

    scenario: str
    seeds: list[int]
    grid: list[tuple[str, list[str]]]
    sets: list[str]
    agents: int | None
    duration: float | None
    runs: list[Run]

    @property
    def grid_keys(self) -> list[str]:
        return [key for key, _ in self.grid]

    @property
    def cells(self) -> list[tuple[tuple[str, str], ...]]:
        return _cells(self.grid)

    def describe(self) -> dict[str, Any]:
        return {"scenario": self.scenario, "seeds": self.seeds,
                "grid": [[key, values] for key, values in self.grid], "set": self.sets,
                "agents": self.agents, "duration": self.duration, "runs": len(self.runs)}


def _cells(grid: list[tuple[str, list[str]]]) -> list[tuple[tuple[str, str], ...]]:
    """The grid's cells in order (the last key varies fastest): ``((key, value), ...)``."""
    keys = [key for key, _ in grid]
    return [tuple(zip(keys, texts, strict=True))
            for texts in itertools.product(*(values for _, values in grid))]


def _labels_text(labels: Sequence[tuple[str, str]]) -> str:
    return ", ".join(f"{key}={value}" for key, value in labels)


def describe_error(error: BaseException) -> str:
    """One line: the error's class and message (and where, for a bug rather than a refusal)."""
    text = f"{type(error).__name__}: {error}".replace("\r", " ").replace("\n", " ")
    if not isinstance(error, ValueError | ArithmeticError) and error.__traceback__:
        frame = traceback.extract_tb(error.__traceback__)[-1]
        text += f" (at {Path(frame.filename).name}:{frame.lineno})"
    return text[:1000]


def _check_flow(spec: RunSpec, where: str) -> None:
    """The ``[flow]`` section's keys, which only the world's flow builder knows."""
    from simworld.truth import build_flow

    try:
        build_flow(spec)
    except ConfigError as error:
        raise ValueError(f"{where}: {error}") from None
    except ValueError:
        pass  # a well-formed flow the vehicles cannot fly in: the run records it


def _build(scenario: str, overrides: Sequence[str], where: str, **options: Any) \
        -> tuple[RunSpec | None, str]:
    """``(spec, "")``, or ``(None, reason)`` for a description that cannot run; raises a
    ``ValueError`` naming ``where`` for one the schema refuses."""
    try:
        return load_spec(scenario, overrides, **options), ""
    except UNRUNNABLE as error:
        return None, describe_error(error)
    except ValueError as error:
        raise ValueError(f"{where}: {error}") from None


def _check_reserved(grid: list[tuple[str, list[str]]], sets: Sequence[str],
                    agents: int | None, duration: float | None) -> None:
    set_keys = []
    for text in sets:
        section, key, _ = parse_override(text)
        set_keys.append(f"{section}.{key}")
    for key in [*set_keys, *(key for key, _ in grid)]:
        if key == "run.seed":
            raise ValueError("run.seed is what --seeds sweeps: give the seeds with --seeds")
        if key == "run.scenario":
            raise ValueError("run.scenario picks a preset, which --scenario does: run one "
                             "sweep per scenario")
    for key, _ in grid:
        if key in set_keys:
            raise ValueError(f"{key} is both a --set item and a --grid key: give it once")
        for option, value in (("agents", agents), ("duration", duration)):
            if key == f"run.{option}" and value is not None:
                raise ValueError(f"--grid {key} and --{option} both set {key}: drop one")


def plan_sweep(scenario: str, seeds: Sequence[int], grid: list[tuple[str, list[str]]],
               sets: Sequence[str] = (), agents: int | None = None,
               duration: float | None = None) -> Plan:
    """Every run of the sweep with its complete description, checked before anything runs.

    Raises
    ------
    ValueError
        A scenario, ``--set`` item, grid key or grid value the schema refuses (the
        message names it), a grid cell whose parts do not fit together, two runs with
        the same description, or no seeds.
    """
    seeds, sets = list(seeds), list(sets)
    if not seeds:
        raise ValueError("--seeds: no seeds")
    count = len(seeds) * math.prod(len(values) for _, values in grid)
    if count > MAX_RUNS:
        raise ValueError(f"the sweep has {count} runs, more than {MAX_RUNS}")
    _check_reserved(grid, sets, agents, duration)
    options = {"agents": agents, "duration": duration, "seed": seeds[0]}
    base, _ = _build(scenario, sets, "--scenario/--set", **options)
    if base is not None:
        _check_flow(base, "--scenario/--set")
    for key, values in grid:  # each value on its own first: the message names it
        for value in values:
            item = f"{key}={value}"
            spec, _ = _build(scenario, [*sets, item], f"--grid {item}", **options)
            if spec is not None:
                _check_flow(spec, f"--grid {item}")
    runs: list[Run] = []
    for number, labels in enumerate(_cells(grid)):
        overrides = [*sets, *(f"{key}={value}" for key, value in labels)]
        where = f"grid cell {_labels_text(labels)}" if labels else "--scenario/--set"
        for seed_number, seed in enumerate(seeds):
            spec, error = _build(scenario, overrides, where, agents=agents, duration=duration,
                                 seed=seed)
            if spec is not None and seed_number == 0:
                _check_flow(spec, where)
            runs.append(Run(len(runs), number, seed, labels, spec,
                            run_key(spec) if spec is not None else "", error))
    seen: dict[str, Run] = {}
    for run in runs:
        if run.key and run.key in seen:
            other = seen[run.key]
            raise ValueError(
                f"grid cells {_labels_text(other.labels) or 'all'} and "
                f"{_labels_text(run.labels) or 'all'} are the same run description (seed "
                f"{run.seed}): give each value once")
        seen[run.key] = run
    return Plan(str(scenario), seeds, [(key, list(values)) for key, values in grid], sets,
                agents, duration, runs)


