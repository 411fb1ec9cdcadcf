"""Faults on real processes over real Zenoh: loss with delay, bursty loss, lost fixes,
a partition. In lockstep every injected fault is decided by the seeded per-link streams
that sender, receiver and engine all evaluate, so a faulty lockstep run never waits for
a message dropped on purpose and equals ``flowswarm sim`` on the same run file bit for
bit.

These runs start the swarm in a disc of radius 1 (``world.start = "disc"``): what is
tested is the faults, and a formation that starts compact forms within their short
durations (the presets' spread start needs most of 150 s).
"""

from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest

from tests.helpers import environment, flowswarm

pytestmark = [pytest.mark.processes, pytest.mark.slow]

COMPACT = ("--set", "world.start=disc", "--set", "world.start_spread=1.0")
COMPARED = ("estimates", "positions", "headings", "commands", "estimate_centralized")


def _demo(tmp_path, *args: str, timeout: float = 240) -> tuple[dict, dict]:
    out = tmp_path / "run"
    result = subprocess.run(
        flowswarm("demo", "--rerun", "off", "--quiet", "--agents", "6", "--out", str(out),
                  *COMPACT, *args),
        env=environment(), capture_output=True, text=True, timeout=timeout,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    return summary, dict(np.load(out / "timeseries.npz"))


def _assert_equals_engine(tmp_path, series: dict) -> None:
    """The lockstep run equals the in-process engine on its run file, bit for bit."""
    result = subprocess.run(
        flowswarm("sim", "--scenario", str(tmp_path / "run" / "run.toml"), "--quiet",
                  "--out", str(tmp_path / "sim"), "--set", "engine.kernel=messages"),
        env=environment(), capture_output=True, text=True, timeout=240,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    sim = np.load(tmp_path / "sim" / "timeseries.npz")
    for name in COMPARED:
        assert np.array_equal(series[name], sim[name]), (
            f"{name} differs by up to {np.max(np.abs(series[name] - sim[name])):.3g}")


def _world_never_waited(tmp_path, summary: dict) -> None:
    assert summary["network"]["late"] == 0
    assert "no command from agents" not in (tmp_path / "run" / "world.log").read_text()


def test_lockstep_with_loss_waits_for_nothing_and_equals_the_engine(tmp_path):
    """20 % loss on every consensus edge in lockstep, ratio consensus: nobody waits for a
    message that was dropped on purpose (the receiver evaluates the sender's decision),
    and the run is the engine's run with the same faults."""
    summary, series = _demo(tmp_path, "--duration", "20", "--clock", "lockstep",
                            "--set", "faults.loss=0.2", "--set", "consensus.method=ratio")
    network = summary["network"]
    assert network["injected"]["loss"] > 0.15 * network["sent"]
    assert network["missing"] == network["injected"]["loss"]
    _world_never_waited(tmp_path, summary)
    _assert_equals_engine(tmp_path, series)

def test_loss_and_delay_ratio_consensus_still_converges(tmp_path):
    """20 % independent loss and 50 ms delay on every edge, realtime clock, loss-robust
    ratio consensus: the formation forms and the estimates stay with the centralized filter."""
    summary, _ = _demo(
        tmp_path, "--duration", "40", "--clock", "realtime", "--loss", "0.2", "--delay", "0.05",
        "--set", "consensus.method=ratio",
    )
    assert summary["final"]["center_spread"] < 0.05
    assert summary["ratios"]["coef_rmse_worst"] < 1.2
    injected = summary["network"]["injected"]
    assert injected["loss"] > 0 and injected["delay"] > 0
    assert summary["network"]["missing"] > 0  # the faults really bit


def test_flooding_under_a_delay_of_a_tick_ends_drained(tmp_path):
    """50 ms delay on every edge at speed 2 (a tick of 50 ms) with 20 % loss: every
    neighbour's messages come a tick late, so none is awaited in the rounds. The drain
    after the last step still waits out its seconds, and every agent ends holding every
    measurement (it raced through its rounds in 0.4 s before, estimate gap 0.2)."""
    summary, _ = _demo(
        tmp_path, "--duration", "10", "--clock", "realtime", "--speed", "2", "--loss", "0.2",
        "--delay", "0.05", "--set", "consensus.method=flooding",
    )
    assert summary["network"]["injected"]["delay"] > 0
    assert summary["final"]["estimate_disagreement"] < 1e-9
    assert summary["final"]["estimate_gap"] < 1e-9


def test_lost_fixes_in_lockstep_neither_stall_nor_break_the_swarm(tmp_path):
    """5 % of the world's fixes dropped, lockstep, ratio consensus. Nobody may wait for
    an agent that has no fix (the fix's no_fix says who), an agent that lost one is
    waited for again once it answers (the world once stopped waiting for it for good,
    ran free, and the formation flew apart: spread 27), and the centralized filter
    drops the same measurements, so ratio consensus still matches it."""
    summary, series = _demo(
        tmp_path, "--duration", "20", "--set", "consensus.method=ratio",
        "--set", "faults.fixes={loss = 0.05}",
    )
    network = summary["network"]
    assert network["skipped_steps"] > 0  # fixes were lost
    _world_never_waited(tmp_path, summary)  # nobody waited out a timeout for them
    _assert_equals_engine(tmp_path, series)
    assert summary["final"]["center_spread"] < 0.05
    assert np.max(series["center_spread"][len(series["t"]) // 2:]) < 0.1
    assert summary["final"]["estimate_gap"] < 0.01
    assert summary["ratios"]["coef_rmse_worst"] < 1.05


def test_half_the_messages_lost_in_bursts_completes_and_counts(tmp_path):
    summary, series = _demo(
        tmp_path, "--duration", "4",
        "--set", "faults.p_good_to_bad=0.2", "--set", "faults.p_bad_to_good=0.2",
        "--set", "faults.loss_good=0.0", "--set", "faults.loss_bad=1.0",
    )
    network = summary["network"]
    sent = network["sent"]
    assert network["injected"]["loss"] > 0.3 * sent / 1.5
    assert network["missing"] > 0
    assert np.all(np.isfinite(series["estimates"]))
    _world_never_waited(tmp_path, summary)
    _assert_equals_engine(tmp_path, series)


def test_a_partition_splits_the_ring_and_the_finite_time_average_heals_it(tmp_path):
    """The ring is cut in two halves from t = 1 s to 4 s. During the cut each half
    averages only itself and the halves' estimates drift apart; the finite-time method
    starts every step afresh from the running totals, so once the cut heals the agents
    agree exactly again (the PI consensus does not: what it integrated during the cut
    stays in its estimates, docs/method.md, section 7b)."""
    summary, series = _demo(
        tmp_path, "--duration", "8", "--set", "consensus.method=finite_time",
        "--set", "faults.partitions=[{start = 1.0, end = 4.0, split = [0, 1, 2]}]",
    )
    t = series["t"]
    estimates = series["estimates"]
    # how far apart the two halves' mean estimates are
    halves = np.sqrt(np.mean(np.abs(estimates[:, :3].mean(1) - estimates[:, 3:].mean(1)) ** 2,
                             axis=1))
    cut = (t >= 1.0) & (t <= 4.0)
    assert halves[cut].max() > 1.5 * halves[t < 1.0].max()  # they drifted apart
    assert halves[-1] < 1e-6 * halves[cut].max()  # and agree again
    disagreement = series["consensus_disagreement"]
    assert disagreement[t > 5.0].max() < 1e-6 < disagreement[(t > 3.0) & (t < 4.0)].mean()
    assert summary["network"]["injected"]["loss"] > 0
    assert np.all(np.isfinite(estimates))
    _world_never_waited(tmp_path, summary)
    _assert_equals_engine(tmp_path, series)
