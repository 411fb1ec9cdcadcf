"""Sums over in-neighbour slots in one fixed order, so that every process adds alike.

An agent process adds its in-neighbours' values as they are stored, slot by slot;
the engine adds a whole swarm's at once. Floating-point addition depends on the
order, so both use this one function, and a lockstep run equals the engine bit
for bit.
"""

from __future__ import annotations

from typing import Any, TypeVar, cast

import numpy as np
from numpy.typing import NDArray

__all__ = ["sum_in_slot_order"]

_Scalar = TypeVar("_Scalar", bound=np.generic)


def sum_in_slot_order(values: NDArray[_Scalar]) -> NDArray[_Scalar]:
    """Sum over the in-neighbour axis ``-2`` of ``(..., D, c)``, strictly in slot order.

    ``((v_0 + v_1) + v_2) + ...``: the order an agent adds messages as they
    are stored, whatever the batch shape. Zero slots give zeros.
    """
    if values.shape[-2] == 0:
        # float zeros whatever the values' dtype: they add nothing to a float or complex sum
        return cast("NDArray[_Scalar]", np.zeros(values.shape[:-2] + values.shape[-1:]))
    total: NDArray[Any] = values[..., 0, :].copy()  # (numpy types ``+=`` per dtype)
    for slot in range(1, values.shape[-2]):
        total += values[..., slot, :]
    return total
