"""The wire codec of flowswarm (DESIGN.md, Wire format — an interface).

Every payload is a msgpack map::

    {"v": 1, "kind": KIND, "from": SENDER, "step": int, ...fields}

with numpy arrays as ``{"dtype": "<f8" | "<c16", "shape": [...], "data": bytes}``
(little-endian raw bytes). Kinds and their fields:

==========  ==================================================================
``fix``     ``t`` float, ``position`` [x, y], ``heading`` float, and the fix of the
            step before, ``previous_position`` [x, y] and ``previous_heading``
            float (nil at step 0), so a measurement never spans a skipped step;
            ``restarted`` bool (optional, false): the agent's token went away
            mid-run, so a process taking this fix is a new life of that agent;
            ``no_fix`` [int] (optional, empty): the agents whose fix of this step
            the world's injected faults dropped, so nobody waits for them
``cmd``     ``u`` float (turn rate to hold over the next step)
``edge``    ``round`` int, ``tau`` f8 (channels,), ``eta`` f8 (channels,),
            ``centre`` [x, y], ``life`` int (the sender process's incarnation);
            with ratio consensus ``tau`` is the running sum sigma and ``weight``
            float the running sum omega (no ``eta``)
``state``   ``estimate`` c16 (l,), ``centre`` [x, y], ``tau`` f8 (d,) or nil,
            ``counters`` {name: int}
``truth``   ``t`` float, ``positions`` c16 (N,), ``headings`` f8 (N,),
            ``centres`` c16 (N,)
``control`` ``command`` "stop", ``reason`` str
==========  ==================================================================

:func:`decode` validates everything: size, msgpack, version, kind, the
sender against the key it came on, field types, array dtype and shape,
finiteness. A message that fails raises :class:`WireError` whose ``reason``
is one of :data:`REASONS`, for counting; it never yields a partial message.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np

VERSION = 1
KINDS = ("fix", "cmd", "edge", "state", "truth", "control")
#: Reasons a message is rejected, for the counters.
REASONS = (
    "oversize", "msgpack", "version", "kind", "sender", "not_neighbour", "field", "dtype",
    "shape", "nonfinite", "stale", "future",
)
#: Largest payload accepted (a fig3 edge message is about 85 kB).
MAX_BYTES = 4 * 2**20
_DTYPES = {"<f8": np.dtype("<f8"), "<c16": np.dtype("<c16")}
_NUMBER_TYPES = (int, float)
_ARRAY_KEYS = frozenset(("dtype", "shape", "data"))


class WireError(ValueError):
    """A payload that is not a valid flowswarm message; ``reason`` says why."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


@dataclass(frozen=True)
class Shapes:
    """The array shapes a run expects: ``channels`` (tau), ``basis`` (l), ``agents`` (N)."""

    channels: int
    basis: int
    agents: int
    filter_channels: int
    consensus: str = "pi"


def pack_array(values: np.ndarray) -> dict:
    values = np.asarray(values)
    dtype = "<c16" if np.iscomplexobj(values) else "<f8"
    data = np.ascontiguousarray(values, dtype=_DTYPES[dtype])
    return {"dtype": dtype, "shape": list(data.shape), "data": data.tobytes()}


def _point(value: complex) -> list[float]:
    return [float(value.real), float(value.imag)]


def encode(kind: str, sender: int | str, step: int, **fields: Any) -> bytes:
    """Pack one message; arrays become ``{dtype, shape, data}``, complex points ``[x, y]``."""
    if kind not in KINDS:
        raise ValueError(f"unknown message kind {kind!r}")
    message: dict[str, Any] = {"v": VERSION, "kind": kind, "from": sender, "step": int(step)}
    for name, value in fields.items():
        if isinstance(value, np.ndarray):
            message[name] = pack_array(value)
        elif isinstance(value, complex | np.complexfloating):
            message[name] = _point(complex(value))
        elif isinstance(value, np.generic):
            message[name] = value.item()
        else:
            message[name] = value
    return msgpack.packb(message, use_bin_type=True)


