"""A flooding swarm heals: a stalled (SIGSTOP, then SIGCONT) agent and a crashed and
restarted one end holding what everyone holds, and the run says what happened.

Real processes over real Zenoh on 127.0.0.1, lockstep, 6 agents on the fig2 ring.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time

import pytest

from tests.helpers import children_of, environment, finish, flowswarm, free_port, kill_tree

pytestmark = [pytest.mark.processes, pytest.mark.slow]


def _demo(out, *settings: str, duration: float) -> subprocess.Popen:
    sets = [item for setting in settings for item in ("--set", setting)]
    return subprocess.Popen(flowswarm(
        "demo", "--scenario", "fig2", "--agents", "6", "--duration", str(duration),
        "--seed", "3", "--out", str(out), "--listen", f"tcp/127.0.0.1:{free_port()}",
        "--quiet", "--rerun", "off", "--set", "consensus.method=flooding", *sets),
        env=environment(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _agent_pid(demo: subprocess.Popen, agent: int) -> int:
    for pid in children_of(demo.pid):
        try:
            command = open(f"/proc/{pid}/cmdline", "rb").read().split(b"\0")
        except OSError:
            continue
        if b"agent" in command and b"--id" in command and \
                command[command.index(b"--id") + 1] == str(agent).encode():
            return pid
    raise AssertionError(f"no process of agent {agent}")


def _reached(out) -> int:
    try:
        return json.loads((out / "summary.json").read_text()).get("reached_step", 0)
    except (OSError, ValueError):
        return 0


def _healed(summary: dict) -> None:
    final = summary["final"]
    assert summary["complete"] is True
    assert final["estimate_disagreement"] <= 1e-6
    assert summary["ratios"]["flow_rmse_path_worst"] <= 1.05


def test_a_stalled_agent_comes_back_and_the_swarm_agrees_again(tmp_path):
    out = tmp_path / "stall"
    demo = _demo(out, duration=60)
    try:
        deadline = time.monotonic() + 120
        while _reached(out) < 100 and time.monotonic() < deadline and demo.poll() is None:
            time.sleep(0.2)
        pid = _agent_pid(demo, 3)
        os.kill(pid, signal.SIGSTOP)
        time.sleep(14)  # past Zenoh's lease: its token goes away
        os.kill(pid, signal.SIGCONT)
        stdout, stderr = finish(demo, 300, "the stalled run")
    finally:
        kill_tree(demo)
    assert demo.returncode == 0, stderr[-2000:]
    summary = json.loads((out / "summary.json").read_text())
    _healed(summary)
    kinds = [(i["kind"], i.get("agent")) for i in summary["incidents"]]
    assert ("gone", 3) in kinds and ("back", 3) in kinds
    assert "incidents" in stdout and "back agent 3" in stdout


def test_a_crashed_and_restarted_agent_rebuilds_what_it_held(tmp_path):
    out = tmp_path / "crash"
    demo = _demo(out, "faults.crashes=[{agent=3,at=4.0,restart=7.0}]", duration=20)
    stdout, stderr = finish(demo, 300, "the crash run")
    assert demo.returncode == 0, stderr[-2000:]
    summary = json.loads((out / "summary.json").read_text())
    _healed(summary)
    assert summary["final"]["estimate_gap"] <= 1e-6
    kinds = [i["kind"] for i in summary["incidents"]]
    assert kinds[0] == "injected" and "back" in kinds


def test_a_restarted_pi_agent_takes_a_neighbours_filter_and_the_swarm_stays_sound(tmp_path):
    """PI integrates I += N Cbar: a restarted process would start from the prior, missing
    everything measured before. It asks its in-neighbours' snapshot queryables and takes
    the newest filter; the run ends with every agent near the others and the centralized
    filter."""
    out = tmp_path / "pi-crash"
    demo = _demo(out, "consensus.method=pi", "faults.crashes=[{agent=3,at=4.0,restart=7.0}]",
                 duration=20)
    stdout, stderr = finish(demo, 300, "the PI crash run")
    assert demo.returncode == 0, stderr[-2000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["complete"] is True
    assert summary["network"]["snapshots_adopted"] == 1
    assert summary["network"]["snapshots_missing"] == 0
    log = (out / "agent-3.log").read_text()
    assert "took agent" in log and "filter of step" in log
    # measured on this 20 s run: disagreement 0.01-0.014 and worst/centralized 1.18-1.22
    # with the snapshot, 0.33 and 2.97 without (the 150 s gate of 1.2 is docs/benchmarks.md's)
    assert summary["final"]["estimate_disagreement"] <= 0.1
    assert summary["ratios"]["flow_rmse_path_worst"] <= 1.5


def test_a_stalled_pi_agent_comes_back_without_holding_the_world_or_skewing_the_swarm(
        tmp_path):
    """Lockstep PI, agent 3 stopped for 14 s (its token goes) and continued. It steps on
    the newest fix at once (it had waited out a round timeout per round and held the world
    for 30 s), it is a member again only from its first command (until then the others
    averaged over 5 but counted 6), and it keeps its PI state: the run ends near the
    centralized filter (measured before: 2.3 and 9.3 times its error on 150 s runs)."""
    out = tmp_path / "pi-stall"
    demo = _demo(out, "consensus.method=pi", duration=60)
    try:
        deadline = time.monotonic() + 120
        while _reached(out) < 100 and time.monotonic() < deadline and demo.poll() is None:
            time.sleep(0.2)
        pid = _agent_pid(demo, 3)
        os.kill(pid, signal.SIGSTOP)
        time.sleep(14)
        os.kill(pid, signal.SIGCONT)
        stdout, stderr = finish(demo, 300, "the PI stall run")
    finally:
        kill_tree(demo)
    assert demo.returncode == 0, stderr[-2000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["complete"] is True
    incidents = summary["incidents"]
    kinds = [(i["kind"], i.get("agent")) for i in incidents]
    assert ("gone", 3) in kinds and ("back", 3) in kinds
    # a stall after it is back would mean it held the world up while catching up
    back = next(i["step"] for i in incidents if i["kind"] == "back" and i.get("agent") == 3)
    assert not [i for i in incidents if i["kind"] == "stalled" and i["step"] > back], incidents
    rebased = [i["step"] for i in incidents if i["kind"] == "rebased"]
    assert len(rebased) == 2 and rebased[1] >= back
    # on this 60 s run (10 s before the stall, 36 after it) measured 1.33 once, in CI;
    # 2.3 and 9.3 before the fixes on 150 s runs (the 150 s gate of 1.2 is
    # docs/benchmarks.md's "Heals", met there); the final path ratio is of two errors of
    # about 5e-4, so this bound is loose on purpose
    assert summary["ratios"]["flow_rmse_path_worst"] <= 1.6
    assert summary["final"]["estimate_disagreement"] <= 0.2
