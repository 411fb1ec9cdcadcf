"""The ``viz`` and ``report`` subcommands, and Rerun logging of in-process runs.

For ``simworld/cli.py``::

    from viz.cli import add_subcommands
    add_subcommands(commands)          # commands = parser.add_subparsers(...)

registers ``flowswarm viz`` and ``flowswarm report``; each sets
``handler=`` to a function of the parsed args that returns an exit status.

For ``flowswarm sim --rerun MODE [TARGET]``::

    from viz.cli import add_rerun_option, engine_recording
    add_rerun_option(sim)              # adds --rerun (default: none)
    ...
    with engine_recording(scenario, args.rerun, out) as observer:
        result = run(scenario, progress=progress, observer=observer)

``observer`` is ``None`` when ``--rerun`` was not given or is ``off``; with
``--rerun serve`` the block keeps serving after the run until Ctrl-C
(``hold_serve=False`` to return at once).
:func:`engine_observer` is the primitive: an observer for
:func:`simworld.engine.run` that logs the same entities as the live viewer.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from viz.sinks import MODES


def add_rerun_option(parser: argparse.ArgumentParser, help_default: str = "none") -> None:
    """``--rerun MODE [TARGET]`` (see :mod:`viz.sinks` for the modes)."""
    parser.add_argument(
        "--rerun", nargs="+", metavar=("MODE", "TARGET"),
        help=f"stream to Rerun: {' | '.join(MODES)}; 'save FILE.rrd', 'serve [GRPC[:WEB]]' "
        "(a web viewer on 127.0.0.1, ports 0 = free), 'connect URL', 'spawn' "
        f"(native viewer), 'off' (default: {help_default})",
    )


def engine_observer(logger, steps: int | None = None):
    """An observer for :func:`simworld.engine.run` that logs every recorded step.

    Parameters
    ----------
    logger : viz.entities.SwarmLogger
    steps : int, optional
        The run's last step (default: from the logger's scenario); the last
        frame refreshes the flow maps and flushes.

    Returns
    -------
    callable
        ``observer(step, t, truth, agents, centralized_estimate, latest)``.
    """
    from viz.entities import Frame

    last = logger.scenario.config.steps if steps is None else steps

    def observe(step, t, truth, agents, centralized_estimate, latest) -> None:
        final = step >= last
        logger.log(Frame(
            step=step, t=t, positions=truth.position, headings=truth.heading,
            estimates=agents.estimate, centralized=centralized_estimate,
            agent_centres=agents.centre, metrics=latest, final=final,
        ))
        if final:
            logger.flush()

    return observe


@contextmanager
def engine_recording(
    scenario,
    rerun: list[str] | None,
    run_dir: Path,
    focus_agent: int | None = None,
    hold_serve: bool = True,
) -> Iterator:
    """Open the ``--rerun`` sink for an in-process run and yield its observer.

    Yields ``None`` (log nothing) when ``rerun`` is empty or ``off``; the sink
    is closed (file footer written, server stopped) on exit. With ``serve``
    and ``hold_serve``, a run that ended normally keeps serving until Ctrl-C,
    since an in-process run is over long before anyone opens the page.
    """
    from simworld.engine import focus_agent as default_focus
    from viz.blueprint import for_scenario
    from viz.entities import SwarmLogger
    from viz.sinks import open_recording, parse_mode

    if not rerun:
        yield None
        return
    mode, target = parse_mode(rerun)
    if mode == "off":
        yield None
        return
    focus = default_focus(scenario.params.agents) if focus_agent is None else focus_agent
    sink = open_recording(
        mode, target, "flowswarm", f"{scenario.config['run']['scenario']}-sim",
        blueprint=for_scenario(scenario, focus),
    )
    try:
        yield engine_observer(SwarmLogger(sink.recording, scenario, focus))
        if mode == "serve" and hold_serve:
            _hold(sink)
    finally:
        sink.close()


def _hold(sink) -> None:
    import sys
    import time

    print(f"run finished; still serving {sink.viewer_url} -- Ctrl-C to stop", file=sys.stderr,
          flush=True)
    try:
        while sink.process is not None and sink.process.poll() is None:
            time.sleep(0.5)
    except KeyboardInterrupt:
        pass


def add_subcommands(commands) -> None:
    """Register ``viz`` and ``report`` on an ``argparse`` subparsers object."""
    from agent.transport import add_endpoint_options

    viz = commands.add_parser(
        "viz", help="follow a distributed run over Zenoh and stream it to Rerun",
        description="A Zenoh peer that only subscribes (truth, fixes, agent states, "
        "control) and logs the swarm to Rerun until the world says stop.",
    )
    viz.add_argument("--scenario", default="fig2",
                     help="preset (fig2, fig3) or the run's TOML file (default: fig2)")
    viz.add_argument("--agents", type=int, help="number of agents N")
    viz.add_argument("--duration", type=float, help="simulated seconds")
    viz.add_argument("--seed", type=int, help="run seed")
    viz.add_argument("--set", dest="overrides", action="append", default=[],
                     metavar="SECTION.KEY=VALUE", help="override a run-file value (repeatable)")
    viz.add_argument("--run-id", help="runtime.run_id (the key prefix is flowswarm/<run-id>)")
    add_rerun_option(viz, "spawn with a display, else save DIR/recording.rrd")
    viz.add_argument("--out", type=Path, default=Path("."),
                     help="directory of the default recording.rrd (default: .)")
    viz.add_argument("--focus-agent", type=int, help="agent whose estimate is shown (default 5)")
    viz.add_argument("--max-fps", type=float, default=10.0,
                     help="most frames logged per second of wall time (default 10)")
    viz.add_argument("--no-centralized", dest="centralized", action="store_false",
                     help="do not subscribe to the fixes (no centralized-filter metrics)")
    add_endpoint_options(viz)
    viz.set_defaults(handler=_cmd_viz)

    report = commands.add_parser(
        "report", help="PNG figures (the note's Figs. 2 and 3) from a run directory"
    )
    report.add_argument("run_dir", type=Path, metavar="RUN_DIR",
                        help="a directory written by flowswarm sim / world")
    report.add_argument("--out", type=Path, help="where to write the PNGs (default: RUN_DIR)")
    report.add_argument("--focus-agent", type=int,
                        help="agent of Fig. 2b (default: the run's focus agent)")
    report.set_defaults(handler=_cmd_report)


def _cmd_viz(args: argparse.Namespace) -> int:
    from agent.errors import ConfigError
    from agent.node import setup_logging
    from agent.runconfig import load
    from agent.transport import endpoints_from_args, for_run
    from simworld.engine import focus_agent
    from viz.node import run_viz
    from viz.sinks import default_mode, parse_mode

    setup_logging(None)
    overrides = list(args.overrides)
    if args.run_id is not None:
        overrides.append(f"runtime.run_id={json.dumps(args.run_id)}")
    config = load(args.scenario, overrides, agents=args.agents, duration=args.duration,
                  seed=args.seed)
    endpoints = for_run(endpoints_from_args(args), config)
    mode, target = parse_mode(args.rerun) if args.rerun else default_mode(args.out)
    focus = focus_agent(config.agents) if args.focus_agent is None else args.focus_agent
    if not 0 <= focus < config.agents:
        raise ConfigError(f"--focus-agent must be in [0, {config.agents - 1}], got {focus}")
    if not args.max_fps > 0:
        raise ConfigError("--max-fps must be > 0")
    return run_viz(config, endpoints, mode, target, focus, max_fps=args.max_fps,
                   centralized=args.centralized)


def _cmd_report(args: argparse.Namespace) -> int:
    import sys

    from viz.report import ReportDependencyError, make_report

    try:
        written = make_report(args.run_dir, args.out, focus_agent=args.focus_agent)
    except ReportDependencyError as error:
        print(f"flowswarm report: error: {error}", file=sys.stderr)
        return 2
    for path in written:
        print(f"wrote {path}")
    return 0
