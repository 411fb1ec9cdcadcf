"""The wire codec of flowswarm: one typed message class per kind (``docs/wire.md``).

Every payload is a msgpack map::

    {"v": 2, "kind": KIND, "from": SENDER, "step": int, ...fields}

with numpy arrays as ``{"dtype": "<f8" | "<c16", "shape": [...], "data": bytes}``
(little-endian raw bytes) and points as ``[x, y]``. The classes below say the
fields of each kind; ``docs/wire.md`` is the same list for peers written in
other languages.

:func:`decode` validates everything: size, msgpack, version, kind, the
sender against the key it came on, field types, array dtype and shape,
finiteness. A message that fails raises :class:`WireError` whose ``reason``
is one of :data:`REASONS`, for counting; it never yields a partial message.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, ClassVar, Literal, cast, overload

import msgpack
import numpy as np

from agent.arrays import AnyArray, ComplexArray, FloatArray
from agent.flooding import MAX_ITEMS_PER_MESSAGE, Packet, item_dtype

if TYPE_CHECKING:  # annotations only: the run description imports what the codec does
    from agent.spec import RunSpec

#: A msgpack map as :func:`unpack` gives it (keys are strings)
MessageMap = dict[str, Any]

#: Protocol version: 2 added the run query, the fix's direct flow reading, the truth's
#: centralized estimate, the method-named edge fields and liveliness tokens per life;
#: 3 the flooding edge fields (``items``, ``mark``, ``beyond``).
VERSION = 3
KINDS = ("fix", "cmd", "edge", "state", "truth", "control", "run", "snapshot")
#: Reasons a message is rejected, in the order a payload is checked, with when (the
#: table of docs/wire.md is made from this: :func:`rejection_table`).
REJECTIONS: dict[str, str] = {
    "key": "the key is not one of the keys above (or not one this process handles)",
    "oversize": "the payload is larger than 4 MiB",
    "msgpack": "not msgpack, or not a map (map keys must be strings)",
    "version": f"`v` is not {VERSION} (the log names both versions)",
    "kind": "`kind` is not the one the key implies",
    "sender": "`from` is not the sender the key names (or a bool); a `cmd`/`state` from an "
              "index `>= N`",
    "not_neighbour": "an `edge` from an agent that is not an in-neighbour of the receiver",
    "field": "a field missing or of the wrong type, an integer out of range, a bad `no_fix` or "
             "`counters`, an unknown control command, `round >= p`, a `run` that is not a map "
             "of maps",
    "dtype": "an array of another dtype than the field's",
    "shape": "an array of another shape, or data of another length",
    "nonfinite": "NaN, infinity, or a value beyond the field's bound",
    "not_for_me": "an `edge` or `fix` on a key addressed to another agent",
    "stale": "a `fix` for a step at or before the agent's current one; a `cmd` for a step at "
             "or before the last command taken from that agent",
    "life": "an `edge` from an agent whose message names a life (process) that holds no "
            "liveliness token: a dead process's message, or a forgery",
    "future": "an `edge` for a step beyond the run, or more than 10 steps ahead of the "
              "receiver; a `fix` beyond the last step; a `cmd` or `state` for a step the "
              "world has not reached",
    "signature": "roles on: a flooding item whose signature is not its origin's (the "
                 "message's other items are kept)",
}
REASONS = tuple(REJECTIONS)
#: The counters a process keeps and sends in its ``state`` messages (``counters``), with
#: what each counts; ``<...>`` names a family (docs/wire.md is made from this:
#: :func:`counter_list`, and a test checks that the code counts nothing else).
COUNTERS: dict[str, str] = {
    "sent": "messages put, every kind, every copy",
    "received": "edge messages filed",
    "dropped": "samples the inbox dropped because it was full",
    "late": "edge messages after their round went on (lockstep); at the world, commands "
            "that came after their step",
    "missing": "in-neighbour round values that did not arrive",
    "duplicate": "second copies of an edge message of one (step, round)",
    "rejected": "payloads rejected, every reason",
    "rejected_<reason>": "payloads rejected for one reason (the table below)",
    "injected_<fault>": "faults injected on purpose: loss, duplicate, delay, reorder",
    "bytes_sent_<kind>": "payload bytes put, by kind",
    "bytes_received_<kind>": "payload bytes received, by kind",
    "edge_messages_sent": "edge messages put, every copy",
    "skipped_steps": "fixes an agent that fell behind stepped over",
    "intervals_folded": "skipped steps whose measurement interval joined the next step's",
    "rounds_cut": "consensus rounds not run (realtime: out of time; lockstep: left behind)",
    "estimate_held": "steps an agent kept its previous estimate",
    "fixes_dropped": "fixes dropped from a full queue of pending fixes",
    "neighbour_restarted": "in-neighbours heard with a new life",
    "snapshot_adopted": "snapshots a returning agent took from a neighbour",
    "snapshot_missing": "snapshots asked for that no neighbour gave",
    "steps_predicted": "ticks a realtime agent steered ahead of its fix",
    "inexact_average_steps": "finite-time steps with a value missing (not exact)",
    "unused_skipped_step": "messages of a step the agent sat out, not used",
    "unused_before_rebase": "messages sent before a re-basing epoch, not used",
    "rebased": "times the agent re-based its consensus state",
    "world_late_ticks": "ticks the world was late on (the world's own counters)",
}


def rejection_table() -> str:
    """docs/wire.md's table of rejection reasons, from :data:`REJECTIONS`."""
    rows = [f"| `{reason}` | {when} |" for reason, when in REJECTIONS.items()]
    return "\n".join(["| reason | when |", "| --- | --- |", *rows])


