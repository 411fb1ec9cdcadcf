"""Array types for annotations: numpy arrays by what they hold.

One name per dtype the agents use, so that a signature says what an array holds
(``FloatArray``: float64, ``ComplexArray``: complex128, and so on); the shape is in
the docstrings. ``AnyArray`` is for the few places that take arrays of several
dtypes (message fields: float vectors, or object arrays of flooding packets).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "AnyArray", "BoolArray", "ComplexArray", "FloatArray", "IntArray", "ObjectArray",
    "RecordArray",
]

#: float64 values
FloatArray = NDArray[np.float64]
#: complex128 values (positions ``x + i y``, flows, coefficients)
ComplexArray = NDArray[np.complex128]
#: integers: int64 counters and steps, and intp indices
IntArray = NDArray[np.int64]
#: masks
BoolArray = NDArray[np.bool_]
#: Python objects (frozensets, dicts, flooding packets)
ObjectArray = NDArray[np.object_]
#: structured records (flooding items)
RecordArray = NDArray[np.void]
#: any dtype
AnyArray = NDArray[Any]
