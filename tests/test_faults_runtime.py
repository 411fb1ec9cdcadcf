"""Faults on real processes over real Zenoh: loss with delay, bursty loss, a partition."""

from __future__ import annotations

import json
import subprocess

import numpy as np

from tests.helpers import environment, flowswarm


def _demo(tmp_path, *args: str, timeout: float = 240) -> tuple[dict, dict]:
    out = tmp_path / "run"
    result = subprocess.run(
        flowswarm("demo", "--rerun", "off", "--quiet", "--agents", "6", "--out", str(out),
                  *args),
        env=environment(), capture_output=True, text=True, timeout=timeout,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    return summary, dict(np.load(out / "timeseries.npz"))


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
    assert network["late"] == 0  # and nobody waited out a timeout for them
    assert summary["final"]["center_spread"] < 0.05
    assert np.max(series["center_spread"][len(series["t"]) // 2:]) < 0.1
    assert summary["final"]["estimate_gap"] < 0.01
    assert summary["ratios"]["coef_rmse_worst"] < 1.05


def test_half_the_messages_lost_in_bursts_completes_and_counts(tmp_path):
    summary, series = _demo(
        tmp_path, "--duration", "4", "--set", "runtime.round_timeout=0.02",
        "--set", "faults.p_good_to_bad=0.2", "--set", "faults.p_bad_to_good=0.2",
        "--set", "faults.loss_good=0.0", "--set", "faults.loss_bad=1.0",
    )
    network = summary["network"]
    sent = network["sent"]
    assert network["injected"]["loss"] > 0.3 * sent / 1.5
    assert network["missing"] > 0
    assert np.all(np.isfinite(series["estimates"]))


def test_a_partition_splits_the_ring_and_heals(tmp_path):
    summary, series = _demo(
        tmp_path, "--duration", "8", "--set", "runtime.round_timeout=0.05",
        "--set", "faults.partitions=[{start = 1.0, end = 4.0, split = [0, 1, 2]}]",
    )
    t = series["t"]
    estimates = series["estimates"]
    # how far apart the two halves' mean estimates are
    halves = np.sqrt(np.mean(np.abs(estimates[:, :3].mean(1) - estimates[:, 3:].mean(1)) ** 2,
                             axis=1))
    cut = (t >= 1.0) & (t <= 4.0)
    assert halves[cut].max() > 3 * halves[t <= 1.0].max()  # they drifted apart
    assert halves[-1] < 0.25 * halves[cut].max()  # and came back together
    disagreement = series["consensus_disagreement"]
    assert disagreement[t > 5.0].mean() < 0.5 * disagreement[(t > 3.0) & (t < 4.0)].mean()
    assert summary["network"]["injected"]["loss"] > 0
    assert np.all(np.isfinite(estimates))