def counter_list() -> str:
    """docs/wire.md's list of counters, from :data:`COUNTERS`."""
    return "\n".join(f"- `{name}`: {meaning}" for name, meaning in COUNTERS.items())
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
    """What a run's messages hold: ``channels`` (consensus vector), ``basis`` (l),
    ``agents`` (N), ``filter_channels`` (d), and the consensus method's edge fields
    (name -> True for a vector of ``channels`` values, False for a number)."""

    channels: int
    basis: int
    agents: int
    filter_channels: int
    fields: tuple[tuple[str, bool], ...] = (("tau", True), ("eta", True))
    #: flooding items carry the origin's circle centre (the consensus formation law)
    item_centre: bool = False
    #: flooding items end with their origin's signature (roles on, between processes)
    item_signed: bool = False

    @classmethod
    def of(cls, spec: RunSpec, signed: bool = False) -> Shapes:
        """The shapes of a :class:`agent.spec.RunSpec`; ``signed``: an agent process of a
        run with roles on (the engine signs nothing)."""
        return cls(spec.channels, spec.basis.size, spec.agents, spec.layout.channels,
                   tuple(spec.method.fields.items()),
                   spec.law.carries_centre, signed)


# -- packing ----------------------------------------------------------------------


def pack_array(values: AnyArray) -> MessageMap:
    values = np.asarray(values)
    dtype = "<c16" if np.iscomplexobj(values) else "<f8"
    data = np.ascontiguousarray(values, dtype=_DTYPES[dtype])
    return {"dtype": dtype, "shape": list(data.shape), "data": data.tobytes()}


def _point(value: complex) -> list[float]:
    return [float(value.real), float(value.imag)]


def _pack(kind: str, sender: int | str, step: int, fields: dict[str, Any]) -> bytes:
    message: dict[str, Any] = {"v": VERSION, "kind": kind, "from": sender, "step": int(step)}
    for name, value in fields.items():
        if value is None:
            continue
        if isinstance(value, np.ndarray):
            message[name] = pack_array(value)
        elif isinstance(value, complex | np.complexfloating):
            message[name] = _point(complex(value))
        elif isinstance(value, np.generic):
            message[name] = value.item()
        elif isinstance(value, frozenset | set):
            message[name] = sorted(value)
        else:
            message[name] = value
    packed: bytes = msgpack.packb(message, use_bin_type=True)
    return packed


# -- checking fields ----------------------------------------------------------------


def _int(message: MessageMap, name: str, low: int = 0, high: int = 2**62) -> int:
    value = message.get(name)
    if not isinstance(value, int) or isinstance(value, bool) or not low <= value <= high:
        raise WireError("field", f"{name} must be an integer in [{low}, {high}], got {value!r}"
                        [:200])
    return value


