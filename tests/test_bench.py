"""The benchmark command runs every target and prints what it promises (``--quick``).

Only the structure of the figures is checked (keys present, numbers positive, verdicts
named), never the speed: the figures of a loaded machine are what they are.
"""

from __future__ import annotations

import json
import os
import subprocess

import pytest

from tests.helpers import environment, flowswarm

VERDICTS = ("met", "missed", "not measured")
TESTED = ("engine", "runtime", "realtime", "faults", "viz", "wire", "heals")


def _bench(target: str, *args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    env = environment()
    env.pop("FLOWSWARM_BENCH_HOG", None)
    result = subprocess.run(flowswarm("bench", target, "--quick", *args), env=env,
                            capture_output=True, text=True, timeout=timeout)
    assert result.returncode == 0, result.stderr[-3000:]
    return result


def _positive(mapping: dict, *names: str) -> None:
    for name in names:
        value = mapping[name]
        assert isinstance(value, int | float) and value > 0, (name, value)


def test_every_target_has_a_smoke_test():
    from flowswarm.bench import TARGETS

    assert set(TARGETS) == set(TESTED)


@pytest.mark.slow
def test_bench_wire_quick_prints_a_row_per_method_and_swarm():
    lines = _bench("wire").stdout.strip().splitlines()
    assert "machine" in json.loads(lines[0])
    rows = [line.split("|")[1:-1] for line in lines[3:]]
    assert len(rows) == 2 * 2 * 4  # fig2 and fig3, N = 6 and 12, four methods
    for _scenario, _, _agents, method, rounds, messages, size, gap, ratio in rows:
        assert method.strip() in ("pi", "ratio", "finite_time", "flooding")
        assert int(rounds) >= 1 and float(messages) > 0 and float(size.replace(",", "")) > 0
        if method.strip() == "flooding":
            assert float(gap) <= 1e-9 and float(ratio) <= 1.000001
            assert float(size.replace(",", "")) <= 4096


@pytest.mark.slow
@pytest.mark.processes
def test_bench_heals_quick_prints_a_row_per_fault_and_each_healed():
    lines = _bench("heals", timeout=900).stdout.strip().splitlines()
    assert "machine" in json.loads(lines[0])
    rows = [[cell.strip() for cell in line.split("|")[1:-1]] for line in lines[3:]]
    assert [row[:3] for row in rows] == [["flooding", "lockstep", "stall"],
                                         ["flooding", "lockstep", "crash"]]
    # the figures' structure only (this file's rule); test_heals.py checks the healing
    for _method, _clock, fault, gap, disagreement, ratio, snaps, incidents, healed in rows:
        assert float(gap) >= 0 and float(disagreement) >= 0 and float(ratio) > 0
        assert int(snaps) == 0 and healed in ("yes", "NO")
        assert "gone 3" in incidents, incidents
        assert ("injected 3" in incidents) == (fault == "crash")


@pytest.mark.slow
@pytest.mark.processes  # the fig3 sweep worker runs in a fresh process
def test_bench_engine_quick_prints_every_figure():
    result = _bench("engine", "--repeat", "1")
    report = json.loads(result.stdout)
    assert report["targets_wall_time_s"] == {"fig2": 0.30, "fig3": 5.5}
    for preset in ("fig2", "fig3"):
        case = report["cases"][preset]
        _positive(case, "agents", "basis_size", "channels", "rounds", "messages_per_step",
                  "peak_traced_memory_mib")
        for kernel in ("messages", "operator"):
            figures = case[kernel]
            _positive(figures, "steps", "wall_time_s", "cpu_s", "wall_s_with_setup",
                      "steps_per_s", "us_per_agent_step", "cpu_us_per_agent_step")
            target = figures["target"]
            assert target["wall_time_s_at_most"] == report["targets_wall_time_s"][preset]
            assert target["wall_time_s_of_whole_run"] > 0
            assert target["projected_from_a_shorter_run"] is True
            assert target["verdict"] in ("met", "missed")
            # > 1 when the engine is faster than the vectorized implementation
            _positive(case["speedup_vs_straightforward"][kernel], "wall", "cpu")
            _positive(case["speedup_vs_per_agent_loop"][kernel], "wall", "cpu")
            # the vectorized implementation computes the engine's run, every recorded step
            difference = case["straightforward_vs_engine_max_abs_difference"][kernel]
            assert difference["steps"] == figures["steps"] and difference["records"] > 1
            assert difference["estimates"] <= 1e-9 and difference["commands"] <= 1e-9
            assert difference["estimates_relative"] <= 1e-9
            assert difference["engine_solve_failures"] == 0
        # the straightforward figures: the vectorized implementation on the same run
        straightforward = case["straightforward"]
        assert straightforward["implementation"] == "flowswarm.bench.vectorized"
        assert straightforward["steps"] == case["operator"]["steps"]
        _positive(straightforward, "steps", "wall_time_s", "cpu_s", "wall_s_with_setup",
                  "steps_per_s", "us_per_agent_step", "cpu_us_per_agent_step")
        _positive(case["per_agent_loop"], "steps_timed", "wall_s_per_step", "cpu_s_per_step",
                  "wall_s_scaled_to_run", "cpu_s_scaled_to_run", "us_per_agent_step")
        # the per-agent loop and the batched engine compute the same run
        difference = case["per_agent_loop_vs_engine_max_abs_difference"]
        assert difference["estimates"] <= 1e-9 and difference["commands"] <= 1e-9
    worker = report["sweep_worker_fig3"]
    assert worker["peak_rss_mb"] > 0 and worker["bound_mb"] == 300
    assert worker["verdict"] in ("met", "missed")
    assert "bench engine [1/11] fig2, messages kernel" in result.stderr
    assert "fig3, straightforward vectorized implementation, 50 steps" in result.stderr


@pytest.mark.slow
@pytest.mark.processes
def test_bench_runtime_quick_prints_every_figure_beside_its_floor():
    result = _bench("runtime")
    report = json.loads(result.stdout)
    cases = report["cases"]
    assert set(cases) == {"6 agents, pi", "6 agents, finite_time"}
    for case in cases.values():
        _positive(case, "world_steps_per_s", "world_steps_per_s_whole_run",
                  "consensus_rounds_per_s", "cpu_ms_per_agent_round",
                  "cpu_s_per_step_all_processes", "edge_message_bytes", "fix_message_bytes",
                  "command_message_bytes", "edge_messages_per_step",
                  "fraction_of_floor_steps_per_s", "cpu_per_agent_round_over_floor")
        floor = case["floor"]
        assert floor["agents"] == case["agents"] == 6
        assert floor["rounds_per_step"] == case["rounds_per_step"]
        assert floor["edge_bytes"] == case["edge_message_bytes"]
        assert floor["edges"] * floor["rounds_per_step"] == case["edge_messages_per_step"]
        _positive(floor, "steps_per_s", "rounds_per_s", "step_ms_median", "step_ms_p90",
                  "cpu_ms_per_agent_round")
    assert cases["6 agents, pi"]["rounds_per_step"] == 10
    assert cases["6 agents, finite_time"]["rounds_per_step"] < 10
    _positive(report["zenoh_ping_pong"], "median_us", "p90_us")
    _positive(report["zenoh_message_cost"], "send_cpu_us", "receive_cpu_us")
    targets = {t["case"]: t for t in report["targets"]}
    assert {name: t["world_steps_per_s_at_least"] for name, t in targets.items()} == {
        "12 agents, pi": 30.0, "12 agents, finite_time": 60.0, "24 agents, pi": 12.0}
    assert all(t["verdict"] in VERDICTS for t in targets.values())
    assert "bench runtime [1/4] 6 agents, pi in lockstep" in result.stderr
    # roles on against off (mutual TLS, access control; signed items under flooding)
    roles = report["roles"]
    assert set(roles["cases"]) == {"6 agents, pi", "6 agents, flooding"}
    for case in roles["cases"].values():
        _positive(case, "world_steps_per_s_roles_off", "world_steps_per_s_roles_on",
                  "on_over_off")
    _positive(roles["signing"], "sign_us_per_item", "verify_us_per_item",
              "ms_per_agent_step_12_agents")
    assert roles["signing"]["signed_item_bytes"] == roles["signing"]["unsigned_item_bytes"] + 64


@pytest.mark.slow
@pytest.mark.processes
def test_bench_realtime_quick_prints_every_figure():
    result = _bench("realtime")
    report = json.loads(result.stdout)
    cost = report["zenoh_message_cost"]
    assert cost["send_cpu_us"] > 0 and cost["receive_cpu_us"] > 0
    assert report["cpu_hog"]["processes"] == 0
    assert [(c["speed"], c["consensus"]) for c in report["cases"]] == [
        (5.0, "pi"), (5.0, "ratio"), (5.0, "finite_time")]
    for case in report["cases"]:
        assert 0 < case["rounds_done_per_step"] <= case["rounds_per_step"]
        assert 0 <= case["skipped_step_fraction"] < 1
        assert isinstance(case["meets_fig2_bounds"], bool)
        assert case["estimate_gap"] is not None and case["estimate_gap"] >= 0
        _positive(case, "center_spread", "coef_rmse_ratio_worst", "world_steps_per_s",
                  "edge_messages_per_s_for_all_rounds", "zenoh_cpu_s_per_s_for_all_rounds")
    assert set(report["per_method"]) == {"pi", "ratio", "finite_time"}
    for best in report["per_method"].values():
        assert "highest_speed_within_bounds" in best
    assert "bench realtime [1/3] 6 agents, 5 s at speed 5, pi" in result.stderr


@pytest.mark.slow
@pytest.mark.processes
def test_bench_faults_quick_prints_the_table_the_checks_and_the_figures():
    result = _bench("faults")
    split = result.stdout.index("\n{\n")
    text, report = result.stdout[:split], json.loads(result.stdout[split + 1:])
    table = [line for line in text.splitlines() if line.startswith("| ")]
    rows = report["rows"]
    assert len(table) == 2 + len(rows) == 2 + 4 * 3 + 2 * 3 + 1
    for row in rows:
        assert "failed" not in row, row
        _positive(row, "center_spread", "coef_ratio")
        assert row["estimate_gap"] >= 0
    methods = [row["consensus"] for row in rows if row["case"].startswith("engine")]
    assert methods == ["pi", "ratio", "finite_time"] * 4
    assert "finite_time estimate gap <= ratio's on every engine row: " in text
    check = report["checks"]
    assert isinstance(check["finite_time_gap_at_most_ratio_on_every_engine_row"], bool)
    assert [d["loss"] for d in check["rows"]] == [0.0, 0.1, 0.3, 0.5]
    lockstep = rows[-1]
    assert lockstep["case"].startswith("processes (6, lockstep)")
    _positive(lockstep, "wall_s", "fault_free_wall_s", "wall_ratio_vs_fault_free",
              "injected_loss")
    assert lockstep["max_abs_difference_from_sim"] is not None
    assert lockstep["max_abs_difference_from_sim"] >= 0
    assert "lockstep row: " in text and "against flowswarm sim of its run.toml" in text
    assert "bench faults [21/21] flowswarm sim" in result.stderr


@pytest.mark.slow
@pytest.mark.processes
def test_bench_viz_quick_prints_every_figure():
    result = _bench("viz")
    report = json.loads(result.stdout)
    for clock in ("lockstep", "realtime"):
        case = report[clock]
        for side in ("without_viewer", "with_viewer"):
            _positive(case[side], "steps_per_s", "wall_time_s", "cpu_s_all_processes")
        assert case["without_viewer"]["recording_mib"] is None
        assert case["with_viewer"]["recording_mib"] > 0
        assert isinstance(case["slowdown_percent"], float)
        assert isinstance(case["viewer_cpu_s"], float)
    assert "bench viz [4/4] realtime" in result.stderr


@pytest.mark.processes
def test_cpu_hogs_start_at_nice_zero_and_are_gone_after(monkeypatch):
    from flowswarm.bench.realtime import HOG_VARIABLE, _hog_count, start_hogs, stop_hogs

    monkeypatch.setenv(HOG_VARIABLE, "2")
    assert _hog_count(None) == 2 and _hog_count(0) == 0
    monkeypatch.setenv(HOG_VARIABLE, "many")
    with pytest.raises(ValueError, match=HOG_VARIABLE):
        _hog_count(None)
    hogs = start_hogs(1)
    try:
        assert hogs[0].poll() is None
        assert os.getpriority(os.PRIO_PROCESS, hogs[0].pid) == max(0, os.nice(0))
    finally:
        stop_hogs(hogs)
    assert all(hog.poll() is not None for hog in hogs)


def test_the_highest_speed_within_bounds_per_method():
    from flowswarm.bench.realtime import best_speeds, within_bounds

    assert within_bounds(0.05, 1.2) and not within_bounds(0.051, 1.0)
    assert not within_bounds(None, 1.0)
    cases = [{"consensus": "pi", "speed": s, "meets_fig2_bounds": ok}
             for s, ok in ((1.0, True), (2.0, True), (3.0, False), (5.0, True))]
    best = best_speeds(cases, ("pi", "ratio"))
    assert best["pi"] == {"highest_speed_within_bounds": 5.0,
                          "speeds_within_bounds": [1.0, 2.0, 5.0],
                          "every_lower_speed_within_bounds": False}
    assert best["ratio"]["highest_speed_within_bounds"] is None


def test_case_progress_names_each_case_and_the_time_left():
    import io
    import re

    from simworld.progress import CaseProgress

    stream = io.StringIO()
    announce = CaseProgress("bench x", 3, stream=stream)
    announce("first")
    announce("second")
    announce("third")
    lines = stream.getvalue().splitlines()
    assert lines[0] == "bench x [1/3] first"  # nothing measured yet, so no estimate
    assert re.fullmatch(r"bench x \[2/3\] second, about [0-9.]+ min left", lines[1])
    assert re.fullmatch(r"bench x \[3/3\] third, about [0-9.]+ min left", lines[2])
