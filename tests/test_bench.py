"""The benchmark command runs and prints what it promises (figures are not judged here)."""

from __future__ import annotations

import json
import subprocess

from tests.helpers import environment, flowswarm


def test_bench_engine_quick_prints_every_figure():
    result = subprocess.run(
        flowswarm("bench", "engine", "--quick", "--repeat", "1"),
        env=environment(), capture_output=True, text=True, timeout=300,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    report = json.loads(result.stdout)
    for preset in ("fig2", "fig3"):
        case = report["cases"][preset]
        for kernel in ("messages", "operator"):
            assert case[kernel]["steps_per_s"] > 0
            assert case[kernel]["us_per_agent_step"] > 0
        assert case["straightforward"]["cpu_s_per_step"] > 0
        assert case["peak_traced_memory_mib"] > 0
        assert case["speedup_vs_straightforward"]["messages"] > 0


def test_bench_realtime_quick_prints_every_figure():
    result = subprocess.run(
        flowswarm("bench", "realtime", "--quick"),
        env=environment(), capture_output=True, text=True, timeout=300,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    report = json.loads(result.stdout)
    cost = report["zenoh_message_cost"]
    assert cost["send_cpu_us"] > 0 and cost["receive_cpu_us"] > 0
    (case,) = report["cases"]
    assert case["speed"] == 5.0 and case["consensus"] == "ratio"
    assert 0 < case["rounds_done_per_step"] <= 10
    assert 0 <= case["skipped_step_fraction"] < 1
    assert isinstance(case["meets_fig2_bounds"], bool)
    assert case["zenoh_cpu_s_per_s_for_all_rounds"] > 0
    assert "bench realtime [1/1] 6 agents, 5 s at speed 5, ratio" in result.stderr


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