def _float(message: MessageMap, name: str, bound: float = 1e12) -> float:
    value = message.get(name)
    if not isinstance(value, int | float) or isinstance(value, bool):
        raise WireError("field", f"{name} must be a number, got {type(value).__name__}")
    value = float(value)
    if not math.isfinite(value) or abs(value) > bound:
        raise WireError("nonfinite", f"{name} = {value!r} is not finite or exceeds {bound:g}")
    return value


def _complex(message: MessageMap, name: str, bound: float = 1e12) -> complex:
    value = message.get(name)
    # exact types: msgpack yields int or float, and bool must not pass as a number
    if type(value) is not list or len(value) != 2 or not (
        type(value[0]) in _NUMBER_TYPES and type(value[1]) in _NUMBER_TYPES
    ):
        raise WireError("field", f"{name} must be [x, y], got {value!r}"[:200])
    point = complex(float(value[0]), float(value[1]))
    if not (math.isfinite(point.real) and math.isfinite(point.imag)) or abs(point) > bound:
        raise WireError("nonfinite", f"{name} = {value!r} is not finite or exceeds {bound:g}")
    return point


def _optional_complex(message: MessageMap, name: str, bound: float) -> complex | None:
    return None if message.get(name) is None else _complex(message, name, bound)


# an array field: float64 for "<f8", complex128 for "<c16"
@overload
def _array(message: MessageMap, name: str, dtype: Literal["<f8"], shape: tuple[int, ...],
           bound: float = 1e15) -> FloatArray: ...
@overload
def _array(message: MessageMap, name: str, dtype: Literal["<c16"], shape: tuple[int, ...],
           bound: float = 1e15) -> ComplexArray: ...
def _array(
    message: MessageMap, name: str, dtype: Literal["<f8", "<c16"], shape: tuple[int, ...],
    bound: float = 1e15
) -> AnyArray:
    value = message.get(name)
    if not isinstance(value, dict) or value.keys() != _ARRAY_KEYS:
        raise WireError("field", f"{name} must be an array map {{dtype, shape, data}}")
    if value["dtype"] != dtype:
        raise WireError("dtype", f"{name} dtype must be {dtype}, got {value['dtype']!r}"[:200])
    if not isinstance(value["shape"], list) or tuple(value["shape"]) != shape:
        raise WireError("shape", f"{name} shape must be {list(shape)}, got {value['shape']!r}"
                        [:200])
    data = value["data"]
    expected = math.prod(shape) * _DTYPES[dtype].itemsize
    if not isinstance(data, bytes) or len(data) != expected:
        raise WireError("shape", f"{name} must carry {expected} bytes")
    array = np.frombuffer(data, dtype=_DTYPES[dtype])
    if len(shape) != 1:
        array = array.reshape(shape)
    # the largest magnitude in one reduction: NaN fails the comparison, inf the bound
    if array.size and not _largest_magnitude(array) <= bound:
        raise WireError("nonfinite", f"{name} has non-finite values or values beyond {bound:g}")
    return array


def _largest_magnitude(array: AnyArray) -> float:
    largest: float = np.maximum.reduce(np.abs(array), axis=None)
    return largest


@overload
def _optional_array(message: MessageMap, name: str, dtype: Literal["<f8"],
                    shape: tuple[int, ...], bound: float = 1e15) -> FloatArray | None: ...
@overload
def _optional_array(message: MessageMap, name: str, dtype: Literal["<c16"],
                    shape: tuple[int, ...], bound: float = 1e15) -> ComplexArray | None: ...
def _optional_array(message: MessageMap, name: str, dtype: Literal["<f8", "<c16"],
                    shape: tuple[int, ...], bound: float = 1e15) -> AnyArray | None:
    return None if message.get(name) is None else _array(message, name, dtype, shape, bound)


def _bool(message: MessageMap, name: str, default: bool = False) -> bool:
    value = message.get(name, default)
    if type(value) is not bool:
        raise WireError("field", f"{name} must be a bool, got {type(value).__name__}")
    return value


