"""The run file: one TOML description of a run that every process reads.

A run file has these sections (all optional; missing keys take the defaults
of the scenario it starts from)::

    [run]        scenario, agents, duration, dt, seed
    [domain]     width, height
    [basis]      mbar, nbar, first_index
    [flow]       kind and its parameters (see simworld.flowfields.build_flow)
    [topology]   kind and its parameters (see topologies.graph.build)
    [consensus]  method ("pi" | "ratio"), k_p, k_i, xi, rounds
    [estimator]  measurement, eps, clip
    [formation]  omega0, gain, law
    [world]      sigma, start_spread
    [output]     metrics_every, grid
    [engine]     kernel ("messages" or "operator"; in-process runs only)
    [runtime]    run_id, clock ("lockstep" | "realtime"), rate (Hz of sim time), speed,
                 join_timeout, step_timeout, round_timeout (s), truth_every (steps)
    [zenoh]      listen, connect (lists of Zenoh endpoints)
    [faults]     injected loss, delay, duplication, partitions, crashes (agent.faults)
    [auth]       user, password, dictionary_file: Zenoh authentication (agent.auth)

A run file may name a preset with ``run.scenario = "fig2"``; its own values
then override the preset's. Unknown sections and keys are refused, with the
list of accepted ones. ``--set section.key=value`` overrides apply last.

This module knows the schema only; building flows, graphs and checking
stability is done by the packages that own them.
"""

from __future__ import annotations

import copy
import tomllib
from pathlib import Path
from typing import Any

from agent.basis import CosineBasis
from agent.consensus import PIGains
from agent.errors import ConfigError
from agent.step import AgentParams

#: Defaults shared by every scenario (SPEC section 9).
_BASE: dict[str, dict[str, Any]] = {
    "run": {"scenario": "custom", "agents": 12, "duration": 150.0, "dt": 0.1, "seed": 0},
    "domain": {"width": 10.0, "height": 10.0},
    "basis": {"mbar": 2, "nbar": 5, "first_index": 0},
    "flow": {"kind": "basis", "max_speed": 0.5},
    "topology": {"kind": "ring", "offsets": [-2, -1, 1, 2]},
    "consensus": {"method": "pi", "k_p": 5.0, "k_i": 5.0, "xi": 1.0, "rounds": 10},
    "estimator": {"measurement": "exact", "eps": 1e-3, "clip": 0.9},
    "formation": {"omega0": 1.0, "gain": 0.5, "law": "laplacian"},
    "world": {"sigma": 0.01, "start_spread": 1.0},
    "output": {"metrics_every": 1, "grid": 21},
    "engine": {"kernel": "messages"},
    "runtime": {
        "run_id": "run",
        "clock": "lockstep",
        "rate": 10.0,
        "speed": 1.0,
        "join_timeout": 60.0,
        "step_timeout": 10.0,
        "round_timeout": 5.0,
        "truth_every": 5,
    },
    "zenoh": {"listen": [], "connect": []},
    "faults": {},
    "auth": {},
}

#: The note's two experiments (SPEC section 9).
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
}

#: Sections whose keys depend on a ``kind`` and are checked by their builders.
_FREE_SECTIONS = ("flow", "topology")

_TYPES: dict[str, dict[str, type | tuple[type, ...]]] = {
    "run": {"scenario": str, "agents": int, "duration": (int, float), "dt": (int, float),
            "seed": int},
    "domain": {"width": (int, float), "height": (int, float)},
    "basis": {"mbar": int, "nbar": int, "first_index": int},
    "consensus": {"method": str, "k_p": (int, float), "k_i": (int, float), "xi": (int, float),
                  "rounds": int},
    "estimator": {"measurement": str, "eps": (int, float), "clip": (int, float)},
    "formation": {"omega0": (int, float), "gain": (int, float), "law": str},
    "world": {"sigma": (int, float), "start_spread": (int, float)},
    "output": {"metrics_every": int, "grid": int},
    "engine": {"kernel": str},
    "runtime": {"run_id": str, "clock": str, "rate": (int, float), "speed": (int, float),
                "join_timeout": (int, float), "step_timeout": (int, float),
                "round_timeout": (int, float), "truth_every": int},
    "zenoh": {"listen": list, "connect": list},
}