# -- decoding ---------------------------------------------------------------------


def _fail(reason: str, detail: str) -> WireError:
    return WireError(reason, detail)


def _int(message: dict, name: str, low: int = 0, high: int = 2**62) -> int:
    value = message.get(name)
    if not isinstance(value, int) or isinstance(value, bool) or not low <= value <= high:
        raise _fail("field", f"{name} must be an integer in [{low}, {high}], got {value!r}")
    return value


def _float(message: dict, name: str, bound: float = 1e12) -> float:
    value = message.get(name)
    if not isinstance(value, int | float) or isinstance(value, bool):
        raise _fail("field", f"{name} must be a number, got {type(value).__name__}")
    value = float(value)
    if not math.isfinite(value) or abs(value) > bound:
        raise _fail("nonfinite", f"{name} = {value!r} is not finite or exceeds {bound:g}")
    return value


def _complex(message: dict, name: str, bound: float = 1e12) -> complex:
    value = message.get(name)
    # exact types: msgpack yields int or float, and bool must not pass as a number
    if type(value) is not list or len(value) != 2 or not (
        type(value[0]) in _NUMBER_TYPES and type(value[1]) in _NUMBER_TYPES
    ):
        raise _fail("field", f"{name} must be [x, y], got {value!r}"[:200])
    point = complex(float(value[0]), float(value[1]))
    if not (math.isfinite(point.real) and math.isfinite(point.imag)) or abs(point) > bound:
        raise _fail("nonfinite", f"{name} = {value!r} is not finite or exceeds {bound:g}")
    return point


def _array(
    message: dict, name: str, dtype: str, shape: tuple[int, ...], bound: float = 1e15
) -> np.ndarray:
    value = message.get(name)
    if not isinstance(value, dict) or value.keys() != _ARRAY_KEYS:
        raise _fail("field", f"{name} must be an array map {{dtype, shape, data}}")
    if value["dtype"] != dtype:
        raise _fail("dtype", f"{name} dtype must be {dtype}, got {value['dtype']!r}"[:200])
    if not isinstance(value["shape"], list) or tuple(value["shape"]) != shape:
        raise _fail("shape", f"{name} shape must be {list(shape)}, got {value['shape']!r}"[:200])
    data = value["data"]
    expected = math.prod(shape) * _DTYPES[dtype].itemsize
    if not isinstance(data, bytes) or len(data) != expected:
        raise _fail("shape", f"{name} must carry {expected} bytes")
    array = np.frombuffer(data, dtype=_DTYPES[dtype]).reshape(shape)
    # one pass: NaN fails every comparison, inf fails the bound
    if array.size and not np.abs(array).max() <= bound:
        raise _fail("nonfinite", f"{name} has non-finite values or values beyond {bound:g}")
    return array


def _counters(message: dict, name: str) -> dict[str, int]:
    value = message.get(name, {})
    if not isinstance(value, dict) or len(value) > 256 or not all(
        isinstance(k, str) and len(k) < 64 and isinstance(v, int) and not isinstance(v, bool)
        and 0 <= v < 2**62
        for k, v in value.items()
    ):
        raise _fail("field", f"{name} must be a map of up to 256 names to counts")
    return dict(value)


