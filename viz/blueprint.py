"""The Rerun dashboard of a swarm run, as a blueprint in code.

Left: the whole domain, the swarm over the true (grey) and estimated (gold)
flow, above a tab group of formation, consensus, network and events. Right,
top: a view that follows the formation (its origin is the ``swarm/follow``
transform, the mean circle centre) beside the focus agent's percent
flow-error map with its colour bar and the agents' trails. Below them two tab
groups of error series on log10 axes, each with a short legend (worst and
median agent, the focus agent, the centralized filter) and a per-agent tab
with the legend off (hover a line for its agent).
"""

from __future__ import annotations

import rerun.blueprint as rrb

from viz import entities as e

#: Half-width of the follow view, in formation radii.
FOLLOW_RADII = 2.6


def _whole_run() -> rrb.TimeAxis:
    """A time axis from the start of the run to the time cursor (the whole run so far)."""
    return rrb.TimeAxis(view_range=rrb.TimeRange(start=rrb.TimeRangeBoundary.infinite(),
                                                 end=rrb.TimeRangeBoundary.cursor_relative()))


def _series(name: str, origin: str, legend: bool = True, contents=None,
            corner: str = "RightTop") -> rrb.TimeSeriesView:
    return rrb.TimeSeriesView(
        name=name, origin=f"/{origin}", contents=contents or "$origin/**",
        plot_legend=rrb.PlotLegend(corner=corner, visible=legend), axis_x=_whole_run(),
    )


def dashboard(
    width: float = 10.0, height: float = 10.0, focus_agent: int = 5, in_span: bool = True,
    radius: float = 1.0, arrow_clip: float = 0.9,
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
    radius : float
        The formation radius ``1/|omega0|``, for the bounds of the follow view.
    arrow_clip : float
        The longest estimated-flow arrow (``estimator.clip``), named in the titles.
    """
    margin = 0.03 * max(width, height)
    flows = ["+ /swarm/**", f"- /{e.FOLLOW}", f"+ /{e.TRUE_FLOW}", f"+ /{e.ESTIMATE_FOCUS}"]
    swarm = rrb.Spatial2DView(
        name=f"Domain: true flow grey, agent {focus_agent}'s estimate gold "
        f"(estimate arrows clipped at length {arrow_clip:g})",
        origin="/",
        contents=flows,
        visual_bounds=rrb.VisualBounds2D(
            x_range=[-margin, width + margin], y_range=[-margin, height + margin]
        ),
        background=(255, 255, 255),
    )
    half = FOLLOW_RADII * radius
    follow = rrb.Spatial2DView(
        name=f"Following the formation (±{half:g}; estimates clipped at {arrow_clip:g})",
        origin=f"/{e.FOLLOW}",
        contents=flows,
        visual_bounds=rrb.VisualBounds2D(x_range=[-half, half], y_range=[-half, half]),
        background=(255, 255, 255),
    )
    error_map = rrb.Spatial2DView(
        name=f"Agent {focus_agent}'s percent flow error (log colour scale)",
        origin="/",
        contents=["+ /flow/error/**", f"+ /{e.TRAILS}", f"+ /{e.DOMAIN}"],
        visual_bounds=rrb.VisualBounds2D(x_range=[-margin, width + margin],
                                         y_range=[-margin, height + 1.6]),
        background=(255, 255, 255),
    )
    coefficient = [
        _series("Coefficient RMSE, log10", e.LOG_COEF_RMSE),
        _series("Coefficient RMSE per agent, log10 (hover for the agent)",
                e.PER_AGENT_LOG_COEF_RMSE, legend=False),
        _series("Estimate gap, log10", e.LOG_ESTIMATE_GAP, legend=False),
    ] if in_span else []
    path = [
        _series("Flow error on the last orbit's path, log10", e.LOG_FLOW_RMSE_PATH),
        _series("Path flow error per agent, log10 (hover for the agent)",
                e.PER_AGENT_LOG_FLOW_RMSE_PATH, legend=False),
        _series("Flow RMSE over the domain vs the no-flow estimate, log10", e.LOG_FLOW_RMSE),
    ]
    if in_span:
        left, right = rrb.Tabs(*coefficient), rrb.Tabs(*path)
    else:
        left, right = rrb.Tabs(path[0], path[1]), rrb.Tabs(path[2])
    others = rrb.Tabs(
        _series("Centre spread, radius error", "metrics",
                contents=["+ /metrics/center_spread", "+ /metrics/radius_error"]),
        _series("Consensus disagreement", "metrics/consensus_disagreement", legend=False),
        _series("Network totals", e.NETWORK_TOTAL, corner="LeftTop"),
        _series("Wire: edge bytes per agent-step", e.NETWORK_WIRE, legend=False),
        _series("Late, missing, rejected, dropped per agent (hover for the agent)", "network",
                legend=False, contents=[f"+ /network/{name}" for name in
                                        ("late", "missing", "rejected", "dropped")]),
        rrb.TextLogView(name="Events", origin="/log"),
    )
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(swarm, others, row_shares=[7, 3]),
            rrb.Vertical(
                rrb.Horizontal(follow, error_map),
                rrb.Horizontal(left, right),
                row_shares=[1, 1],
            ),
            column_shares=[4, 5],
        ),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="collapsed", timeline="sim_time"),
    )


def for_run(spec, flow, focus_agent: int) -> rrb.Blueprint:
    """:func:`dashboard` for a run description and its true flow."""
    return dashboard(float(spec.domain.width), float(spec.domain.height), focus_agent,
                     bool(flow.in_span), 1.0 / abs(float(spec.omega0)),
                     float(spec.estimator.clip))