class RunConfig(dict):
    """A validated run description: ``config["consensus"]["k_p"]`` and so on.

    A plain nested dict (JSON-able, easy to print and to send to other
    processes) whose schema has been checked.
    """

    @property
    def agents(self) -> int:
        return self["run"]["agents"]

    @property
    def dt(self) -> float:
        return float(self["run"]["dt"])

    @property
    def steps(self) -> int:
        """Number of world steps: ``round(duration / dt)``."""
        return int(round(self["run"]["duration"] / self.dt))

    @property
    def substep(self) -> float:
        """Consensus sub-step ``h = dt / p``."""
        return self.dt / self["consensus"]["rounds"]

    @property
    def tick(self) -> float:
        """Wall seconds between realtime world steps: ``1 / (rate * speed)``.

        The world ticks at this period and each agent fits its rounds into a
        share of it; both read it here so that they agree for any ``rate``.
        """
        runtime = self["runtime"]
        return 1.0 / (float(runtime["rate"]) * float(runtime["speed"]))


def _merge(base: dict, override: dict, where: str) -> dict:
    merged = copy.deepcopy(base)
    for section, values in override.items():
        if section not in _BASE:
            raise ConfigError(
                f"{where}: unknown section [{section}]; accepted: {', '.join(_BASE)}"
            )
        if not isinstance(values, dict):
            raise ConfigError(f"{where}: [{section}] must be a table, got {values!r}")
        if section in _FREE_SECTIONS and "kind" in values and values["kind"] != base[section].get(
            "kind"
        ):
            # a new kind brings its own parameters; the old kind's do not apply
            merged[section] = {}
        merged[section].update(copy.deepcopy(values))
    return merged


def _check_types(config: dict, where: str) -> None:
    for section, types in _TYPES.items():
        for key, value in config[section].items():
            if key not in types:
                raise ConfigError(
                    f"{where}: unknown key {section}.{key}; accepted: "
                    + ", ".join(f"{section}.{name}" for name in types)
                )
            expected = types[key]
            if isinstance(value, bool) or not isinstance(value, expected):
                names = expected.__name__ if isinstance(expected, type) else " or ".join(
                    t.__name__ for t in expected
                )
                raise ConfigError(
                    f"{where}: {section}.{key} must be {names}, got {value!r}"
                )
    run = config["run"]
    if run["agents"] < 1:
        raise ConfigError(f"{where}: run.agents must be >= 1, got {run['agents']}")
    if not run["dt"] > 0 or not run["duration"] > 0:
        raise ConfigError(f"{where}: run.dt and run.duration must be > 0")
    if run["duration"] / run["dt"] > 10_000_000:
        raise ConfigError(f"{where}: run.duration / run.dt is over 10 million steps")
    if config["consensus"]["rounds"] < 1:
        raise ConfigError(f"{where}: consensus.rounds must be >= 1")
    if config["output"]["metrics_every"] < 1 or config["output"]["grid"] < 2:
        raise ConfigError(f"{where}: output.metrics_every must be >= 1 and output.grid >= 2")
    if config["consensus"]["method"] not in ("pi", "ratio"):
        raise ConfigError(
            f"{where}: consensus.method must be 'pi' (the note's PI consensus) or 'ratio' "
            f"(loss-robust ratio consensus), got {config['consensus']['method']!r}"
        )
    if config["consensus"]["method"] == "ratio" and config["engine"]["kernel"] == "operator":
        raise ConfigError(f"{where}: engine.kernel = operator supports consensus.method = pi only")
    if config["engine"]["kernel"] not in ("messages", "operator"):
        raise ConfigError(
            f"{where}: engine.kernel must be 'messages' or 'operator', "
            f"got {config['engine']['kernel']!r}"
        )
    runtime = config["runtime"]
    if runtime["clock"] not in ("lockstep", "realtime"):
        raise ConfigError(
            f"{where}: runtime.clock must be 'lockstep' or 'realtime', got {runtime['clock']!r}"
        )
    for key in ("rate", "speed", "join_timeout", "step_timeout", "round_timeout"):
        if not 0 < runtime[key] < 1e6:
            raise ConfigError(f"{where}: runtime.{key} must be > 0, got {runtime[key]!r}")
    if runtime["truth_every"] < 1:
        raise ConfigError(f"{where}: runtime.truth_every must be >= 1")
    for key in ("listen", "connect"):
        if not all(isinstance(e, str) for e in config["zenoh"][key]):
            raise ConfigError(f"{where}: zenoh.{key} must be a list of endpoint strings")
    for section in _FREE_SECTIONS:
        if not isinstance(config[section].get("kind"), str):
            raise ConfigError(f"{where}: [{section}] needs a string 'kind'")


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


