"""``evolve``: a changed copy of a state, cheaply.

The step's states are frozen dataclasses without checks of their own, and a
step makes several changed copies of them; ``dataclasses.replace`` re-runs
``__init__`` for each, which costs as much as the arithmetic of a small swarm.
"""

from __future__ import annotations

from typing import Any, TypeVar

T = TypeVar("T")


def evolve(instance: T, **changes: Any) -> T:
    """A copy of the frozen dataclass ``instance`` with ``changes`` (no ``__init__`` run).

    Only for dataclasses without ``__post_init__`` checks (the step's states):
    nothing is validated.
    """
    copied = object.__new__(type(instance))
    copied.__dict__.update(instance.__dict__)
    copied.__dict__.update(changes)
    return copied
