"""The few lines a run prints at the end, from its ``summary.json``."""

from __future__ import annotations

from pathlib import Path

from agent.incidents import incidents_text
from agent.wire import wire_line


def _fmt(value) -> str:
    return "n/a" if value is None else f"{value:.4g}"


def _worst(values) -> float | None:
    if not values or any(v is None for v in values):
        return None
    return max(values)


def figures_text(summary: dict) -> str:
    """The headline figures: coefficients, flow where the swarm flew, formation."""
    final, ratios = summary["final"], summary["ratios"]
    rounds = summary.get("consensus_rounds")
    lines = []
    if final.get("coef_rmse") is not None:
        lines.append(
            f"  coef RMSE worst agent {_fmt(_worst(final['coef_rmse']))}, centralized "
            f"{_fmt(final['coef_rmse_centralized'])}, ratio {_fmt(ratios['coef_rmse_worst'])}"
            f" (observed subspace: ratio {_fmt(ratios.get('coef_rmse_observable_worst'))})")
    lines.append(
        f"  flow error on the swarm's last orbit, worst agent "
        f"{_fmt(_worst(final.get('flow_rmse_path')))}, centralized "
        f"{_fmt(final.get('flow_rmse_path_centralized'))}")
    lines.append(
        f"  flow error over the whole domain, worst agent {_fmt(_worst(final['flow_rmse']))} "
        f"(no-flow estimate {_fmt(final.get('flow_rmse_zero'))}), largest |fhat| "
        f"{_fmt(final.get('flow_estimate_max'))}")
    lines.append(
        f"  centre spread {_fmt(final['center_spread'])} (the common centre drifted "
        f"{_fmt(final.get('center_drift'))} radii since T/3), radius error "
        f"{_fmt(final['radius_error'])}")
    lines.append(
        f"  estimate gap {_fmt(final.get('estimate_gap'))}, "
        f"consensus {summary.get('consensus')} ({rounds} round{'' if rounds == 1 else 's'}/step)")
    if summary.get("consensus_fallback"):
        lines.append(f"  note: {summary['consensus_fallback']}")
    return "\n".join(lines)


def sim_text(summary: dict, out: Path) -> str:
    """What ``flowswarm sim`` prints at the end."""
    return (
        f"{summary['scenario']}: N={summary['agents']} T={summary['duration']:g}s "
        f"seed={summary['seed']} wall={summary['wall_time_s']:.2f}s\n"
        f"{figures_text(summary)}\n"
        f"{wire_line(summary)}"
        f"{incidents_text(summary.get('incidents', []))}"
        f"  wrote {out / 'summary.json'} and {out / 'timeseries.npz'}"
    )


def _by_reason(network: dict) -> str:
    reasons = {k: v for k, v in network.get("rejected_by_reason", {}).items() if v}
    if not reasons:
        return ""
    return " (" + ", ".join(f"{k} {v}" for k, v in sorted(reasons.items())) + ")"


def distributed_text(summary: dict, out: Path) -> str:
    """What ``flowswarm demo`` prints at the end."""
    network = summary.get("network", {})
    return (
        f"{summary['scenario']} ({summary['mode']}, {summary.get('clock')}): "
        f"N={summary['agents']} T={summary['duration']:g}s\n"
        f"{figures_text(summary)}\n"
        f"  network: sent {network.get('sent')}, received {network.get('received')}, "
        f"late {network.get('late')}, missing {network.get('missing')}, "
        f"rejected {network.get('rejected')}{_by_reason(network)}, "
        f"dropped {network.get('dropped')}\n"
        f"{wire_line(summary)}"
        f"{incidents_text(summary.get('incidents', []))}"
        f"{behind_line(summary)}"
        f"  run directory {out} (summary.json, timeseries.npz, run.toml, one log per process)"
    )


def behind_line(summary: dict) -> str:
    """A line saying how far realtime agents fell behind, or nothing if they kept up."""
    network = summary.get("network", {})
    skipped, done = network.get("skipped_step_fraction"), network.get("rounds_done_per_step")
    if not network.get("skipped_steps") and not network.get("rounds_cut"):
        return ""
    line = (f"  behind: the agents skipped {100 * skipped:.1f} % of the steps (their fixes "
            f"folded in) and ran {done:.1f} of {summary.get('consensus_rounds')} consensus "
            "rounds per step on average")
    age = network.get("command_age_steps")
    if age and age["p90"] > 1:
        line += (f"; their commands reached the world a median {age['median']} and at most "
                 f"{age['max']} steps after the fix they answer (90 % within {age['p90']}; "
                 "each agent steered from where its vehicle would be by then)")
    held = network.get("estimate_held")
    if held:
        line += f"; {held} agent-steps kept their previous estimate"
    inexact = network.get("inexact_average_steps")
    if inexact:
        line += (f"; {inexact} agent-steps had a neighbour's value missing, so their "
                 "finite-time average was not exact")
    if skipped > 0.05 or done < 0.5 * (summary.get("consensus_rounds") or 1):
        line += "; this machine does not keep up with this speed: lower --speed"
        if summary.get("consensus") == "pi":
            line += (" (or use --set consensus.method=finite_time, which needs far fewer "
                     "rounds)")
    return line + "\n"
