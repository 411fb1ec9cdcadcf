"""``flowswarm bench TARGET``: speed and memory figures, printed (never asserted by tests).

Each target is a module here with a ``bench(repeat, quick) -> str`` function
whose text goes to standard output; progress goes to standard error
(:class:`simworld.progress.CaseProgress`). Beside the targets: :mod:`.common`
(what they share), :mod:`.floor` (bare Zenoh: the runtime's floor, ping-pong,
message cost), :mod:`.vectorized` (an independent plain-numpy implementation of
the agents, vectorized over them: the engine's yardstick) and :mod:`.reference`
(the per-agent loop over the core's step functions).
"""

from __future__ import annotations

from importlib import import_module

TARGETS = ("engine", "runtime", "realtime", "faults", "viz", "wire", "heals")


def run_bench(target: str, repeat: int = 3, quick: bool = False) -> str:
    """The printed figures of one benchmark target."""
    if target not in TARGETS:
        raise ValueError(f"unknown benchmark {target!r}; expected one of {', '.join(TARGETS)}")
    return import_module(f"flowswarm.bench.{target}").bench(repeat=repeat, quick=quick)
