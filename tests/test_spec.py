"""Tests for agent.spec: the one run description (presets, run files, overrides, checks)."""

from __future__ import annotations

import copy
import math
import pickle

import numpy as np
import pytest

from agent.consensus import (
    CentralizedConsensus,
    FiniteTimeConsensus,
    PIConsensus,
    RatioConsensus,
)
from agent.errors import ConfigError, TopologyError, UnstableConsensusError
from agent.spec import (
    PRESETS,
    SECTIONS,
    RunSpec,
    defaults,
    differences,
    dump,
    load_spec,
    parse_override,
    schema_table,
    spec_from_dict,
)
from simworld.engine import run
from topologies.graph import directed_ring, save


def write(tmp_path, text: str, name: str = "run.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


# ------------------------------------------------------------------ presets


def test_fig2_preset() -> None:
    spec = load_spec("fig2")
    assert isinstance(spec, RunSpec)
    assert spec.scenario == "fig2"
    assert (spec.basis.mbar, spec.basis.nbar, spec.basis.size) == (2, 5, 10)
    assert spec.flow.kind == "basis" and spec.flow.max_speed == 0.5
    assert spec.agents == 12 and spec.dt == 0.1 and spec.seed == 0
    assert spec.steps == 1500
    assert spec.consensus.method == "pi" and spec.consensus.rounds is None
    assert spec.rounds == 10
    assert spec.substep == pytest.approx(0.01)
    assert spec.estimator.prior_sd == 0.1
    assert spec.prior_information == pytest.approx(100.0, rel=1e-14)
    assert spec.world.start == "gaussian" and spec.world.start_spread == 2.0
    assert spec.graph.n == 12 and len(spec.graph.edges) == 48
    assert spec.domain_centre == 5 + 5j
    assert spec.focus_agent == 5
    assert spec.layout.channels == 55 + 20 == spec.channels
    assert not spec.faults.active


def test_fig3_preset() -> None:
    spec = load_spec("fig3")
    assert spec.scenario == "fig3"
    assert (spec.basis.mbar, spec.basis.nbar) == (10, 10)
    assert spec.flow.kind == "fourier" and spec.flow.modes == 8
    assert spec.output.metrics_every == 10
    # what the preset does not name takes the defaults
    assert spec.consensus.k_p == 5.0 and spec.formation.law == "laplacian"


def test_presets_are_complete_descriptions_and_not_shared() -> None:
    for name in PRESETS:
        spec = load_spec(name)
        assert set(spec.to_dict()) == set(SECTIONS)
    # a spec's dict is a copy: changing it does not change the preset or the spec
    spec = load_spec("fig2")
    values = spec.to_dict()
    values["consensus"]["k_p"] = 99.0
    assert spec.consensus.k_p == 5.0
    assert load_spec("fig2").consensus.k_p == 5.0
    assert defaults()["consensus"]["k_p"] == 5.0


def test_sections_read_as_attributes_and_items() -> None:
    spec = load_spec("fig2")
    assert spec.consensus.k_p == spec.consensus["k_p"] == 5.0
    assert dict(spec.formation) == spec.to_dict()["formation"]
    with pytest.raises(AttributeError, match="no key 'kp'"):
        spec.consensus.kp  # noqa: B018
    with pytest.raises(AttributeError):
        spec.solver  # noqa: B018


def test_unknown_scenario_refused() -> None:
    with pytest.raises(ConfigError, match="unknown scenario 'fig9'.*fig2, fig3"):
        load_spec("fig9")


# ------------------------------------------------------------------ run files


def test_run_file_overrides_preset(tmp_path) -> None:
    path = write(tmp_path, '[run]\nscenario = "fig3"\nduration = 2.0\n[consensus]\nk_i = 0.5\n')
    spec = load_spec(path)
    assert spec.basis.mbar == 10  # from the fig3 preset
    assert spec.consensus.k_i == 0.5  # from the file
    assert spec.consensus.k_p == 5.0  # the default
    assert spec.steps == 20
    assert spec.base_dir == tmp_path


def test_run_file_without_scenario_starts_from_the_defaults(tmp_path) -> None:
    spec = load_spec(write(tmp_path, "[run]\nagents = 5\n"))
    assert spec.scenario == "custom"
    assert spec.agents == 5
    assert spec.to_dict()["basis"] == defaults()["basis"]


def test_run_file_with_unknown_preset_refused(tmp_path) -> None:
    path = write(tmp_path, '[run]\nscenario = "fig3x"\n')
    with pytest.raises(ConfigError, match="run.scenario 'fig3x' is not a preset.*fig2"):
        load_spec(path)


def test_run_file_errors_name_the_file_and_the_key(tmp_path) -> None:
    with pytest.raises(ConfigError, match=r"unknown key consensus\.kp.*consensus\.k_p"):
        load_spec(write(tmp_path, "[consensus]\nkp = 1.0\n"))
    with pytest.raises(ConfigError, match=r"unknown section \[solver\]"):
        load_spec(write(tmp_path, "[solver]\ntolerance = 1\n"))
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_spec(write(tmp_path, "[consensus\n"))
    with pytest.raises(ConfigError, match="does not exist"):
        load_spec(tmp_path / "missing.toml")
    with pytest.raises(ConfigError, match=r"\[consensus\] must be a table"):
        load_spec(write(tmp_path, "consensus = 3\n"))


def test_topology_file_is_found_next_to_the_run_file(tmp_path) -> None:
    (tmp_path / "graphs").mkdir()
    save(directed_ring(3), tmp_path / "graphs" / "three.json")
    spec = load_spec(write(tmp_path, '[run]\nagents = 3\n[topology]\nkind = "file"\n'
                                     'path = "graphs/three.json"\n[formation]\n'
                                     'law = "consensus"\n[consensus]\nk_p = 20.0\n'))
    assert spec.graph.in_neighbours == directed_ring(3).in_neighbours
    assert spec.graph.n == 3


# ------------------------------------------------------------------ refusals


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("consensus.kp=1", r"unknown key consensus\.kp; accepted: consensus\.method"),
        ("solver.tolerance=1", r"unknown section \[solver\]"),
        ("consensus.rounds=2.5", r"consensus\.rounds must be an? integer or nothing, got 2\.5"),
        ('run.agents="12"', r"run\.agents must be an? integer, got '12'"),
        ("basis.mbar=true", r"basis\.mbar must be an? integer, got True"),
        ("formation.gain=[1, 2]", r"formation\.gain must be a number"),
        ("consensus.k_p=true", r"consensus\.k_p must be a number, got True"),
        ("consensus.method=gossip", r"consensus\.method must be one of 'pi', 'ratio'"),
        ("world.start=ring", r"world\.start must be one of 'gaussian', 'disc'"),
        ("run.agents=0", r"run\.agents must be >= 1"),
        ("run.dt=0", r"run\.dt must be > 0"),
        ("estimator.clip=1.0", r"estimator\.clip must be <= 0\.999"),
        ("estimator.prior_sd=0", r"estimator\.prior_sd must be >= 1e-100"),
        ("consensus.k_i=nan", r"consensus\.k_i must be finite"),
        ("formation.omega0=0", r"formation\.omega0 must be at least 1e-3 in size"),
        ("formation.omega0=1e-320", r"formation\.omega0 must be at least 1e-3 in size"),
        # overflow in what the key feeds is refused by the key's own bound
        ("formation.gain=1e308", r"formation\.gain must be <= 1000"),
        ("consensus.k_p=1e308", r"consensus\.k_p must be <= 1e\+06"),
        ("world.sigma=0", r"world\.sigma must be > 0"),
        ('world.sigma="big"', r"world\.sigma must be a number or list"),
        ("zenoh.listen=[1]", r"zenoh\.listen must be a list of endpoint strings"),
    ],
)
def test_bad_values_refused_naming_the_key(override: str, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        load_spec("fig2", [override])


def test_retired_eps_refused_with_a_hint(tmp_path) -> None:
    with pytest.raises(ConfigError, match=r"estimator\.eps.*replaced by estimator\.prior_sd"):
        load_spec("fig2", ["estimator.eps=0.001"])
    with pytest.raises(ConfigError, match="prior_sd"):
        load_spec(write(tmp_path, "[estimator]\neps = 1e-3\n"))
    with pytest.raises(ConfigError, match="prior_sd"):
        spec_from_dict({"estimator": {"eps": 1e-3}})


def test_rounds_with_finite_time_refused() -> None:
    with pytest.raises(ConfigError, match=r"consensus\.rounds cannot be set.*finite_time"):
        load_spec("fig2", ["consensus.method=finite_time", "consensus.rounds=4"])
    # without it the graph gives the rounds: the paper ring has 4 distinct eigenvalues
    assert load_spec("fig2", ["consensus.method=finite_time"]).rounds == 4


def test_rounds_per_method() -> None:
    assert load_spec("fig2", ["consensus.method=ratio"]).rounds == 10
    assert load_spec("fig2", ["consensus.rounds=3"]).rounds == 3
    assert load_spec("fig2", ["consensus.method=centralized"]).rounds == 1
    methods = {
        "pi": PIConsensus, "ratio": RatioConsensus, "finite_time": FiniteTimeConsensus,
        "centralized": CentralizedConsensus,
    }
    for name, kind in methods.items():
        spec = load_spec("fig2", [f"consensus.method={name}"])
        assert isinstance(spec.method, kind) and spec.method.name == name


def test_per_agent_sigma() -> None:
    spec = load_spec("fig2", ["world.sigma=[0.01, 0.02, 0.03]"], agents=3)
    np.testing.assert_array_equal(spec.sigma, [0.01, 0.02, 0.03])
    np.testing.assert_allclose(spec.flow_sigma, np.sqrt(2) * spec.sigma / spec.dt)
    np.testing.assert_array_equal(load_spec("fig2").sigma, np.full(12, 0.01))
    assert np.all(load_spec("fig2", ["world.flow_sigma=0.5"]).flow_sigma == 0.5)
    for bad in ("[0.01, 0.02]", "[0.01, 0.02, 0.03, 0.04]", "[]"):
        with pytest.raises(ConfigError, match="a list of 3 numbers"):
            load_spec("fig2", [f"world.sigma={bad}"], agents=3)
    with pytest.raises(ConfigError, match="a list of 3 numbers"):
        load_spec("fig2", ["world.sigma=[0.01, true, 0.03]"], agents=3)
    with pytest.raises(ConfigError, match="must be > 0"):
        load_spec("fig2", ["world.sigma=[0.01, -0.02, 0.03]"], agents=3)


def test_a_perfect_flow_sensor_is_refused_like_a_perfect_gps() -> None:
    """The filter weighs a direct flow reading by ``1 / flow_sigma^2``, as it weighs a
    position difference by ``1 / R``: zero noise is infinite information (NaN in the
    consensus, and the run stops in a linear-algebra error)."""
    with pytest.raises(ConfigError, match=r"world\.flow_sigma must be > 0"):
        load_spec("fig2", ["estimator.measurement=direct", "world.flow_sigma=0"])


def test_graph_and_law_checked_together() -> None:
    with pytest.raises(ConfigError, match="symmetric"):
        load_spec("fig2", ["topology.kind=directed_ring", "consensus.k_p=20"])
    with pytest.raises(ConfigError, match="all_to_all"):
        load_spec("fig2", ["formation.law=all_to_all"])
    assert load_spec("fig2", ["formation.law=all_to_all", "topology.kind=complete"])
    with pytest.raises(UnstableConsensusError, match="K_P"):
        load_spec("fig2", ["topology.kind=directed_ring", "formation.law=consensus"])
    with pytest.raises(TopologyError, match="does not take key"):
        load_spec("fig2", ["topology.hops=2"])  # the ring has no hops


def test_lockstep_refuses_wall_clock_faults() -> None:
    with pytest.raises(ConfigError, match=r"delay.*lockstep.*runtime\.clock = \"realtime\""):
        load_spec("fig2", ["faults.delay=0.01"])
    with pytest.raises(ConfigError, match="jitter.*realtime"):
        load_spec("fig2", ["faults.jitter=0.01"])
    with pytest.raises(ConfigError, match="only loss is injected"):
        load_spec("fig2", ["faults.fixes={jitter=0.01}", "runtime.clock=realtime"])
    spec = load_spec("fig2", ["faults.delay=0.01", "runtime.clock=realtime"])
    assert spec.faults.timed_faults() == ["delay"]


def test_operator_kernel_refuses_edge_faults() -> None:
    with pytest.raises(ConfigError, match="kernel = messages"):
        load_spec("fig2", ["engine.kernel=operator", "faults.loss=0.1"])
    # a lost fix leaves its agent out of a step, which the one linear map cannot do
    with pytest.raises(ConfigError, match="kernel = messages"):
        load_spec("fig2", ["engine.kernel=operator", "faults.fixes={loss=0.1}"])
    # lost commands do not touch the consensus messages
    assert load_spec("fig2", ["engine.kernel=operator", "faults.commands={loss=0.1}"])


def test_the_default_kernel_is_the_fast_one_unless_messages_can_be_lost() -> None:
    assert load_spec("fig2").kernel == "operator"
    assert load_spec("fig2", ["faults.loss=0.1"]).kernel == "messages"
    assert load_spec("fig2", ["faults.fixes={loss=0.1}"]).kernel == "messages"
    assert load_spec("fig2", ["engine.kernel=messages"]).kernel == "messages"


def test_load_spec_refuses_unknown_keywords() -> None:
    with pytest.raises(TypeError, match="agent"):
        load_spec("fig2", agent=3)
    with pytest.raises(TypeError):
        load_spec("fig2", overrides=(), rounds=3)
    spec = load_spec("fig2", agents=4, duration=2.0, seed=7, dt=0.05)
    assert (spec.agents, spec.steps, spec.seed, spec.dt) == (4, 40, 7, 0.05)
    assert load_spec("fig2", agents=None).agents == 12  # None leaves the value alone


# ------------------------------------------------------------------ overrides


def test_parse_override() -> None:
    assert parse_override("consensus.k_p=7.5") == ("consensus", "k_p", 7.5)
    assert parse_override("formation.law=consensus") == ("formation", "law", "consensus")
    assert parse_override("faults.fixes={loss=0.2}") == ("faults", "fixes", {"loss": 0.2})
    assert parse_override(" world.sigma = [0.1, 0.2] ") == ("world", "sigma", [0.1, 0.2])
    for bad in ("consensus.k_p", "k_p=1", ".k_p=1", "consensus.=1"):
        with pytest.raises(ConfigError, match="section.key=value"):
            parse_override(bad)


def test_set_overrides_are_applied_in_order() -> None:
    spec = load_spec("fig2", ["consensus.k_p=7.5", "formation.law=consensus", "consensus.k_p=8"],
                     seed=4)
    assert spec.consensus.k_p == 8.0
    assert spec.formation.law == "consensus"
    assert spec.seed == 4 and spec.scenario == "fig2"
    assert spec.channels == spec.layout.channels + 2  # the centre rides on the consensus
    # an integer where a number is wanted becomes a float
    value = load_spec("fig2", ["consensus.k_i=7"]).consensus.k_i
    assert value == 7.0 and type(value) is float


def test_a_new_kind_drops_the_old_kinds_keys() -> None:
    spec = load_spec("fig2", ["topology.kind=directed_ring", "topology.hops=2",
                              "formation.law=consensus", "consensus.k_p=20"])
    assert dict(spec.topology) == {"kind": "directed_ring", "hops": 2}
    again = spec.replace(["topology.kind=ring"])
    assert dict(again.topology) == {"kind": "ring"}
    flow = load_spec("fig2", ["flow.kind=uniform", "flow.value=[0.1, 0.2]"])
    assert dict(flow.flow) == {"kind": "uniform", "value": [0.1, 0.2]}


def test_replace_returns_a_new_spec() -> None:
    spec = load_spec("fig2")
    other = spec.replace(["consensus.k_p=30"], agents=6)
    assert other.consensus.k_p == 30.0 and other.agents == 6 and other.graph.n == 6
    assert spec.consensus.k_p == 5.0 and spec.agents == 12 and spec.graph.n == 12
    with pytest.raises(ConfigError, match="prior_sd"):
        spec.replace(["estimator.eps=1"])
    with pytest.raises(ConfigError, match="unknown key"):
        spec.replace(["consensus.kp=1"])


def test_differences_names_the_first_differing_keys() -> None:
    ours = load_spec("fig2").to_dict()
    theirs = load_spec("fig2", ["consensus.k_p=30", "run.seed=3", "world.sigma=0.02"]).to_dict()
    assert differences(ours, theirs) == [
        "consensus.k_p: 5.0 | 30.0", "run.seed: 0 | 3", "world.sigma: 0.01 | 0.02"]
    assert differences(ours, theirs, limit=1) == ["consensus.k_p: 5.0 | 30.0"]
    assert differences(ours, ours) == []
    partial = {k: v for k, v in ours.items() if k != "zenoh"}
    assert differences(ours, partial) == ["zenoh.connect: [] | '<unset>'",
                                          "zenoh.listen: [] | '<unset>'"]


def test_shared_dict_leaves_out_how_a_process_connects() -> None:
    spec = load_spec("fig2", ['zenoh.listen=["tcp/127.0.0.1:7447"]'])
    shared = spec.shared_dict()
    assert "zenoh" not in shared and "auth" not in shared
    assert shared == load_spec("fig2").shared_dict()


# ------------------------------------------------------------------ dump and load


@pytest.mark.parametrize(
    "overrides",
    [
        [],
        ["consensus.method=finite_time"],
        ["consensus.method=ratio", "consensus.rounds=7", "faults.loss=0.3",
         "faults.fixes={loss=0.2}", "faults.partitions=[{start=1.0, end=2.0, split=[0, 1]}]",
         "world.sigma=[0.01, 0.02, 0.03]", "world.flow_sigma=0.5", "world.start=disc"],
        ["consensus.k_p=20", "formation.law=consensus", "topology.kind=directed_ring",
         "topology.hops=2", 'runtime.run_id="a\\"b\\\\c"'],
    ],
    ids=["pi", "finite_time", "ratio-faults", "directed"],
)
def test_dump_load_round_trip(tmp_path, overrides) -> None:
    agents = 3 if any("sigma=[" in o for o in overrides) else None
    spec = load_spec("fig2", overrides, duration=5.0, seed=9, agents=agents)
    path = write(tmp_path, dump(spec))
    again = load_spec(path)
    assert again.to_dict() == spec.to_dict()
    assert again == spec
    # types survive (5.0 stays a float, 9 an int); None values are comments
    assert type(again.run.duration) is float and type(again.seed) is int
    assert again.consensus.rounds == spec.consensus.rounds
    assert again.rounds == spec.rounds
    assert again.steps == spec.steps == 50
    # and the nested dict of a peer gives the same description
    assert spec_from_dict(spec.to_dict()).to_dict() == spec.to_dict()


def test_dump_writes_unset_values_as_comments() -> None:
    text = dump(load_spec("fig2", ["consensus.method=finite_time"]))
    assert "# rounds: from the method: 4 per step" in text
    assert "# flow_sigma:" in text
    assert "[faults]" in text and "[auth]" in text


def test_dump_escapes_control_characters(tmp_path) -> None:
    """A string with a newline is a valid value (TOML reads ``"a\\nb"``), and the dump of
    a description must read back: control characters need escapes in a basic string."""
    spec = load_spec("fig2", ['runtime.run_id="a\\nb"'])
    assert spec.runtime.run_id == "a\nb"
    assert load_spec(write(tmp_path, dump(spec))).to_dict() == spec.to_dict()


def test_spec_from_dict_fills_in_the_preset() -> None:
    spec = spec_from_dict({"run": {"scenario": "fig3", "agents": 4}})
    assert spec.agents == 4 and spec.basis.mbar == 10
    with pytest.raises(ConfigError, match="not a preset"):
        spec_from_dict({"run": {"scenario": "fig3x"}})


# ------------------------------------------------------------------ small swarms


@pytest.mark.parametrize(
    ("agents", "neighbours"),
    [(1, ((),)), (2, ((1,), (0,))), (3, ((1, 2), (0, 2), (0, 1))),
     (4, ((1, 2, 3), (0, 2, 3), (0, 1, 3), (0, 1, 2)))],
)
def test_default_ring_adapts_to_small_swarms(agents: int, neighbours) -> None:
    spec = load_spec("fig2", ["output.metrics_every=1"], agents=agents, duration=0.5)
    assert spec.graph.in_neighbours == neighbours
    assert spec.focus_agent == agents - 1
    for method in ("pi", "ratio", "finite_time", "centralized"):
        result = run(spec.replace([f"consensus.method={method}"]))
        assert result.series["positions"].shape == (6, agents)
        assert np.all(np.isfinite(result.series["estimates"]))


# ------------------------------------------------------------------ schema


def test_schema_table_covers_every_key() -> None:
    rows = schema_table()
    names = [row[0] for row in rows]
    assert len(names) == len(set(names))
    expected = {f"{section}.{key.name}" for section, keys in SECTIONS.items() for key in keys}
    assert expected <= set(names)
    assert {"faults.*", "auth.*"} <= set(names)
    assert set(names) - expected == {"faults.*", "auth.*"}
    for name, type_name, default, meaning in rows:
        assert type_name and default and meaning, name
    assert dict((r[0], r[2]) for r in rows)["consensus.rounds"] == "from the method"


def test_schema_defaults_are_accepted_by_their_own_keys() -> None:
    for section, keys in SECTIONS.items():
        for key in keys:
            if key.default is not None:
                key.check(key.default, f"{section}.{key.name}")
    spec = spec_from_dict({})
    assert spec.scenario == "custom"
    assert math.isclose(spec.run.duration, 150.0)


def test_a_used_spec_pickles_and_copies_to_an_equal_spec():
    """Sweep workers receive specs by pickle; one whose sections and derived objects were
    already read must travel too (a Section once recursed forever when unpickled)."""
    spec = load_spec("fig2", overrides=["consensus.k_p=7"])
    assert spec.consensus.k_p == 7.0 and spec.method.rounds == 10 and spec.steps == 1500
    for copied in (pickle.loads(pickle.dumps(spec)), copy.deepcopy(spec)):
        assert copied == spec and copied.consensus.k_p == 7.0 and copied.steps == 1500
    assert pickle.loads(pickle.dumps(spec.consensus)).k_p == 7.0


def test_a_run_file_must_be_a_regular_file_of_at_most_a_mebibyte(tmp_path) -> None:
    """`--scenario /dev/zero` once read until the OOM killer came (24 GB)."""
    with pytest.raises(ConfigError, match="not a regular file"):
        load_spec("/dev/zero")
    with pytest.raises(ConfigError, match="not a regular file"):
        load_spec(str(tmp_path))
    big = tmp_path / "big.toml"
    big.write_text("# padding\n" * (2**20 // 10 + 1))
    with pytest.raises(ConfigError, match="larger than 1,048,576 bytes"):
        load_spec(str(big))
    small = tmp_path / "small.toml"
    small.write_text('[run]\nscenario = "fig2"\n' + "# padding\n" * 1000)
    assert load_spec(str(small)).agents == load_spec("fig2").agents


@pytest.mark.parametrize("value", ["1e308", "0", "1e-200"])
def test_a_prior_whose_information_is_no_normal_float_is_refused_naming_the_key(value):
    """1 / prior_sd^2 once overflowed into "(34, 'Numerical result out of range')"."""
    with pytest.raises(ConfigError, match="estimator.prior_sd must be"):
        load_spec("fig2", [f"estimator.prior_sd={value}"])


def test_the_typed_sections_declare_exactly_the_schemas_keys() -> None:
    """What a type checker is told a section holds is what the schema holds, with the
    type the schema names (agent/spec_sections.py)."""
    import typing

    from agent.spec import KIND_SECTIONS, SECTIONS, TABLE_SECTIONS
    from agent.spec_sections import TYPED

    types = {"string": "str", "integer": "int", "number": "float",
             "integer or nothing": "int | None", "number or nothing": "float | None",
             "number or list": "float | list[float]", "list": "list[str]"}
    assert set(TYPED) == set(SECTIONS) - set(KIND_SECTIONS) - set(TABLE_SECTIONS) - {"basis"}
    for name, kind in TYPED.items():
        declared = {key: value for key, value in typing.get_type_hints(kind).items()
                    if key not in ("name", "data")}
        schema = {key.name: types[key.type_name()] for key in SECTIONS[name]}
        assert {key: str(value) for key, value in kind.__annotations__.items()} == schema, name
        assert set(declared) == set(schema), name
    spec = load_spec("fig2")
    assert isinstance(spec.consensus.k_p, float) and spec.consensus.method == "pi"
    assert type(spec.consensus).__name__ == "ConsensusSection"