def _text(message: MessageMap, name: str, limit: int = 500) -> str:
    value = message.get(name, "")
    return value[:limit] if isinstance(value, str) else ""


def _counters(message: MessageMap, name: str) -> dict[str, int]:
    value = message.get(name, {})
    if not isinstance(value, dict) or len(value) > 256 or not all(
        isinstance(k, str) and len(k) < 64 and isinstance(v, int) and not isinstance(v, bool)
        and 0 <= v < 2**62
        for k, v in value.items()
    ):
        raise WireError("field", f"{name} must be a map of up to 256 names to counts")
    return dict(value)


def _agent_ids(message: MessageMap, name: str, agents: int) -> list[int]:
    value = message.get(name) or []
    if (not isinstance(value, list) or len(value) > agents
            or any(type(k) is not int or not 0 <= k < agents for k in value)):
        raise WireError("field", f"{name} must be a list of agent ids in [0, {agents - 1}]")
    return value


# -- the message kinds ---------------------------------------------------------------


@dataclass(frozen=True)
class FixMessage:
    """World -> agent k: the measured position and heading of ``step`` at time ``t``.

    ``previous_position``/``previous_heading``: the fix of the step before (nil at
    step 0), so a measurement never spans a skipped step. ``restarted``: the
    agent's token went away mid-run, so a process taking this fix is a new life
    of that agent. ``no_fix``: agents whose fix of this step the world's injected
    faults dropped (nobody waits for them). ``flow``: the direct flow sensor's
    reading (``estimator.measurement = "direct"`` only).
    """

    kind: ClassVar[str] = "fix"
    step: int
    t: float
    position: complex
    heading: float
    previous_position: complex | None = None
    previous_heading: float | None = None
    restarted: bool = False
    no_fix: frozenset[int] = frozenset()
    flow: complex | None = None
    #: flooding: the newest step of this agent's commands the world has received (what
    #: they named is counted)
    commanded: int | None = None
    #: the membership: agents without a liveliness token (``gone``), and the step since
    #: which it holds (``epoch``); a new epoch re-bases the consensus (``docs/method.md``)
    gone: frozenset[int] = frozenset()
    epoch: int = 0

    def encode(self) -> bytes:
        return _pack(self.kind, "world", self.step, {
            "t": self.t, "position": complex(self.position), "heading": float(self.heading),
            "previous_position": None if self.previous_position is None
            else complex(self.previous_position),
            "previous_heading": None if self.previous_heading is None
            else float(self.previous_heading),
            "restarted": self.restarted, "no_fix": self.no_fix,
            "flow": None if self.flow is None else complex(self.flow),
            "commanded": self.commanded, "gone": self.gone or None,
            "epoch": self.epoch or None,
        })

    @classmethod
    def parse(cls, message: MessageMap, shapes: Shapes) -> FixMessage:
        previous = _optional_complex(message, "previous_position", 1e6)
        no_fix = _agent_ids(message, "no_fix", shapes.agents)
        gone = _agent_ids(message, "gone", shapes.agents)
        return cls(
            step=_int(message, "step"), t=_float(message, "t"),
            position=_complex(message, "position", 1e6),
            heading=_float(message, "heading", 1e9), previous_position=previous,
            previous_heading=None if previous is None else _float(message, "previous_heading",
                                                                  1e9),
            restarted=_bool(message, "restarted"), no_fix=frozenset(no_fix),
            flow=_optional_complex(message, "flow", 1e3),
            commanded=None if message.get("commanded") is None else _int(
                message, "commanded", low=-1),
            gone=frozenset(gone),
            epoch=0 if message.get("epoch") is None else _int(message, "epoch"),
        )


