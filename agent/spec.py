"""The run description: one typed, validated object that every process builds once.

A run file (TOML) has the sections below; :data:`SECTIONS` is the schema, the
one place that lists every key with its type, default and meaning. The
command-line help, ``flowswarm keys`` and the README's list of sections are
generated from it (or checked against it by a test).

A run file may start from a preset (``run.scenario = "fig2"``); its own values
override the preset's, and ``--set section.key=value`` items override both.
Unknown sections and keys, wrong types and values out of range are refused
with a message that names the key and what is accepted. Then the parts that
depend on several sections are checked together: the graph (balanced,
strongly connected), the formation law against the graph, the stability of
the PI consensus (``docs/method.md``, section 7), the finite-time schedule,
the fault plan against the clock.

What is checked here is everything an agent needs. The true flow is the
world's business: :func:`simworld.truth.build_flow` builds it from the
``[flow]`` section and refuses ``|f| >= 1``.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any, cast

import numpy as np

from agent.arrays import FloatArray
from agent.auth import Credentials, credentials_from_section, roles_on
from agent.basis import CosineBasis
from agent.consensus import (
    METHODS,
    ConsensusMethod,
    FloodingInputs,
    build_method,
    resend_steps,
)
from agent.errors import ConfigError
from agent.faults import FaultPlan, plan_from_section
from agent.flooding import FloodingConsensus
from agent.formation import LAWS as FORMATION_LAWS
from agent.formation import FormationLaw, build_law
from agent.information import ChannelLayout
from agent.spec_sections import (
    ConsensusSection,
    DomainSection,
    EngineSection,
    EstimatorSection,
    FormationSection,
    OutputSection,
    RunSection,
    RuntimeSection,
    S,
    Section,
    WorldSection,
    ZenohSection,
)
from topologies.graph import Digraph
from topologies.graph import build as build_graph

# -- the schema ----------------------------------------------------------------------


@dataclass(frozen=True)
class Key:
    """One key of a section: accepted types, default, meaning and range.

    ``types`` are Python types of the TOML value (``float`` also accepts an
    ``int``); ``choices`` lists the accepted strings; ``low``/``high`` bound a
    number (``low_open`` makes the lower bound strict).
    """

    name: str
    types: tuple[type, ...]
    default: Any
    help: str
    choices: tuple[str, ...] = ()
    low: float | None = None
    high: float | None = None
    low_open: bool = False

    def type_name(self) -> str:
        names = {int: "integer", float: "number", str: "string", list: "list", bool: "boolean",
                 type(None): "nothing"}
        return " or ".join(dict.fromkeys(names[t] for t in self.types))

    def _article(self) -> str:
        name = self.type_name()
        return ("an " if name[0] in "aeiou" else "a ") + name

    def check(self, value: Any, where: str) -> Any:
        """The value, converted (``int`` to ``float`` where a number is wanted), or an error."""
        accepted = self.types
        if isinstance(value, bool) and bool not in accepted:
            raise ConfigError(f"{where} must be {self._article()}, got {value!r}")
        if isinstance(value, int) and not isinstance(value, bool) and int not in accepted \
                and float in accepted:
            value = float(value)
        if not isinstance(value, accepted):
            raise ConfigError(f"{where} must be {self._article()}, got {value!r}")
        if self.choices and value not in self.choices:
            raise ConfigError(
                f"{where} must be one of {', '.join(map(repr, self.choices))}, got {value!r}"
            )
        if isinstance(value, int | float) and not isinstance(value, bool):
            self._check_range(value, where)
        return value

    def _check_range(self, value: float, where: str) -> None:
        if not math.isfinite(value):
            raise ConfigError(f"{where} must be finite, got {value!r}")
        if self.low is not None and (value < self.low or (self.low_open and value == self.low)):
            relation = ">" if self.low_open else ">="
            raise ConfigError(f"{where} must be {relation} {self.low:g}, got {value!r}")
        if self.high is not None and value > self.high:
            raise ConfigError(f"{where} must be <= {self.high:g}, got {value!r}")


NUMBER = (float,)
INTEGER = (int,)
TEXT = (str,)

#: Preset names a run may start from (``run.scenario``); ``custom`` starts from the defaults.
SCENARIOS = ("fig2", "fig3", "fig2-turn", "fig2-drift", "custom")
CONSENSUS_METHODS = tuple(METHODS)
MEASUREMENTS = ("exact", "paper", "direct")
LAWS = tuple(FORMATION_LAWS)
STARTS = ("gaussian", "disc")

#: Every section and key of a run file, in the order ``run.toml`` is written.
SECTIONS: dict[str, tuple[Key, ...]] = {
    "run": (
        Key("scenario", TEXT, "custom", "preset this run starts from", choices=SCENARIOS),
        Key("agents", INTEGER, 12, "number of agents N", low=1, high=10_000),
        Key("duration", NUMBER, 150.0, "simulated seconds", low=0, low_open=True),
        Key("dt", NUMBER, 0.1, "world step (s)", low=0, low_open=True, high=10.0),
        Key("seed", INTEGER, 0, "run seed; every random stream derives from it", low=0),
    ),
    "domain": (
        Key("width", NUMBER, 10.0, "domain [0, X] x [0, Y]: X", low=0, low_open=True),
        Key("height", NUMBER, 10.0, "domain [0, X] x [0, Y]: Y", low=0, low_open=True),
    ),
    "basis": (
        Key("mbar", INTEGER, 2, "cosine modes along y", low=1, high=100),
        Key("nbar", INTEGER, 5, "cosine modes along x", low=1, high=100),
        Key("first_index", INTEGER, 0, "first mode index (0 keeps the uniform mode)",
            low=0, high=1),
    ),
    # [flow] and [topology] take a `kind` and that kind's own keys
    "flow": (
        Key("kind", TEXT, "basis", "true flow: basis, fourier, uniform, double_gyre, rankine, "
            "lamb_oseen, with their own keys (docs/configuration.md)"),
    ),
    "topology": (
        Key("kind", TEXT, "ring", "communication graph: ring, directed_ring, complete, "
            "random_balanced, file, with their own keys (docs/configuration.md)"),
    ),
    "consensus": (
        Key("method", TEXT, "pi", ", ".join(f"{name} ({method.meaning})"
                                            for name, method in METHODS.items()),
            choices=CONSENSUS_METHODS),
        Key("k_p", NUMBER, 5.0, "PI proportional gain K_P", low=0, high=1e6),
        Key("k_i", NUMBER, 5.0, "PI integral gain K_I", low=0, high=1e6),
        Key("xi", NUMBER, 1.0, "PI input gain xi", low=0, low_open=True, high=1e6),
        Key("rounds", (int, type(None)), None,
            "rounds of messages per step p (pi, ratio: default 10; finite_time: from the graph; "
            "flooding: default the graph's diameter)",
            low=1, high=10_000),
    ),
    "estimator": (
        Key("measurement", TEXT, "exact", "exact (heading integral), paper (eq. 11), "
            "direct (a noisy flow sensor, eq. 4)", choices=MEASUREMENTS),
        # bounded so that the prior information 1 / prior_sd^2 is a normal float
        Key("prior_sd", NUMBER, 0.1, "prior standard deviation of every coefficient",
            low=1e-100, high=1e100),
        Key("clip", NUMBER, 0.9, "largest |fhat| the steering law uses (< 1)",
            low=0, low_open=True, high=0.999),
        Key("half_life", NUMBER, 0.0, "s after which old information weighs half (a filter "
            "that forgets, for a flow that changes); 0: off, the note's filter",
            low=0, high=1e9),
    ),
    "formation": (
        Key("omega0", NUMBER, 1.0, "turn rate of the circle; radius 1/|omega0|",
            low=-1e3, high=1e3),
        Key("gain", NUMBER, 0.5, "formation gain K", low=0, low_open=True, high=1e3),
        Key("law", TEXT, "laplacian", "laplacian (symmetric graphs), all_to_all (complete "
            "graph), consensus (mean centre by consensus)", choices=LAWS),
    ),
    "world": (
        Key("sigma", (float, list), 0.01, "GPS noise per axis (m): one number, or one per agent"),
        Key("flow_sigma", (float, type(None)), None,
            "noise per axis of the direct flow sensor (default sqrt(2) sigma / dt)", low=0,
            low_open=True),
        Key("start", TEXT, "gaussian", "gaussian (sd start_spread per axis, kept in the "
            "domain) or disc (uniform, radius start_spread)", choices=STARTS),
        Key("start_spread", NUMBER, 2.0, "spread of the start about the domain's centre",
            low=0),
    ),
    "output": (
        Key("metrics_every", INTEGER, 5, "steps between recorded metrics (and the agents' "
            "published states)", low=1),
        Key("grid", INTEGER, 21, "grid points per axis of the flow-error metrics", low=2,
            high=1000),
    ),
    "engine": (
        Key("kernel", TEXT, "auto", "operator (all rounds of a step as one linear map: fast), "
            "messages (round by round: equal to the processes bit for bit), or auto "
            "(operator, unless messages can be lost)", choices=("auto", "operator", "messages")),
    ),
    "runtime": (
        Key("run_id", TEXT, "run", "key prefix flowswarm/<run_id>"),
        Key("clock", TEXT, "lockstep", "lockstep or realtime", choices=("lockstep", "realtime")),
        Key("rate", NUMBER, 10.0, "realtime: world steps per second at speed 1",
            low=0, low_open=True, high=1e6),
        Key("speed", NUMBER, 1.0, "realtime: speed-up of the world's clock",
            low=0, low_open=True, high=1e6),
        Key("join_timeout", NUMBER, 60.0, "s the world waits for every agent",
            low=0, low_open=True, high=1e6),
        Key("step_timeout", NUMBER, 10.0, "lockstep: s the world waits for a command",
            low=0, low_open=True, high=1e6),
        Key("round_timeout", NUMBER, 5.0, "s an agent waits for a round's messages",
            low=0, low_open=True, high=1e6),
        Key("world_timeout", NUMBER, 60.0, "s an agent goes on without hearing the world",
            low=0, low_open=True, high=1e6),
        Key("truth_every", INTEGER, 2, "steps between the world's truth messages", low=1),
    ),
    "zenoh": (
        Key("listen", (list,), [], "Zenoh endpoints to listen on"),
        Key("connect", (list,), [], "Zenoh endpoints to connect to"),
    ),
    # [faults] and [auth] are tables checked by agent.faults and agent.auth
    "faults": (),
    "auth": (),
}

#: Sections whose keys depend on their ``kind`` (checked by the graph and flow builders).
KIND_SECTIONS = ("flow", "topology")
#: Sections checked as a whole by their own module.
TABLE_SECTIONS = ("faults", "auth")
#: Sections that only say how one process reaches the others: they may differ between
#: processes of one run, and are left out when peers compare their runs.
LOCAL_SECTIONS = ("zenoh", "auth")

#: Keys that were renamed or removed, with what to write instead.
RETIRED = {
    ("estimator", "eps"): "estimator.eps (prior information eps Id) is replaced by "
    "estimator.prior_sd, the prior standard deviation of a coefficient: prior_sd = 1/sqrt(eps); "
    "the old default eps = 1e-3 (sd 31.6) let unobserved modes run wild, use prior_sd = 0.1",
}

#: the fig2-drift preset's half-life (s), chosen by measurement (docs/method.md 6b)
HALF_LIFE_DRIFT = 5.0

#: The note's two experiments, and two beyond it; values not named take the defaults above.
PRESETS: dict[str, dict[str, dict[str, Any]]] = {
    "fig2": {
        "run": {"scenario": "fig2"},
        "basis": {"mbar": 2, "nbar": 5},
        "flow": {"kind": "basis", "max_speed": 0.5},
    },
    "fig3": {
        "run": {"scenario": "fig3"},
        "basis": {"mbar": 10, "nbar": 10},
        "flow": {"kind": "fourier", "modes": 8, "max_speed": 0.5},
        "output": {"metrics_every": 10},
    },
    # beyond the note (docs/method.md 4b, 6b): fig2's flow changes while the swarm flies,
    # and the filter forgets; the half-life is chosen in docs/method.md 6b
    "fig2-turn": {
        "run": {"scenario": "fig2-turn"},
        "basis": {"mbar": 2, "nbar": 5},
        "flow": {"kind": "basis", "max_speed": 0.5, "turn": {"at": 75.0, "degrees": 90.0}},
        "estimator": {"half_life": 5.0},
    },
    "fig2-drift": {
        "run": {"scenario": "fig2-drift"},
        "basis": {"mbar": 2, "nbar": 5},
        "flow": {"kind": "basis", "max_speed": 0.5, "strength": [1.0, 0.5]},
        "estimator": {"half_life": HALF_LIFE_DRIFT},
    },
}


def defaults() -> dict[str, dict[str, Any]]:
    """Every section with its default values (a fresh nested dict)."""
    out: dict[str, dict[str, Any]] = {}
    for section, keys in SECTIONS.items():
        out[section] = {key.name: copy.deepcopy(key.default) for key in keys}
    out["flow"].update(max_speed=0.5)
    return out


def _key(section: str, name: str) -> Key | None:
    return next((k for k in SECTIONS[section] if k.name == name), None)


# -- building a run description --------------------------------------------------------


def _merge(base: dict[str, dict[str, Any]], override: Mapping[str, Any],
           where: str) -> dict[str, dict[str, Any]]:
    """``override`` on top of ``base``, section by section; unknown sections refused."""
    merged = copy.deepcopy(base)
    for section, values in override.items():
        if section not in SECTIONS:
            raise ConfigError(
                f"{where}: unknown section [{section}]; accepted: {', '.join(SECTIONS)}"
            )
        if not isinstance(values, Mapping):
            raise ConfigError(f"{where}: [{section}] must be a table, got {values!r}")
        for name in values:
            if (section, name) in RETIRED:
                raise ConfigError(f"{where}: {RETIRED[(section, name)]}")
        if section in KIND_SECTIONS and "kind" in values and values["kind"] != \
                merged[section].get("kind"):
            merged[section] = {}  # a new kind brings its own keys; the old kind's do not apply
        merged[section].update(copy.deepcopy(dict(values)))
    return merged


def parse_override(text: str) -> tuple[str, str, Any]:
    """``"section.key=value"`` -> ``(section, key, value)``; the value is read as TOML.

    A value that is not valid TOML is taken as a string, so ``law=consensus``
    works without quotes.
    """
    name, sep, raw = text.partition("=")
    section, dot, key = name.strip().partition(".")
    if not sep or not dot or not section or not key:
        raise ConfigError(f"--set expects section.key=value, got {text!r}")
    try:
        value = tomllib.loads(f"value = {raw.strip()}")["value"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return section, key, value


#: Largest run file read: a run description is a few kB; ``/dev/zero`` or a log file
#: given by mistake would otherwise be read until memory runs out.
MAX_RUN_FILE_BYTES = 2**20


def _read_run_file(path: Path) -> dict[str, Any]:
    try:
        if not path.is_file():
            if not path.exists():
                raise FileNotFoundError
            raise ConfigError(f"run file {path} is not a regular file")
        with path.open("rb") as handle:
            data = handle.read(MAX_RUN_FILE_BYTES + 1)
        if len(data) > MAX_RUN_FILE_BYTES:
            raise ConfigError(f"run file {path} is larger than {MAX_RUN_FILE_BYTES:,} bytes "
                              "(a run description is a few kB)")
        return tomllib.loads(data.decode("utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"run file {path} does not exist") from None
    except (OSError, UnicodeDecodeError) as error:
        raise ConfigError(f"run file {path} cannot be read: {error}") from None
    except tomllib.TOMLDecodeError as error:
        raise ConfigError(f"run file {path} is not valid TOML: {error}") from None


def _preset_of(data: Mapping[str, Any], where: str) -> str:
    run = data.get("run", {})
    scenario = run.get("scenario", "custom") if isinstance(run, Mapping) else "custom"
    if scenario not in SCENARIOS:
        raise ConfigError(
            f"{where}: run.scenario {scenario!r} is not a preset; expected one of "
            f"{', '.join(SCENARIOS)}"
        )
    return scenario


def _layered(scenario: str | Path) -> tuple[dict[str, dict[str, Any]], str, Path | None]:
    """Defaults, preset and run file merged: ``(values, where, run file's directory)``."""
    name = str(scenario)
    if name in PRESETS:
        return _merge(defaults(), PRESETS[name], f"preset {name}"), f"preset {name}", None
    path = Path(name)
    if path.suffix != ".toml" and not path.exists():
        raise ConfigError(
            f"unknown scenario {name!r}: expected one of {', '.join(PRESETS)} "
            "or the path of a .toml run file"
        )
    data = _read_run_file(path)
    preset = _preset_of(data, name)
    base = _merge(defaults(), PRESETS[preset], name) if preset in PRESETS else defaults()
    return _merge(base, data, name), name, path.parent


def load_spec(
    scenario: str | Path = "fig2",
    overrides: Sequence[str] = (),
    **options: Any,
) -> RunSpec:
    """Build the run description from a preset or a run file, then overrides.

    Parameters
    ----------
    scenario : str or Path
        ``"fig2"``, ``"fig3"`` or the path of a TOML run file.
    overrides : sequence of str
        ``section.key=value`` items, applied in order.
    **options
        Shortcuts for ``run`` keys (``agents``, ``duration``, ``seed``, ``dt``);
        ``None`` leaves the value alone. Any other keyword is refused.

    Raises
    ------
    ConfigError, TopologyError, UnstableConsensusError
        All ``ValueError``: unknown preset, unreadable file, unknown section or
        key, wrong type, value out of range, or parts that do not fit together.
    """
    unknown = set(options) - {"agents", "duration", "seed", "dt"}
    if unknown:
        raise TypeError(f"load_spec() got unknown keyword(s) {sorted(unknown)}")
    values, where, base_dir = _layered(scenario)
    for text in overrides:
        section, key, value = parse_override(text)
        values = _merge(values, {section: {key: value}}, f"--set {text}")
    for key, value in options.items():
        if value is not None:
            values["run"][key] = value
    return RunSpec.from_dict(values, where=where, base_dir=base_dir)


def spec_from_dict(values: Mapping[str, Any], where: str = "run description") -> RunSpec:
    """A run description from a nested dict (for example a peer's, or ``summary.json``'s)."""
    preset = _preset_of(values, where)
    base = _merge(defaults(), PRESETS[preset], where) if preset in PRESETS else defaults()
    return RunSpec.from_dict(_merge(base, values, where), where=where)


def _check_section(section: str, values: Mapping[str, Any], where: str) -> dict[str, Any]:
    keys = {key.name: key for key in SECTIONS[section]}
    if section in KIND_SECTIONS:
        kind = values.get("kind")
        if not isinstance(kind, str):
            raise ConfigError(f"{where}: [{section}] needs a string 'kind', got {kind!r}")
        return dict(values)
    checked = {}
    for name, value in values.items():
        if name not in keys:
            raise ConfigError(
                f"{where}: unknown key {section}.{name}; accepted: "
                + ", ".join(f"{section}.{k}" for k in keys)
            )
        checked[name] = keys[name].check(value, f"{where}: {section}.{name}")
    return checked


@dataclass(frozen=True)
class RunSpec:
    """A checked run description: ``spec.consensus.k_p``, ``spec.graph``, ``spec.steps``.

    Build it with :func:`load_spec` (preset or run file, then overrides) or
    :meth:`from_dict`; it is immutable. The section attributes are read-only
    mappings of the schema's keys; the derived objects (graph, basis,
    consensus method, fault plan) are built once and cached.
    """

    values: Mapping[str, Mapping[str, Any]]
    base_dir: Path | None = field(default=None, compare=False)

    @classmethod
    def from_dict(cls, values: Mapping[str, Any], where: str = "run description",
                  base_dir: Path | None = None) -> RunSpec:
        """Check a complete nested dict (every section present) and the parts together."""
        checked = {}
        for section in SECTIONS:
            raw = values.get(section, {})
            if section in TABLE_SECTIONS:
                checked[section] = copy.deepcopy(dict(raw))
            else:
                checked[section] = _check_section(section, raw, where)
        spec = cls(values=checked, base_dir=base_dir)
        spec._check_together(where)
        return spec

    def __reduce__(self) -> tuple[type[RunSpec],
                                  tuple[Mapping[str, Mapping[str, Any]], Path | None]]:
        # the description alone: the cached derived objects are rebuilt where it lands
        return (type(self), (self.values, self.base_dir))

    def _section(self, name: str, kind: type[S]) -> S:
        # read in every step: made once (the instance is frozen, its dict is not)
        section = self.__dict__.get(f"_section_{name}")
        if section is None:
            section = self.__dict__[f"_section_{name}"] = kind(name, self.values[name])
        return section

    @property
    def run(self) -> RunSection:
        """``[run]`` (:class:`agent.spec_sections.RunSection`)."""
        return self._section("run", RunSection)

    @property
    def domain(self) -> DomainSection:
        """``[domain]`` (:class:`agent.spec_sections.DomainSection`)."""
        return self._section("domain", DomainSection)

    @property
    def flow(self) -> Section:
        """``[flow]``: keys by its own kind or table (a plain :class:`Section`)."""
        return self._section("flow", Section)

    @property
    def topology(self) -> Section:
        """``[topology]``: keys by its own kind or table (a plain :class:`Section`)."""
        return self._section("topology", Section)

    @property
    def consensus(self) -> ConsensusSection:
        """``[consensus]`` (:class:`agent.spec_sections.ConsensusSection`)."""
        return self._section("consensus", ConsensusSection)

    @property
    def estimator(self) -> EstimatorSection:
        """``[estimator]`` (:class:`agent.spec_sections.EstimatorSection`)."""
        return self._section("estimator", EstimatorSection)

    @property
    def formation(self) -> FormationSection:
        """``[formation]`` (:class:`agent.spec_sections.FormationSection`)."""
        return self._section("formation", FormationSection)

    @property
    def world(self) -> WorldSection:
        """``[world]`` (:class:`agent.spec_sections.WorldSection`)."""
        return self._section("world", WorldSection)

    @property
    def output(self) -> OutputSection:
        """``[output]`` (:class:`agent.spec_sections.OutputSection`)."""
        return self._section("output", OutputSection)

    @property
    def engine(self) -> EngineSection:
        """``[engine]`` (:class:`agent.spec_sections.EngineSection`)."""
        return self._section("engine", EngineSection)

    @property
    def runtime(self) -> RuntimeSection:
        """``[runtime]`` (:class:`agent.spec_sections.RuntimeSection`)."""
        return self._section("runtime", RuntimeSection)

    @property
    def zenoh(self) -> ZenohSection:
        """``[zenoh]`` (:class:`agent.spec_sections.ZenohSection`)."""
        return self._section("zenoh", ZenohSection)

    @property
    def auth(self) -> Section:
        """``[auth]``: keys by its own kind or table (a plain :class:`Section`)."""
        return self._section("auth", Section)


    # -- derived values (cached: read in every round of every step) ------------------
    @cached_property
    def agents(self) -> int:
        return int(self.values["run"]["agents"])

    @cached_property
    def dt(self) -> float:
        return float(self.values["run"]["dt"])

    @property
    def seed(self) -> int:
        return int(self.values["run"]["seed"])

    @property
    def scenario(self) -> str:
        return str(self.values["run"]["scenario"])

    @cached_property
    def steps(self) -> int:
        """World steps after step 0: ``round(duration / dt)``."""
        return int(round(self.values["run"]["duration"] / self.dt))

    @cached_property
    def rounds(self) -> int:
        """Rounds of messages per step, ``p``, as the consensus method runs them."""
        return self.method.rounds

    @cached_property
    def substep(self) -> float:
        """The PI consensus' Euler sub-step ``h = dt / p``."""
        return self.dt / self.method.rounds if self.method.rounds else self.dt

    @cached_property
    def tick(self) -> float:
        """Wall seconds between realtime world steps: ``1 / (rate * speed)``."""
        runtime = self.values["runtime"]
        return 1.0 / (float(runtime["rate"]) * float(runtime["speed"]))

    @cached_property
    def omega0(self) -> float:
        return float(self.values["formation"]["omega0"])

    @property
    def focus_agent(self) -> int:
        """The agent the figures follow: 5 as in the note, or the last of a smaller swarm."""
        return min(5, self.agents - 1)

    @property
    def domain_centre(self) -> complex:
        domain = self.values["domain"]
        return complex(domain["width"] / 2.0, domain["height"] / 2.0)

    @cached_property
    def basis(self) -> CosineBasis:
        """The estimation basis (:class:`agent.basis.CosineBasis`)."""
        basis, domain = self.values["basis"], self.values["domain"]
        return CosineBasis(mbar=basis["mbar"], nbar=basis["nbar"], width=domain["width"],
                           height=domain["height"], first_index=basis["first_index"])

    @cached_property
    def layout(self) -> ChannelLayout:
        """How ``C`` and ``y`` are packed into one consensus vector."""
        return ChannelLayout(self.basis.size)

    @cached_property
    def channels(self) -> int:
        """Length of a consensus vector: the filter's ``d``, plus the centre (consensus law)."""
        extra = 2 if self.law.carries_centre else 0
        return self.layout.channels + extra

    @cached_property
    def law(self) -> FormationLaw:
        """The formation law (:mod:`agent.formation`)."""
        return build_law(self.values["formation"]["law"])

    @cached_property
    def graph(self) -> Digraph:
        """The communication graph (:class:`topologies.graph.Digraph`), validated."""
        return build_graph(self.values["topology"], self.agents, base_dir=self.base_dir)

    @cached_property
    def method(self) -> ConsensusMethod:
        """The consensus method (:mod:`agent.consensus`), built and checked for this graph."""
        # what a method that forms each measurement's information itself needs (flooding);
        # the others take no notice of it
        sensors = FloodingInputs(
            self.basis, self.sigma, self.flow_sigma, self.steps, self.law.carries_centre,
            self.estimator.measurement == "direct",
            resend_steps(self.runtime.clock, self.faults, self.tick))
        return build_method(self.values["consensus"], self.graph, self.dt, self.faults, sensors)

    @property
    def kernel(self) -> str:
        """The engine kernel this run uses: ``auto`` resolved (``operator`` unless a
        consensus message can be lost, then ``messages``)."""
        kernel: str = self.values["engine"]["kernel"]
        if not self.method.linear:
            return "messages"
        if kernel != "auto":
            return kernel
        lossy = self.faults.edges_active or self.faults.fixes.active
        return "messages" if lossy else "operator"

    @cached_property
    def faults(self) -> FaultPlan:
        """The injected faults (:class:`agent.faults.FaultPlan`), seeded from the run seed."""
        return plan_from_section(self.values["faults"], self.agents, self.graph.edges,
                                 run_seed=self.seed)

    @cached_property
    def credentials(self) -> Credentials | None:
        """Zenoh user/password authentication (:mod:`agent.auth`), or ``None``."""
        return credentials_from_section(self.values["auth"], self.base_dir)

    @property
    def roles(self) -> bool:
        """``[auth] roles = true``: a certificate per process, Zenoh access control, and
        signed flooding items (:mod:`agent.roles`)."""
        return roles_on(self.values["auth"])

    @cached_property
    def sigma(self) -> FloatArray:
        """GPS noise per axis of every agent, shape ``(N,)``."""
        value = self.values["world"]["sigma"]
        return np.broadcast_to(np.asarray(value, dtype=float), (self.agents,)).copy()

    @cached_property
    def flow_sigma(self) -> FloatArray:
        """Noise per axis of the direct flow sensor of every agent, shape ``(N,)``."""
        value = self.values["world"]["flow_sigma"]
        if value is None:
            derived: FloatArray = np.sqrt(2.0) * self.sigma / self.dt
            return derived
        return np.full(self.agents, float(value))

    @property
    def prior_information(self) -> float:
        """``1 / sigma_a^2``: the prior information of every coefficient."""
        return 1.0 / float(self.values["estimator"]["prior_sd"]) ** 2

    @cached_property
    def discount(self) -> float:
        """``lambda = 2^(-dt / half_life)``: the weight a step's old information keeps
        (``docs/method.md`` 6b); exactly 1 with ``estimator.half_life = 0`` (off)."""
        half_life = float(self.values["estimator"]["half_life"])
        return 1.0 if half_life == 0 else float(2.0 ** (-self.dt / half_life))

    # -- checks across sections -------------------------------------------------------
    def _check_together(self, where: str) -> None:
        run = self.values["run"]
        if run["duration"] / run["dt"] > 10_000_000:
            raise ConfigError(f"{where}: run.duration / run.dt is over 10 million steps")
        if abs(self.values["formation"]["omega0"]) < 1e-3:
            raise ConfigError(f"{where}: formation.omega0 must be at least 1e-3 in size (a "
                              f"circle of radius 1/|omega0| <= 1000), got "
                              f"{self.values['formation']['omega0']!r}")
        self._check_sigma(where)
        for name in ("listen", "connect"):
            if not all(isinstance(e, str) for e in self.values["zenoh"][name]):
                raise ConfigError(f"{where}: zenoh.{name} must be a list of endpoint strings")
        self._check_graph_and_law()
        self.method  # noqa: B018 - builds and checks the method (stability, schedule)
        if self.discount != 1.0 and self.method.shares_measurements:
            raise ConfigError(
                f"{where}: estimator.half_life with consensus.method = flooding is not built "
                "yet (its exact sums would need each item discounted by its age); use pi, "
                "ratio or finite_time, or half_life = 0")
        self.faults  # noqa: B018
        self.credentials  # noqa: B018
        self._check_kernel(where)
        self._check_faults_against_clock(where)

    def _check_sigma(self, where: str) -> None:
        sigma = self.values["world"]["sigma"]
        if isinstance(sigma, list):
            if len(sigma) != self.agents or not all(
                isinstance(s, int | float) and not isinstance(s, bool) for s in sigma
            ):
                raise ConfigError(
                    f"{where}: world.sigma must be one number or a list of {self.agents} "
                    f"numbers (one per agent), got {sigma!r}"
                )
        values = np.atleast_1d(np.asarray(sigma, dtype=float))
        if not np.all(np.isfinite(values)) or not np.all(values > 0):
            raise ConfigError(
                f"{where}: world.sigma must be > 0 (the filter weighs a measurement by 1/R)"
            )

    def _check_graph_and_law(self) -> None:
        self.law.check(self.graph)

    def _check_kernel(self, where: str) -> None:
        faults = self.faults
        if self.values["engine"]["kernel"] == "operator" and not self.method.linear:
            raise ConfigError(
                f"{where}: engine.kernel = operator folds a step's rounds into one linear map, "
                f"which consensus.method = {self.method.name} is not; use engine.kernel = "
                "messages (or auto)"
            )
        if self.values["engine"]["kernel"] == "operator" and (faults.edges_active
                                                              or faults.fixes.active):
            raise ConfigError(
                f"{where}: engine.kernel = operator needs every message delivered; with "
                "injected edge or fix faults use engine.kernel = messages (or auto)"
            )

    def _check_faults_against_clock(self, where: str) -> None:
        timed = self.faults.timed_faults()
        if timed and self.values["runtime"]["clock"] == "lockstep":
            raise ConfigError(
                f"{where}: faults {', '.join(timed)} are wall-clock delays, which a lockstep "
                "run has no meaning for (it waits for every message it is owed); use "
                "--clock realtime (runtime.clock = \"realtime\"), or drop them"
            )

    # -- comparing and writing ----------------------------------------------------------
    def to_dict(self) -> dict[str, dict[str, Any]]:
        """The complete description as a nested dict (a copy)."""
        return copy.deepcopy({k: dict(v) for k, v in self.values.items()})

    def shared_dict(self) -> dict[str, dict[str, Any]]:
        """What every process of one run must agree on: all but how it reaches the others,
        and whether roles are on (their items are signed: a process without roles cannot
        read them)."""
        shared = {k: v for k, v in self.to_dict().items() if k not in LOCAL_SECTIONS}
        if self.roles:
            shared["auth"] = {"roles": True}
        return shared

    def signed_by(self, signer: Any) -> RunSpec:
        """This run as an agent process with roles on runs it: the flooding method signs
        the agent's own items with ``signer`` (:class:`agent.signing.ItemSigner`); the
        other methods share no items, and are unchanged."""
        signed = copy.copy(self)
        if self.method.shares_measurements:
            signed.__dict__["method"] = dataclasses.replace(
                cast(FloodingConsensus, self.method), signer=signer)
        return signed

    def replace(self, overrides: Sequence[str] = (), **options: Any) -> RunSpec:
        """A new description with ``section.key=value`` overrides and ``run`` shortcuts."""
        values = self.to_dict()
        for text in overrides:
            section, key, value = parse_override(text)
            values = _merge(values, {section: {key: value}}, f"--set {text}")
        for key, value in options.items():
            if value is not None:
                values["run"][key] = value
        return RunSpec.from_dict(values, base_dir=self.base_dir)


def differences(ours: Mapping[str, Any], theirs: Mapping[str, Any],
                limit: int = 3) -> list[str]:
    """The first differing keys of two nested descriptions, ``"consensus.k_p: 5.0 here, 30.0
    there"``-style fragments (``here``/``there`` filled in by the caller's words)."""
    found: list[str] = []
    for section in sorted(set(ours) | set(theirs)):
        a, b = ours.get(section, {}), theirs.get(section, {})
        for key in sorted(set(a) | set(b)):
            if a.get(key, "<unset>") != b.get(key, "<unset>"):
                found.append(f"{section}.{key}: {a.get(key, '<unset>')!r} | "
                             f"{b.get(key, '<unset>')!r}")
                if len(found) >= limit:
                    return found
    return found


def dump(spec: RunSpec) -> str:
    """The run description as TOML, every value explicit, readable by :func:`load_spec`.

    A key whose value is "from elsewhere" (``consensus.rounds`` of the
    finite-time method, ``world.flow_sigma`` by default) is written as a
    comment, since TOML has no null.
    """
    lines = ["# flowswarm run description; run it with --scenario THIS_FILE", ""]
    for section, values in spec.to_dict().items():
        lines.append(f"[{section}]")
        for key, value in values.items():
            if value is None:
                lines.append(f"# {key}: {_unset_note(spec, section, key)}")
            else:
                lines.append(f"{key} = {_toml_value(value)}")
        lines.append("")
    return "\n".join(lines)


def _unset_note(spec: RunSpec, section: str, key: str) -> str:
    if (section, key) == ("consensus", "rounds"):
        return f"from the method: {spec.rounds} per step"
    described = _key(section, key)
    return "default" if described is None else described.help


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return json.dumps(value)  # JSON string escapes are valid TOML basic strings
    if isinstance(value, int | float):
        return repr(value)
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{ " + ", ".join(f"{k} = {_toml_value(v)}" for k, v in value.items()) + " }"
    raise ConfigError(f"cannot write {value!r} to TOML")


def schema_table() -> list[tuple[str, str, str, str]]:
    """``(section.key, type, default, meaning)`` rows of every key, for help and docs."""
    rows = []
    for section, keys in SECTIONS.items():
        for key in keys:
            default = "from the method" if key.default is None and key.name == "rounds" \
                else ("-" if key.default is None else _toml_value(key.default))
            choices = f" ({' | '.join(key.choices)})" if key.choices and key.name != "scenario" \
                else ""
            rows.append((f"{section}.{key.name}", key.type_name(), default, key.help + choices))
        if section in TABLE_SECTIONS:
            rows.append((f"{section}.*", "table", "{}", _TABLE_HELP[section]))
    return rows


def _range_text(key: Key) -> str:
    parts = []
    if key.low is not None:
        parts.append(f"{'>' if key.low_open else '>='} {key.low:g}")
    if key.high is not None:
        parts.append(f"<= {key.high:g}")
    return ", ".join(parts)


def schema_markdown() -> str:
    """The table of every key for ``docs/configuration.md`` (``flowswarm keys --markdown``)."""
    ranges = {f"{section}.{key.name}": _range_text(key)
              for section, keys in SECTIONS.items() for key in keys}
    lines = ["| key | type | default | range | meaning |", "| --- | --- | --- | --- | --- |"]
    for key, kind, default, meaning in schema_table():
        meaning = meaning.replace(" (docs/configuration.md)", "")  # that page holds it
        lines.append(f"| `{key}` | {kind} | `{default}` | {ranges.get(key, '')} | "
                     f"{meaning.replace('|', chr(92) + '|')} |")
    return "\n".join(lines)


_TABLE_HELP = {
    "faults": "injected loss, duplication, reordering, delay, partitions, crashes "
    "(docs/configuration.md)",
    "auth": "Zenoh authentication: user, password, dictionary_file (keeps strangers out); "
            "roles = true (a certificate per process and access control: who may say what)",
}

__all__ = [
    "CONSENSUS_METHODS", "PRESETS", "SECTIONS", "RunSpec", "Section", "defaults",
    "differences", "dump", "load_spec", "parse_override", "schema_markdown", "schema_table",
    "spec_from_dict",
]
