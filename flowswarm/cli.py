"""The ``flowswarm`` command: one argparse tree for every process.

=====================  ================================================================
``flowswarm sim``      the whole swarm in this process; writes a run directory
``flowswarm demo``     world + N agents (+ a viewer) as separate processes on this machine
``flowswarm world``    the world peer of a distributed run
``flowswarm agent``    one agent peer (also ``python -m agent``)
``flowswarm agents``   several agent peers of this host, supervised
``flowswarm viz``      a viewer peer: a running swarm to Rerun
``flowswarm router``   a Zenoh router, for client-mode fleets
``flowswarm report``   PNG figures of a run directory (or of a sweep)
``flowswarm sweep``    Monte-Carlo sweeps over seeds and grids, locally or on Dask
``flowswarm keys``     every run-file key with its default and meaning
``flowswarm credentials``  a certificate and Zenoh configuration per role, for roles on
``flowswarm bench``    speed and memory figures
=====================  ================================================================

Every process takes the same run options (:func:`agent.cli.add_run_options`).
Invalid input of any kind exits with status 2 and a one-line reason.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path

from agent import __version__
from agent.cli import (
    add_agent_arguments,
    add_log_options,
    add_run_options,
    log_arguments,
    run_agent_command,
    setup_logging,
    spec_from_args,
)
from agent.keys import default_prefix
from agent.roles import VIEWER, WORLD, make_credentials
from agent.router import run_router
from agent.spec import RunSpec, dump, schema_markdown, schema_table
from agent.transport import add_endpoint_options, endpoints_from_args, for_run
from flowswarm.bench import TARGETS, run_bench
from flowswarm.sweep import add_sweep_parser
from simworld.changing import CHANGE_KEYS
from simworld.engine import run
from simworld.launcher import Viewer, run_agents, run_demo
from simworld.outputs import write_summary, write_timeseries
from simworld.processes import check_listen, parse_ids
from simworld.progress import ProgressLine
from simworld.rundir import prepare_run_dir, write_atomically
from simworld.summary_text import sim_text
from simworld.truth import build_flow
from simworld.world import run_world
from viz.modes import MODES, default_mode, parse_mode, viewer_url

EXIT_USAGE = 2


def _add_rerun_option(parser: argparse.ArgumentParser, default: str) -> None:
    parser.add_argument(
        "--rerun", nargs="+", metavar=("MODE", "TARGET"),
        help=f"stream to Rerun: {' | '.join(MODES)}; 'save FILE.rrd', 'serve [GRPC[:WEB]]' "
        "(a web viewer on 127.0.0.1, ports 0 = free), 'connect URL', 'spawn' (native "
        f"viewer), 'off' (default: {default})",
    )


def _add_clock_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--clock", choices=["lockstep", "realtime"], help="runtime.clock")
    parser.add_argument("--speed", type=float, help="runtime.speed (realtime)")
    parser.add_argument("--rate", type=float, help="runtime.rate, steps per second at speed 1")


def _clock_overrides(args: argparse.Namespace) -> list[str]:
    pairs = (("clock", "runtime.clock"), ("speed", "runtime.speed"), ("rate", "runtime.rate"),
             ("run_id", "runtime.run_id"), ("loss", "faults.loss"), ("delay", "faults.delay"))
    return [f"{key}={json.dumps(getattr(args, name))}" for name, key in pairs
            if getattr(args, name, None) is not None]


def build_parser() -> argparse.ArgumentParser:
    """The whole command tree."""
    parser = argparse.ArgumentParser(
        prog="flowswarm",
        description="Distributed flowfield estimation and circular-formation control "
        "(Peterson & Paley) for a swarm of vehicles.")
    parser.add_argument("--version", action="version", version=f"flowswarm {__version__}")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for add in (_add_sim, _add_demo, _add_world, _add_agent, _add_agents, _add_viz, _add_router,
                _add_report, _add_keys, _add_credentials, add_sweep_parser, _add_bench):
        add(commands)
    return parser


def _add_sim(commands) -> None:
    sim = commands.add_parser("sim", help="run the whole swarm in this process")
    add_run_options(sim)
    sim.add_argument("--out", type=Path, help="run directory to write (default: "
                     "runs/<the run's scenario>, e.g. runs/fig2)")
    sim.add_argument("--quiet", action="store_true", help="no progress display")
    _add_rerun_option(sim, "off")
    sim.set_defaults(handler=_cmd_sim)


def _add_demo(commands) -> None:
    demo = commands.add_parser("demo", help="world + N agents as separate processes here")
    add_run_options(demo)
    demo.add_argument("--out", type=Path, default=Path("runs/demo"), help="run directory")
    _add_clock_options(demo)
    demo.add_argument("--listen", metavar="ENDPOINT",
                      help="endpoint the world listens on, for outside peers (default: a free "
                      "port on 127.0.0.1); the agents listen on the same host")
    demo.add_argument("--loss", type=float, metavar="P",
                      help="shortcut for --set faults.loss=P (each consensus message lost "
                      "with probability P)")
    demo.add_argument("--delay", type=float, metavar="SECONDS",
                      help="shortcut for --set faults.delay=SECONDS (realtime only)")
    _add_rerun_option(demo, "spawn where a display exists, else save OUT/recording.rrd")
    demo.add_argument("--quiet", action="store_true", help="no progress display")
    add_log_options(demo, file=False)
    demo.set_defaults(handler=_cmd_demo)


def _add_world(commands) -> None:
    world = commands.add_parser("world", help="the world peer of a distributed run")
    add_run_options(world)
    world.add_argument("--out", type=Path, required=True, help="run directory to write")
    _add_clock_options(world)
    world.add_argument("--run-id", help="runtime.run_id (the key prefix is flowswarm/<run-id>)")
    world.add_argument("--quiet", action="store_true", help="no progress display")
    world.add_argument("--wait-for-viewer", type=float, default=0.0, metavar="SECONDS",
                       help="once the agents are up, wait up to SECONDS for a viewer peer "
                       "(flowswarm viz) before the first step")
    add_endpoint_options(world)
    add_log_options(world)
    world.set_defaults(handler=_cmd_world)


def _add_agent(commands) -> None:
    agent = commands.add_parser("agent", help="one agent peer (same as python -m agent)")
    add_agent_arguments(agent)
    agent.set_defaults(handler=run_agent_command)


def _add_agents(commands) -> None:
    agents = commands.add_parser("agents", help="several agent peers of this host, supervised")
    agents.add_argument("--ids", required=True, help="agent indices, e.g. 0-5 or 0,2,4")
    add_run_options(agents)
    agents.add_argument("--run-id", help="runtime.run_id")
    agents.add_argument("--run-from-world", action="store_true",
                        help="every agent takes the run description from the world")
    agents.add_argument("--credentials", type=Path, metavar="DIR",
                        help="for a run with [auth] roles = true: agent k takes "
                        "DIR/agent-<k>.json5 as its Zenoh configuration (made by flowswarm "
                        "credentials); the run itself must say roles = true")
    agents.add_argument("--log-dir", type=Path, default=Path("agent-logs"),
                        help="one log per agent here (default: agent-logs)")
    add_log_options(agents, file=False)
    add_endpoint_options(agents)
    agents.set_defaults(handler=_cmd_agents)


def _add_viz(commands) -> None:
    viz = commands.add_parser("viz", help="follow a distributed run and stream it to Rerun",
                              description="A Zenoh peer that only subscribes (truth, agent "
                              "states, control) and logs the swarm to Rerun until the world "
                              "says stop.")
    add_run_options(viz)
    viz.add_argument("--run-id", help="runtime.run_id (the key prefix is flowswarm/<run-id>)")
    _add_rerun_option(viz, "spawn with a display, else save OUT/recording.rrd")
    viz.add_argument("--out", type=Path, default=Path("."),
                     help="directory of the default recording.rrd (default: .)")
    viz.add_argument("--focus-agent", type=int, help="agent whose estimate is shown (default 5)")
    viz.add_argument("--max-fps", type=float, default=30.0,
                     help="most frames logged per second of wall time, on average (default "
                     "30; a lockstep run can publish its truth faster than real time)")
    add_endpoint_options(viz)
    add_log_options(viz)
    viz.set_defaults(handler=_cmd_viz)


def _add_router(commands) -> None:
    router = commands.add_parser("router", help="a Zenoh router for client-mode processes")
    add_endpoint_options(router)
    add_log_options(router)
    router.set_defaults(handler=_cmd_router)


def _add_report(commands) -> None:
    report = commands.add_parser("report", help="PNG figures of a run or sweep directory")
    report.add_argument("run_dirs", type=Path, nargs="+", metavar="RUN_DIR",
                        help="a directory written by flowswarm sim / world / sweep; several "
                        "run directories (one scenario, N and seed, different "
                        "consensus.method): fig_methods.png comparing them, into --out")
    report.add_argument("--out", type=Path, help="where to write the PNGs (default: RUN_DIR; "
                        "required with several)")
    report.add_argument("--focus-agent", type=int,
                        help="agent of Fig. 2b (default: the run's focus agent)")
    report.set_defaults(handler=_cmd_report)


def _add_keys(commands) -> None:
    keys = commands.add_parser("keys", help="every run-file key with its default and meaning")
    keys.add_argument("--markdown", action="store_true",
                      help="as the table of docs/configuration.md")
    keys.set_defaults(handler=_cmd_keys)


def _add_credentials(commands) -> None:
    credentials = commands.add_parser(
        "credentials", help="a CA, and a certificate and Zenoh configuration per role",
        description="Make the files of a run with [auth] roles = true: a fresh CA, per role "
        "(world, agent-<k>, viewer, launcher) a private key, a certificate whose common name "
        "is the role and a Zenoh configuration with mutual TLS and the run's access control, "
        "and per agent an Ed25519 key that signs its flooding items. OUT/README.txt says "
        "which files go to which host.")
    credentials.add_argument("--agents", type=int, required=True, help="how many agents")
    credentials.add_argument("--out", type=Path, required=True, help="folder to write")
    credentials.add_argument("--run-id", help="scope the access control to flowswarm/<run-id> "
                             "(default: any run id)")
    credentials.add_argument("--router", action="store_true",
                             help="client mode: a router role too (flowswarm router "
                             "--zenoh-config OUT/router.json5), every other role a client")
    credentials.set_defaults(handler=_cmd_credentials)


def _add_bench(commands) -> None:
    bench = commands.add_parser("bench", help="print speed and memory figures")
    bench.add_argument("target", choices=list(TARGETS),
                       help="what to measure")
    bench.add_argument("--repeat", type=int, default=3,
                       help="timed runs per case; the best is shown")
    bench.add_argument("--quick", action="store_true",
                       help="short runs (a smoke test of the benchmark)")
    bench.set_defaults(handler=_cmd_bench)


# -- handlers ---------------------------------------------------------------------------


def _cmd_sim(args: argparse.Namespace) -> int:
    spec = spec_from_args(args)
    rerun = parse_mode(args.rerun) if args.rerun else ("off", None)
    out: Path = args.out or Path("runs") / spec.scenario
    build_flow(spec)  # a flow that cannot be flown is refused before OUT is touched
    note = prepare_run_dir(out, spec.runtime.run_id)
    if note:
        print(f"flowswarm sim: {note}", file=sys.stderr)
    write_atomically(out / "run.toml", dump(spec))
    progress = None
    if not args.quiet:
        line = ProgressLine(f"sim {spec.scenario}")

        def progress(step: int, steps: int, latest: dict) -> None:
            path = latest["flow_rmse_path"]
            line(step, steps, {
                "spread": latest["center_spread"],
                "coef_rmse": _worst(latest["coef_rmse"]),
                "central": latest["coef_rmse_centralized"],
                "path_flow_err": _worst(path),
            })

    if rerun[0] == "off":
        result = run(spec, progress=progress)
    else:
        # the Rerun SDK takes a second to import: only when a recording is asked for
        from viz.engine_view import engine_recording

        with engine_recording(spec, args.rerun, out) as observer:
            result = run(spec, progress=progress, observer=observer)
    write_summary(out, result.summary)
    write_timeseries(out, result.series)
    print(sim_text(result.summary, out))
    return 0


def _worst(values) -> float | None:
    return None if values is None else float(max(values))


def _runtime_spec(args: argparse.Namespace) -> RunSpec:
    return spec_from_args(args, _clock_overrides(args))


def _cmd_demo(args: argparse.Namespace) -> int:
    spec = _runtime_spec(args)
    listen = check_listen(args.listen)
    mode, target = parse_mode(args.rerun) if args.rerun else default_mode(args.out)
    viewer = None
    if mode != "off":
        where = target if mode == "save" else mode
        if mode == "serve":
            where = viewer_url(target) or f"see {args.out / 'viz.log'} for the URL"
        viewer = Viewer(("--rerun", mode, *([target] if target else [])), mode == "save",
                        f"{mode}: {where}")
    return run_demo(spec, args.out, listen=listen, progress=not args.quiet, viewer=viewer,
                    log_options=log_arguments(args))


def _cmd_world(args: argparse.Namespace) -> int:
    setup_logging(args.log, args.log_level, args.log_format)
    spec = _runtime_spec(args)
    return run_world(spec, for_run(endpoints_from_args(args), spec, WORLD), args.out,
                     progress=not args.quiet, wait_viewer=args.wait_for_viewer)


def _cmd_agents(args: argparse.Namespace) -> int:
    spec = _runtime_spec(args) if not args.run_from_world else None
    agents = spec.agents if spec is not None else 10_000
    ids = parse_ids(args.ids, agents)
    listen = args.listen or [f"{'tcp' if args.credentials is None else 'tls'}/127.0.0.1:0"]
    if any(not endpoint.endswith(":0") for endpoint in listen):
        raise ValueError("flowswarm agents: every agent listens on its own port, so --listen "
                         "takes port 0 (a free port each), e.g. tcp/192.168.1.11:0")
    tail = [*(["--run-from-world"] if args.run_from_world else []),
            *[item for value in args.overrides for item in ("--set", value)],
            *[item for name in ("agents", "duration", "seed") if getattr(args, name) is not None
              for item in (f"--{name}", str(getattr(args, name)))],
            *(["--run-id", args.run_id] if args.run_id else []),
            *[item for value in listen for item in ("--listen", value)],
            *[item for value in args.connect for item in ("--connect", value)],
            *(["--zenoh-config", str(args.zenoh_config)] if args.zenoh_config else []),
            *(["--multicast-scouting"] if args.multicast_scouting else []),
            *log_arguments(args)]
    scenario = [] if args.run_from_world else ["--scenario", args.scenario]
    if args.credentials is not None and args.zenoh_config is not None:
        raise ValueError("flowswarm agents: --credentials gives every agent its own Zenoh "
                         "configuration; drop --zenoh-config")
    return run_agents(ids, [*scenario, *tail], args.log_dir, args.credentials)


def _cmd_viz(args: argparse.Namespace) -> int:
    # the Rerun SDK takes a second to import: only for the commands that log to it
    from viz.node import run_viz

    setup_logging(args.log, args.log_level, args.log_format)
    overrides = [] if args.run_id is None else [f"runtime.run_id={json.dumps(args.run_id)}"]
    spec = spec_from_args(args, overrides)
    mode, target = parse_mode(args.rerun) if args.rerun else default_mode(args.out)
    focus = spec.focus_agent if args.focus_agent is None else args.focus_agent
    if not 0 <= focus < spec.agents:
        raise ValueError(f"--focus-agent must be in [0, {spec.agents - 1}], got {focus}")
    if not args.max_fps > 0:
        raise ValueError("--max-fps must be > 0")
    return run_viz(spec, for_run(endpoints_from_args(args), spec, VIEWER), mode, target, focus,
                   max_fps=args.max_fps)


def _cmd_router(args: argparse.Namespace) -> int:
    setup_logging(args.log, args.log_level, args.log_format)
    return run_router(endpoints_from_args(args))


def _cmd_report(args: argparse.Namespace) -> int:
    # matplotlib is imported only when figures are drawn
    from viz.report import ReportDependencyError, report_command
    from viz.sweep_report import report_directory

    try:
        if len(args.run_dirs) == 1:
            written = report_directory(args.run_dirs[0], args.out,
                                       focus_agent=args.focus_agent)
        else:
            written = report_command(args.run_dirs, args.out, focus_agent=args.focus_agent)
    except ReportDependencyError as error:
        print(f"flowswarm report: error: {error}", file=sys.stderr)
        return EXIT_USAGE
    for path in written:
        print(f"wrote {path}")
    return 0


def _cmd_keys(args: argparse.Namespace) -> int:
    if args.markdown:
        print(schema_markdown())
        return 0
    rows = schema_table()
    width = max(len(row[0]) for row in rows)
    for key, kind, default, meaning in rows:
        print(f"{key:<{width}}  {kind:<17} {default:<22} {meaning}")
    print("\n[flow] and [topology] take more keys by their kind (e.g. flow.max_speed, "
          "topology.degree): docs/configuration.md lists them")
    print("A flow that changes in time (docs/method.md 4b), on any flow kind:")
    for name, (form, meaning) in CHANGE_KEYS.items():
        print(f"  flow.{name:<9} {form:<36} {meaning}")
    print(f"  {'(double_gyre) flow.epsilon, flow.period':<51} the periodic gyre, "
          "e(t) = epsilon sin(2 pi t / period)")
    return 0


def _cmd_credentials(args: argparse.Namespace) -> int:
    prefix = "flowswarm/*" if args.run_id is None else default_prefix(args.run_id)
    if (args.out / "ca.pem").exists():
        raise ValueError(f"{args.out} holds credentials already (ca.pem): a new CA would "
                         "orphan every key handed out from it; choose another folder, or "
                         "remove this one first")
    made = make_credentials(args.out, args.agents, prefix, router=args.router)
    print(f"flowswarm credentials: {len(made.roles)} roles ({', '.join(made.roles[:3])}, ...) "
          f"in {made.directory}; keys under {prefix}/**. Which file goes to which host: "
          f"{made.directory / 'README.txt'}. The CA's key {made.ca_key} is needed by no "
          "process: keep it off the run's hosts.")
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    if args.repeat < 1:
        raise ValueError("--repeat must be >= 1")
    print(run_bench(args.target, repeat=args.repeat, quick=args.quick))
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``flowswarm`` console command."""
    parser = build_parser()
    args = parser.parse_args(list(sys.argv[1:] if argv is None else argv))
    try:
        return args.handler(args)
    except KeyboardInterrupt:
        print("flowswarm: interrupted", file=sys.stderr)
        return 130
    except (ValueError, ArithmeticError, OSError) as error:
        # every refusal of bad input is a ValueError subclass with its reason
        message = str(error).replace("\n", " ")
        print(f"flowswarm {args.command}: error: {message}", file=sys.stderr)
        return EXIT_USAGE


if __name__ == "__main__":
    sys.exit(main())