@dataclass(frozen=True)
class CommandMessage:
    """Agent k -> world: the turn rate ``u`` to hold over the step after ``step``."""

    kind: ClassVar[str] = "cmd"
    sender: int
    step: int
    u: float
    #: flooding: the steps whose measurement item the agent made, of ``step`` and the
    #: :data:`MEASURED_BITS` - 1 before it (bit ``i``: step ``step - i``), so that the world
    #: counts in its centralized filter only what the swarm can hold
    measured: int | None = None
    #: flooding: older steps measured since the agent's previous command (a process that
    #: was stopped between its item and its command names them when it goes on)
    earlier: tuple[int, ...] = ()

    def encode(self) -> bytes:
        return _pack(self.kind, self.sender, self.step, {
            "u": float(self.u), "measured": self.measured,
            "earlier": list(self.earlier) if self.earlier else None})

    @classmethod
    def parse(cls, message: MessageMap, shapes: Shapes) -> CommandMessage:
        measured, earlier = _measured(message)
        return cls(message["from"], _int(message, "step"), _float(message, "u", 1e6), measured,
                   earlier)


def _measured(message: MessageMap) -> tuple[int | None, tuple[int, ...]]:
    """The ``measured`` bits and ``earlier`` steps of a command or a final state."""
    measured = None if message.get("measured") is None else _int(
        message, "measured", high=2**MEASURED_BITS - 1)
    earlier = message.get("earlier") or []
    if (not isinstance(earlier, list) or len(earlier) > MAX_EARLIER
            or any(type(s) is not int or s < 0 for s in earlier)):
        raise WireError("field", f"earlier must be a list of up to {MAX_EARLIER} steps")
    return measured, tuple(earlier)


#: Steps a command's ``measured`` field covers, and most ``earlier`` steps it names.
MEASURED_BITS = 32
MAX_EARLIER = 64


@dataclass(frozen=True)
class EdgeMessage:
    """Agent src -> agent dst: one consensus round's values.

    ``values`` holds the consensus method's fields (``tau``, ``eta`` for pi;
    ``sigma``, ``omega`` for ratio; ``x`` for finite_time); ``centre`` is the
    sender's estimated circle centre; ``life`` its incarnation (a new one means
    it restarted).
    """

    kind: ClassVar[str] = "edge"
    sender: int
    step: int
    round: int
    life: int
    centre: complex
    values: dict[str, Any] = field(default_factory=dict)

    def encode(self) -> bytes:
        values = dict(self.values)
        packet = values.pop(FLOOD, None)
        if packet is not None:
            values.update(_packet_fields(packet))
        return _pack(self.kind, self.sender, self.step, {
            "round": self.round, "life": self.life, "centre": complex(self.centre),
            **values})

    @classmethod
    def parse(cls, message: MessageMap, shapes: Shapes) -> EdgeMessage:
        values: dict[str, Any] = {}
        for name, vector in shapes.fields:
            if name == FLOOD:
                values[name] = _parse_packet(message, shapes)
                continue
            values[name] = _array(message, name, "<f8", (shapes.channels,), bound=1e18) \
                if vector else _float(message, name, bound=1e15)
        return cls(message["from"], _int(message, "step"), _int(message, "round", high=10_000),
                   _int(message, "life", high=2**32), _complex(message, "centre", 1e6), values)


#: The edge field of the flooding method: a :class:`agent.flooding.Packet`, on the wire as
#: ``items`` (packed items), ``mark`` (the sender's watermark per origin, ``<i4``),
#: ``beyond`` (the items it holds beyond: packed ``<u2`` origin, ``<u4`` step) and
#: ``stamp`` (the round the account was composed in, ``step * rounds + round``).
FLOOD = "flood"
_BEYOND = np.dtype([("origin", "<u2"), ("step", "<u4")])
#: Most items a flooding account may name beyond its watermark.
MAX_BEYOND = 65536


def _packet_fields(packet: Packet) -> dict[str, bytes | int]:
    beyond = np.array(sorted(packet.beyond, key=lambda key: (key[1], key[0])), dtype=np.int64)
    packed = np.zeros(len(beyond), dtype=_BEYOND)
    if len(beyond):
        packed["origin"], packed["step"] = beyond[:, 0], beyond[:, 1]
    return {"items": np.ascontiguousarray(packet.items).tobytes(),
            "mark": np.asarray(packet.watermark, dtype="<i4").tobytes(),
            "beyond": packed.tobytes(), "stamp": int(packet.stamp)}


