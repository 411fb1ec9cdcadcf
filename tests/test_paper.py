"""The note's result, reproduced: the presets' estimates converge and the formation holds,
and the finite-time consensus gives every agent the centralized estimate.

Full-length runs of the in-process engine (fig2 about 1 s each, fig3 about 5 s). What
these check is what `docs/method.md`, section 9, claims of the presets, and the
counterfactuals show that each check would catch the change it guards against.
"""

from __future__ import annotations

import numpy as np
import pytest

from agent.spec import load_spec
from simworld.engine import run

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def fig2_runs():
    return [run(load_spec("fig2", seed=seed)) for seed in range(5)]


def test_fig2_coefficient_errors_converge_towards_zero_on_every_seed(fig2_runs):
    final = [r.summary["final"]["coef_rmse_centralized"] for r in fig2_runs]
    assert np.median(final) <= 0.02 and max(final) <= 0.05
    for result in fig2_runs:
        series = result.series["coef_rmse_centralized"]
        assert series[-1] <= 0.25 * series[0]  # from the zero estimate's error to a quarter


def test_fig2_agents_match_the_centralized_filter_and_hold_the_formation(fig2_runs):
    ratios = [r.summary["ratios"]["coef_rmse_worst"] for r in fig2_runs]
    assert np.median(ratios) <= 1.05 and max(ratios) <= 1.2
    assert all(r.summary["final"]["center_spread"] <= 0.05 for r in fig2_runs)
    assert all(r.summary["solve_failures"] == 0 for r in fig2_runs)


def test_fig3_beats_estimating_no_flow_and_stays_bounded():
    summary = run(load_spec("fig3")).summary
    final = summary["final"]
    assert max(final["flow_rmse"]) < final["flow_rmse_zero"]
    assert final["flow_estimate_max"] <= 1.0
    assert max(final["flow_rmse_path"]) <= 0.05
    assert summary["solve_failures"] == 0


def test_a_flat_prior_lets_what_the_swarm_does_not_see_run_wild():
    """The old prior (information 1e-3, sd 31.6): on fig3 the estimate far from the swarm
    exceeds the vehicles' speed, which the preset's prior sized to the flow prevents."""
    final = run(load_spec("fig3", ["estimator.prior_sd=31.6"], duration=60)).summary["final"]
    assert final["flow_estimate_max"] > 1.0 or max(final["flow_rmse"]) > final["flow_rmse_zero"]


def test_a_start_in_a_disc_leaves_coefficients_unobserved():
    """Started in a disc of radius 1, the swarm only ever sees one circle: the centralized
    coefficient error does not fall to a quarter (on seed 0 it rises), so the preset's
    spread start is what makes fig2 converge."""
    series = run(load_spec("fig2", ["world.start=disc", "world.start_spread=1.0"])).series
    coefficient_error = series["coef_rmse_centralized"]
    assert coefficient_error[-1] > 0.25 * coefficient_error[0]


def test_finite_time_gives_every_agent_the_centralized_estimate_on_fig2(fig2_runs):
    spec = load_spec("fig2", ["consensus.method=finite_time"])
    assert spec.rounds == 4
    summary = run(spec).summary
    assert summary["consensus_rounds"] == 4
    assert summary["final"]["estimate_gap"] <= 1e-6
    assert summary["final"]["consensus_disagreement"] <= 1e-9


@pytest.mark.parametrize("overrides", [
    ["run.agents=7"],
    ["run.agents=16"],
    ["topology.kind=random_balanced", "topology.degree=3", "topology.seed=4",
     "formation.law=consensus"],
    ["topology.kind=directed_ring", "topology.hops=2", "formation.law=consensus",
     "run.agents=9"],
    ["topology.kind=complete", "formation.law=all_to_all", "run.agents=5"],
])
def test_finite_time_is_exact_on_other_sizes_and_balanced_digraphs(overrides):
    spec = load_spec("fig2", ["consensus.method=finite_time", "engine.kernel=messages",
                              *overrides], duration=30.0)
    summary = run(spec).summary
    assert summary["final"]["estimate_gap"] <= 1e-6, spec.graph.name
    assert summary["final"]["consensus_disagreement"] <= 1e-9


@pytest.mark.parametrize("faults", [["faults.loss=0.1"], ["faults.reorder=0.2"],
                                    ["faults.partitions=[{start = 1.0, end = 2.0}]"]])
def test_finite_time_under_message_loss_falls_back_to_ratio_consensus_and_says_so(faults):
    """A finite-time average is exact only when every message arrives; with a fault plan
    that loses messages the run is the ratio consensus' run, and its summary says why."""
    summary = run(load_spec("fig2", ["consensus.method=finite_time", *faults],
                            duration=5.0)).summary
    ratio = run(load_spec("fig2", ["consensus.method=ratio", *faults], duration=5.0)).summary
    assert summary["consensus"] == "ratio (finite_time fell back)"
    assert summary["consensus_rounds"] == 10
    assert "falls back to ratio consensus" in summary["consensus_fallback"]
    assert summary["final"] == ratio["final"]
    clean = run(load_spec("fig2", ["consensus.method=finite_time", "faults.duplicate=0.2"],
                          duration=2.0)).summary
    assert clean["consensus_fallback"] is None and clean["consensus_rounds"] == 4
