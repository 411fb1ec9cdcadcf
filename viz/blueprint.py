"""The Rerun dashboard of a swarm run, as a blueprint in code.

Left: the swarm over the true (grey) and estimated (gold) flow. Right: the
focus agent's percent flow-error map above tabs of time series (coefficient
and flow RMSE beside the centralized filter, formation, consensus, network).
"""

from __future__ import annotations

import rerun.blueprint as rrb

from viz import entities as e


def dashboard(
    width: float = 10.0, height: float = 10.0, focus_agent: int = 5, in_span: bool = True
) -> rrb.Blueprint:
    """The one-screen dashboard.

    Parameters
    ----------
    width, height : float
        The domain, for the visual bounds of the swarm view.
    focus_agent : int
        Named in the titles of the focus agent's views.
    in_span : bool
        Whether the true flow is in the span of the basis (coefficient errors exist).
    """
    margin = 0.03 * max(width, height)
    swarm = rrb.Spatial2DView(
        name="Swarm and flow (grey: true, gold: agent "
        f"{focus_agent}, dark gold: swarm mean)",
        origin="/",
        contents=["+ /swarm/**", f"+ /{e.TRUE_FLOW}", "+ /flow/estimate/**"],
        visual_bounds=rrb.VisualBounds2D(
            x_range=[-margin, width + margin], y_range=[-margin, height + margin]
        ),
        background=(255, 255, 255),
    )
    error_map = rrb.Spatial2DView(
        name=f"Percent flow error, agent {focus_agent} (0-{e.ERROR_SCALE:.0f} %, north up)",
        origin="/flow/error",
    )
    estimation = [
        rrb.TimeSeriesView(name="Flow RMSE", origin=f"/{e.FLOW_RMSE}"),
        rrb.TimeSeriesView(name="Estimate gap", origin="/metrics/estimate_gap"),
    ]
    if in_span:
        estimation.insert(0, rrb.TimeSeriesView(name="Coefficient RMSE", origin=f"/{e.COEF_RMSE}"))
    series = rrb.Tabs(
        *estimation,
        rrb.TimeSeriesView(name="Consensus disagreement",
                           origin="/metrics/consensus_disagreement"),
        rrb.TimeSeriesView(name="Network (agents' counters)", origin="/network"),
        rrb.TextLogView(name="Events", origin="/log"),
    )
    formation = rrb.TimeSeriesView(
        name="Centre spread, radius error",
        origin="/metrics",
        contents=["+ /metrics/center_spread", "+ /metrics/radius_error"],
    )
    return rrb.Blueprint(
        rrb.Horizontal(
            swarm,
            rrb.Vertical(error_map, series, formation, row_shares=[4, 4, 2]),
            column_shares=[3, 2],
        ),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="collapsed", timeline="sim_time"),
    )


def for_run(spec, flow, focus_agent: int) -> rrb.Blueprint:
    """:func:`dashboard` for a run description and its true flow."""
    return dashboard(float(spec.domain.width), float(spec.domain.height), focus_agent,
                     bool(flow.in_span))