def decode(
    payload: bytes,
    kind: str,
    sender: int | str,
    shapes: Shapes,
    *,
    allowed_senders: frozenset[int] | None = None,
) -> dict[str, Any]:
    """Validate and unpack one message that arrived on a key of ``kind`` from ``sender``.

    Parameters
    ----------
    payload : bytes
    kind : str
        The kind the key implies.
    sender : int or str
        The sender the key names (an agent id, or ``"world"``).
    shapes : Shapes
        Array shapes of the run.
    allowed_senders : frozenset of int, optional
        For edge messages: the receiver's in-neighbours.

    Raises
    ------
    WireError
        With ``reason`` one of :data:`REASONS`.
    """
    if not isinstance(payload, bytes | bytearray | memoryview):
        raise _fail("field", "payload is not bytes")
    if len(payload) > MAX_BYTES:
        raise _fail("oversize", f"{len(payload)} bytes > {MAX_BYTES}")
    try:
        message = msgpack.unpackb(
            bytes(payload), raw=False, strict_map_key=True
        )
    except Exception as error:  # msgpack raises several unrelated types on garbage
        raise _fail("msgpack", f"not msgpack: {type(error).__name__}") from None
    if not isinstance(message, dict):
        raise _fail("msgpack", "not a msgpack map")
    if message.get("v") != VERSION:
        raise _fail("version", f"protocol version {message.get('v')!r}, expected {VERSION}"[:200])
    if message.get("kind") != kind:
        raise _fail("kind", f"kind {message.get('kind')!r} on a {kind} key"[:200])
    claimed = message.get("from")
    if isinstance(claimed, bool) or claimed != sender:
        raise _fail("sender", f"claims to be {message.get('from')!r} on {sender!r}'s key"[:200])
    if allowed_senders is not None and sender not in allowed_senders:
        raise _fail("not_neighbour", f"{sender!r} is not an in-neighbour")
    out: dict[str, Any] = {"kind": kind, "from": sender, "step": _int(message, "step")}
    if kind == "fix":
        out["t"] = _float(message, "t")
        out["position"] = _complex(message, "position", bound=1e6)
        out["heading"] = _float(message, "heading", bound=1e9)
        if message.get("previous_position") is None:
            out["previous_position"] = out["previous_heading"] = None
        else:
            out["previous_position"] = _complex(message, "previous_position", bound=1e6)
            out["previous_heading"] = _float(message, "previous_heading", bound=1e9)
        restarted = message.get("restarted", False)
        if type(restarted) is not bool:
            raise _fail("field", f"restarted must be a bool, got {type(restarted).__name__}")
        out["restarted"] = restarted
        no_fix = message.get("no_fix", [])
        if (not isinstance(no_fix, list) or len(no_fix) > shapes.agents
                or any(type(k) is not int or not 0 <= k < shapes.agents for k in no_fix)):
            raise _fail("field", f"no_fix must be a list of agent ids in [0, {shapes.agents - 1}]")
        out["no_fix"] = frozenset(no_fix)
    elif kind == "cmd":
        out["u"] = _float(message, "u", bound=1e6)
    elif kind == "edge":
        out["round"] = _int(message, "round", high=10_000)
        out["life"] = _int(message, "life", high=2**32) if "life" in message else 0
        out["tau"] = _array(message, "tau", "<f8", (shapes.channels,), bound=1e18)
        if shapes.consensus == "ratio":
            out["weight"] = _float(message, "weight", bound=1e15)
            out["eta"] = None
        else:
            out["eta"] = _array(message, "eta", "<f8", (shapes.channels,))
        out["centre"] = _complex(message, "centre", bound=1e6)
    elif kind == "state":
        out["estimate"] = _array(message, "estimate", "<c16", (shapes.basis,))
        out["centre"] = _complex(message, "centre", bound=1e6)
        out["tau"] = (
            None if message.get("tau") is None
            else _array(message, "tau", "<f8", (shapes.filter_channels,))
        )
        out["counters"] = _counters(message, "counters")
        out["final"] = bool(message.get("final", False))
    elif kind == "truth":
        out["t"] = _float(message, "t")
        out["positions"] = _array(message, "positions", "<c16", (shapes.agents,), bound=1e6)
        out["headings"] = _array(message, "headings", "<f8", (shapes.agents,), bound=1e9)
        out["centres"] = _array(message, "centres", "<c16", (shapes.agents,), bound=1e6)
    elif kind == "control":
        command = message.get("command")
        if command not in ("stop",):
            raise _fail("field", f"unknown control command {command!r}"[:200])
        out["command"] = command
        reason = message.get("reason", "")
        out["reason"] = reason[:500] if isinstance(reason, str) else ""
    return out