def load(
    scenario: str | Path,
    overrides: list[str] | tuple[str, ...] = (),
    **options: Any,
) -> RunConfig:
    """Build a run description from a preset name or a run file, then overrides.

    Parameters
    ----------
    scenario : str or Path
        ``"fig2"``, ``"fig3"`` or the path of a TOML run file.
    overrides : list of str
        ``section.key=value`` items, applied in order.
    **options
        Shortcuts for common ``run`` keys (``agents``, ``duration``, ``seed``,
        ``dt``); ``None`` leaves the value alone.

    Raises
    ------
    ConfigError
        Unknown preset, unreadable file, unknown section or key, wrong type.
    """
    name = str(scenario)
    if name in PRESETS:
        config = _merge(_BASE, PRESETS[name], f"preset {name}")
        where = f"preset {name}"
    else:
        path = Path(name)
        if not path.suffix == ".toml" and not path.exists():
            raise ConfigError(
                f"unknown scenario {name!r}: expected one of {', '.join(PRESETS)} "
                "or the path of a .toml run file"
            )
        try:
            data = tomllib.loads(path.read_text())
        except FileNotFoundError:
            raise ConfigError(f"run file {name} does not exist") from None
        except (OSError, UnicodeDecodeError) as error:
            raise ConfigError(f"run file {name} cannot be read: {error}") from None
        except tomllib.TOMLDecodeError as error:
            raise ConfigError(f"run file {name} is not valid TOML: {error}") from None
        base_name = data.get("run", {}).get("scenario")
        base = _merge(_BASE, PRESETS[base_name], name) if base_name in PRESETS else _BASE
        config = _merge(base, data, name)
        where = name
    for text in overrides:
        section, key, value = parse_override(text)
        config = _merge(config, {section: {key: value}}, f"--set {text}")
    unknown = set(options) - {"agents", "duration", "seed", "dt"}
    if unknown:
        raise TypeError(f"load() got unknown options {sorted(unknown)}")
    for key, value in options.items():
        if value is not None:
            config["run"][key] = value
    _check_types(config, where)
    return RunConfig(config)


def dump(config: RunConfig) -> str:
    """The run description as TOML (every value explicit), readable by :func:`load`."""
    lines: list[str] = []
    for section, values in config.items():
        lines.append(f"[{section}]")
        for key, value in values.items():
            lines.append(f"{key} = {_toml_value(value)}")
        lines.append("")
    return "\n".join(lines)


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, int | float):
        return repr(value)
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{ " + ", ".join(f"{k} = {_toml_value(v)}" for k, v in value.items()) + " }"
    raise ConfigError(f"cannot write {value!r} to TOML")


def agent_params(config: RunConfig) -> AgentParams:
    """What every agent of the run knows, as :class:`agent.step.AgentParams`."""
    consensus = config["consensus"]
    estimator = config["estimator"]
    formation = config["formation"]
    return AgentParams(
        agents=config.agents,
        basis=basis_of(config),
        gains=PIGains(
            k_p=float(consensus["k_p"]),
            k_i=float(consensus["k_i"]),
            xi=float(consensus["xi"]),
            h=config.substep,
        ),
        rounds=consensus["rounds"],
        dt=config.dt,
        sigma=float(config["world"]["sigma"]),
        omega0=float(formation["omega0"]),
        formation_gain=float(formation["gain"]),
        law=formation["law"],
        clip=float(estimator["clip"]),
        measurement=estimator["measurement"],
        eps=float(estimator["eps"]),
        consensus=consensus["method"],
    )


def basis_of(config: RunConfig) -> CosineBasis:
    """The estimation basis of the run."""
    return CosineBasis(
        mbar=config["basis"]["mbar"],
        nbar=config["basis"]["nbar"],
        width=float(config["domain"]["width"]),
        height=float(config["domain"]["height"]),
        first_index=config["basis"]["first_index"],
    )