def _bytes(message: MessageMap, name: str, unit: int, most: int) -> bytes:
    value = message.get(name)
    if not isinstance(value, bytes) or len(value) % unit or len(value) > unit * most:
        raise WireError("shape", f"{name} must be bytes of whole {unit}-byte records, at most "
                                 f"{most} of them")
    return value


def _parse_packet(message: MessageMap, shapes: Shapes) -> Packet:
    """A flooding packet: structure and finiteness here; ranges in :mod:`agent.flooding`."""
    dtype = item_dtype(shapes.item_centre, shapes.item_signed)
    items = np.frombuffer(_bytes(message, "items", dtype.itemsize, MAX_ITEMS_PER_MESSAGE),
                          dtype=dtype)
    for name in ("point", "ftilde") + (("centre",) if shapes.item_centre else ()):
        if len(items) and not np.all(np.isfinite(items[name])):
            raise WireError("nonfinite", f"flooding items with a non-finite {name}")
    mark = np.frombuffer(_bytes(message, "mark", 4, shapes.agents), dtype="<i4")
    if len(mark) != shapes.agents or (len(mark) and mark.min() < -1):
        raise WireError("shape", f"mark must hold {shapes.agents} steps >= -1")
    beyond = np.frombuffer(_bytes(message, "beyond", _BEYOND.itemsize, MAX_BEYOND),
                           dtype=_BEYOND)
    if len(beyond) and beyond["origin"].max() >= shapes.agents:
        raise WireError("field", "beyond names an origin outside the run")
    return Packet(items.copy(), mark.astype(np.int64),
                  frozenset(zip(beyond["origin"].tolist(), beyond["step"].tolist(),
                                strict=True)), _int(message, "stamp", low=-1))


#: The life the engine assumes in the edge messages it sizes: a process's life is its start
#: in ms mod 2^32, a 5-byte msgpack integer but for 65 s in every 49.7 days.
SIZED_LIFE = 2**31
_MSGPACK_WIDTHS = (0x80, 0x100, 0x10000, 0x100000000)


def _width(value: int) -> int:
    """The msgpack size class of a non-negative integer (0 .. 4)."""
    return sum(value >= bound for bound in _MSGPACK_WIDTHS)


_template_sizes: dict[tuple[int, int, int, int, tuple[tuple[str, bool], ...]], int] = {}


def edge_message_size(sender: int, step: int, rnd: int, values: dict[str, Any],
                      shapes: Shapes) -> int:
    """The encoded size of the edge message agent ``sender`` sends in ``(step, rnd)``.

    A method of fixed-size fields (every one but flooding) has a size that depends
    only on the integers' msgpack widths, so it is encoded once per width class; a
    flooding message (``values[FLOOD]`` a packet) is encoded as it is.
    """
    if FLOOD in values:
        return len(EdgeMessage(sender, step, rnd, SIZED_LIFE, 0j, values).encode())
    key = (_width(sender), _width(step), _width(rnd), shapes.channels, shapes.fields)
    size = _template_sizes.get(key)
    if size is None:
        template = {name: np.zeros(shapes.channels) if vector else 0.0
                    for name, vector in shapes.fields}
        size = len(EdgeMessage(sender, step, rnd, SIZED_LIFE, 0j, template).encode())
        _template_sizes[key] = size
    return size


@dataclass(frozen=True)
class StateMessage:
    """Agent k -> anyone: its estimate, centre, consensus average and counters."""

    kind: ClassVar[str] = "state"
    sender: int
    step: int
    estimate: ComplexArray
    centre: complex
    average: FloatArray | None
    counters: dict[str, int] = field(default_factory=dict)
    final: bool = False
    #: the final state names what the agent measured since its last confirmed command, as a
    #: command does (a realtime agent's last measurements come after its last command)
    measured: int | None = None
    earlier: tuple[int, ...] = ()

    def encode(self) -> bytes:
        return _pack(self.kind, self.sender, self.step, {
            "estimate": np.asarray(self.estimate, dtype=complex), "centre": complex(self.centre),
            "average": self.average, "counters": dict(self.counters), "final": self.final,
            "measured": self.measured, "earlier": list(self.earlier) or None})

    @classmethod
    def parse(cls, message: MessageMap, shapes: Shapes) -> StateMessage:
        measured, earlier = _measured(message)
        return cls(
            message["from"], _int(message, "step"),
            _array(message, "estimate", "<c16", (shapes.basis,)),
            _complex(message, "centre", 1e6),
            _optional_array(message, "average", "<f8", (shapes.filter_channels,), 1e18),
            _counters(message, "counters"), _bool(message, "final"), measured, earlier,
        )


@dataclass(frozen=True)
class SnapshotMessage:
    """Agent k -> a restarted agent (a query's reply): its filter's information
    ``I_k`` (l, l, real) and vector ``i_k`` (l, complex: the flow's two components)
    after step ``step``.

    A PI agent integrates ``I_k += N Cbar_k`` every step, so what the swarm measured
    while an agent was away (or before it crashed) lives only in the others' ``I``; a
    restarted agent starts from a neighbour's (``docs/method.md`` section 7d).
    """

    kind: ClassVar[str] = "snapshot"
    sender: int
    step: int
    information: FloatArray
    vector: ComplexArray
    #: its PI ``tau`` (channels,): where a restarted agent's tracker starts, at the
    #: network mean rather than at its own first measurement (nil: start there)
    tau: FloatArray | None = None

    def encode(self) -> bytes:
        fields = {"information": np.asarray(self.information, dtype=float),
                  "vector": np.asarray(self.vector, dtype=complex)}
        if self.tau is not None:
            fields["tau"] = np.asarray(self.tau, dtype=float)
        return _pack(self.kind, self.sender, self.step, fields)

    @classmethod
    def parse(cls, message: MessageMap, shapes: Shapes) -> SnapshotMessage:
        size = shapes.basis
        information = _array(message, "information", "<f8", (size, size), 1e18)
        scale = max(float(np.max(np.abs(information), initial=0.0)), 1e-300)
        if not np.allclose(information, information.T, rtol=0.0, atol=1e-9 * scale) or \
                np.any(np.diag(information) <= 0.0):
            raise WireError("field", "information must be symmetric with a positive diagonal")
        tau = None if message.get("tau") is None else \
            _array(message, "tau", "<f8", (shapes.channels,), 1e18)
        return cls(message["from"], _int(message, "step"), information,
                   _array(message, "vector", "<c16", (size,), 1e18), tau)


@dataclass(frozen=True)
class TruthMessage:
    """World -> anyone: the true state, and the centralized filter's estimate and the
    sum of the agents' consensus inputs at this step (so a viewer that joins late
    shows the centralized figures from then on)."""

    kind: ClassVar[str] = "truth"
    step: int
    t: float
    positions: ComplexArray
    headings: FloatArray
    centres: ComplexArray
    centralized: ComplexArray | None = None
    input_sum: FloatArray | None = None

    def encode(self) -> bytes:
        return _pack(self.kind, "world", self.step, {
            "t": self.t, "positions": np.asarray(self.positions, dtype=complex),
            "headings": np.asarray(self.headings, dtype=float),
            "centres": np.asarray(self.centres, dtype=complex),
            "centralized": None if self.centralized is None
            else np.asarray(self.centralized, dtype=complex),
            "input_sum": self.input_sum})

    @classmethod
    def parse(cls, message: MessageMap, shapes: Shapes) -> TruthMessage:
        n = (shapes.agents,)
        return cls(
            _int(message, "step"), _float(message, "t"),
            _array(message, "positions", "<c16", n, 1e6),
            _array(message, "headings", "<f8", n, 1e9),
            _array(message, "centres", "<c16", n, 1e6),
            _optional_array(message, "centralized", "<c16", (shapes.basis,)),
            _optional_array(message, "input_sum", "<f8", (shapes.filter_channels,), 1e18),
        )


#: the reason of the world's stop after the last step (a run that ended as planned)
RUN_COMPLETE = "run complete"


@dataclass(frozen=True)
class ControlMessage:
    """World -> everyone: ``stop`` (the run is over, or aborted: ``reason`` says why)."""

    kind: ClassVar[str] = "control"
    step: int
    command: str
    reason: str = ""

    def encode(self) -> bytes:
        return _pack(self.kind, "world", self.step, {"command": self.command,
                                                     "reason": self.reason})

    @classmethod
    def parse(cls, message: MessageMap, shapes: Shapes) -> ControlMessage:
        command = message.get("command")
        if command not in ("stop",):
            raise WireError("field", f"unknown control command {command!r}"[:200])
        return cls(_int(message, "step"), command, _text(message, "reason"))


@dataclass(frozen=True)
class RunMessage:
    """World -> a joining peer (the reply to ``world/run``): the run description every
    process must agree on, and the world's flowswarm version."""

    kind: ClassVar[str] = "run"
    flowswarm: str
    run: dict[str, dict[str, Any]]
    step: int = 0

    def encode(self) -> bytes:
        return _pack(self.kind, "world", self.step, {"flowswarm": self.flowswarm,
                                                     "run": self.run})

    @classmethod
    def parse(cls, message: MessageMap, shapes: Shapes | None) -> RunMessage:
        run = message.get("run")
        if not isinstance(run, dict) or not all(isinstance(v, dict) for v in run.values()):
            raise WireError("field", "run must be a map of sections")
        return cls(_text(message, "flowswarm", 64), run, _int(message, "step"))


MESSAGES: dict[str, type[Message]] = {cls.kind: cls for cls in (
    FixMessage, CommandMessage, EdgeMessage, StateMessage, TruthMessage, ControlMessage,
    RunMessage, SnapshotMessage)}
Message = (FixMessage | CommandMessage | EdgeMessage | StateMessage | TruthMessage
           | ControlMessage | RunMessage | SnapshotMessage)


def unpack(payload: bytes) -> MessageMap:
    """The msgpack map of a payload, bounded in size; :class:`WireError` otherwise."""
    if not isinstance(payload, bytes | bytearray | memoryview):
        raise WireError("field", "payload is not bytes")
    if len(payload) > MAX_BYTES:
        raise WireError("oversize", f"{len(payload)} bytes > {MAX_BYTES}")
    try:
        message = msgpack.unpackb(bytes(payload), raw=False, strict_map_key=True)
    except Exception as error:  # msgpack raises several unrelated types on garbage
        raise WireError("msgpack", f"not msgpack: {type(error).__name__}") from None
    if not isinstance(message, dict):
        raise WireError("msgpack", "not a msgpack map")
    return message


def decode(
    payload: bytes,
    kind: str,
    sender: int | str,
    shapes: Shapes | None,
    *,
    allowed_senders: frozenset[int] | None = None,
) -> Message:
    """Validate and unpack one message that arrived on a key of ``kind`` from ``sender``.

    Parameters
    ----------
    payload : bytes
    kind : str
        The kind the key implies.
    sender : int or str
        The sender the key names (an agent id, or ``"world"``).
    shapes : Shapes
        What the run's messages hold (``None`` only for ``run``).
    allowed_senders : frozenset of int, optional
        For edge messages: the receiver's in-neighbours.

    Raises
    ------
    WireError
        With ``reason`` one of :data:`REASONS`; a peer on another protocol
        version gets reason ``version`` and a message naming both versions.
    """
    message = unpack(payload)
    if type(message.get("v")) is not int or message.get("v") != VERSION:
        raise WireError("version", f"a peer speaks protocol version {message.get('v')!r}, "
                                   f"this process speaks {VERSION}"[:200])
    if message.get("kind") != kind:
        raise WireError("kind", f"kind {message.get('kind')!r} on a {kind} key"[:200])
    claimed = message.get("from")
    if type(claimed) is not type(sender) or claimed != sender:
        raise WireError("sender", f"claims to be {message.get('from')!r} on {sender!r}'s key"
                        [:200])
    if allowed_senders is not None and sender not in allowed_senders:
        raise WireError("not_neighbour", f"{sender!r} is not an in-neighbour")
    if kind not in MESSAGES:
        raise WireError("kind", f"unknown kind {kind!r}")
    # ``shapes`` is None only for a run query's reply, and RunMessage.parse takes that
    return MESSAGES[kind].parse(message, cast(Shapes, shapes))
