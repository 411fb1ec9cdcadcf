"""The ``flowswarm`` command.

Subcommands:

- ``flowswarm sim``    run the whole swarm in this process and write the run directory
- ``flowswarm world``  the world peer (truth, GPS, outputs) of a distributed run
- ``flowswarm agent``  one agent peer (also ``python -m agent``)
- ``flowswarm demo``   world + N agents as separate processes on this machine
- ``flowswarm bench``  print speed and memory figures (``bench engine|runtime|realtime|...``)

Invalid input of any kind exits with status 2 and a one-line reason.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from agent import __version__


def _add_run_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--scenario",
        default="fig2",
        help="preset (fig2, fig3) or a TOML run file (default: fig2)",
    )
    parser.add_argument("--agents", type=int, help="number of agents N")
    parser.add_argument("--duration", type=float, help="simulated seconds")
    parser.add_argument("--seed", type=int, help="run seed (all randomness derives from it)")
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="override a run-file value, e.g. --set consensus.rounds=20 (repeatable)",
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="flowswarm",
        description="Distributed flowfield estimation and circular-formation control "
        "(Peterson & Paley) for a swarm of vehicles.",
    )
    parser.add_argument("--version", action="version", version=f"flowswarm {__version__}")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    sim = commands.add_parser("sim", help="run the whole swarm in this process")
    _add_run_options(sim)
    sim.add_argument("--out", type=Path, required=True, help="run directory to write")
    sim.add_argument("--quiet", action="store_true", help="no progress display")
    from viz.cli import add_rerun_option, add_subcommands

    add_rerun_option(sim, "off")
    sim.set_defaults(handler=_cmd_sim)

    from agent.transport import add_endpoint_options

    world = commands.add_parser("world", help="the world peer of a distributed run")
    _add_run_options(world)
    world.add_argument("--out", type=Path, required=True, help="run directory to write")
    world.add_argument("--clock", choices=["lockstep", "realtime"], help="runtime.clock")
    world.add_argument("--speed", type=float, help="runtime.speed (realtime)")
    world.add_argument("--rate", type=float, help="runtime.rate, steps per second at speed 1")
    world.add_argument("--run-id", help="runtime.run_id (the key prefix is flowswarm/<run-id>)")
    world.add_argument("--quiet", action="store_true", help="no progress display")
    add_endpoint_options(world)
    world.set_defaults(handler=_cmd_world)

    # listed for --help; main() hands `flowswarm agent ...` straight to agent.node.main
    commands.add_parser("agent", help="one agent peer (same as python -m agent)")

    demo = commands.add_parser(
        "demo", help="world + N agents as separate processes on this machine"
    )
    _add_run_options(demo)
    demo.add_argument("--out", type=Path, default=Path("runs/demo"), help="run directory")
    demo.add_argument("--clock", choices=["lockstep", "realtime"], help="runtime.clock")
    demo.add_argument("--speed", type=float, help="runtime.speed (realtime)")
    demo.add_argument("--rate", type=float, help="runtime.rate, steps per second at speed 1")
    demo.add_argument(
        "--listen", metavar="ENDPOINT",
        help="endpoint the world listens on, for outside peers (default: a free port on "
        "127.0.0.1); the agents listen on the same host",
    )
    demo.add_argument(
        "--loss", type=float, metavar="P",
        help="shortcut for --set faults.loss=P: lose each consensus message with probability P",
    )
    demo.add_argument(
        "--delay", type=float, metavar="SECONDS",
        help="shortcut for --set faults.delay=SECONDS: hold every consensus message back",
    )
    add_rerun_option(demo, "spawn where a display exists, else save OUT/recording.rrd")
    demo.add_argument("--quiet", action="store_true", help="no progress display")
    demo.set_defaults(handler=_cmd_demo)

    add_subcommands(commands)

    bench = commands.add_parser("bench", help="print speed and memory figures")
    bench.add_argument(
        "target", choices=["engine", "runtime", "realtime", "faults", "viz"],
        help="what to measure"
    )
    bench.add_argument(
        "--repeat", type=int, default=3, help="timed runs per case; the best is shown"
    )
    bench.add_argument(
        "--quick", action="store_true", help="short runs (a smoke test of the benchmark)"
    )
    bench.set_defaults(handler=_cmd_bench)
    return parser


def _cmd_sim(args: argparse.Namespace) -> int:
    from agent.runconfig import dump, load
    from simworld.engine import run
    from simworld.outputs import write_summary, write_timeseries
    from simworld.progress import ProgressLine
    from simworld.scenario import build_scenario

    config = load(
        args.scenario, args.overrides, agents=args.agents, duration=args.duration, seed=args.seed
    )
    scenario = build_scenario(config)
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    (out / "run.toml").write_text(dump(config))
    progress = None
    if not args.quiet:
        line = ProgressLine(f"sim {config['run']['scenario']}")

        def progress(step: int, steps: int, latest: dict) -> None:
            line(
                step,
                steps,
                {
                    "spread": latest["center_spread"],
                    "coef_rmse": _worst(latest["coef_rmse"]),
                    "central": latest["coef_rmse_centralized"],
                    "flow_rmse": _worst(latest["flow_rmse"]),
                },
            )

    from viz.cli import engine_recording

    with engine_recording(scenario, args.rerun, out) as observer:
        result = run(scenario, progress=progress, observer=observer)
    write_summary(out, result.summary)
    write_timeseries(out, result.series)
    _print_final(result.summary, out)
    return 0


def _worst(values) -> float | None:
    return None if values is None else float(np.max(values))


def _print_final(summary: dict, out: Path) -> None:
    final, ratios = summary["final"], summary["ratios"]

    def fmt(value) -> str:
        return "n/a" if value is None else f"{value:.4g}"

    coef = final["coef_rmse"]
    print(
        f"{summary['scenario']}: N={summary['agents']} T={summary['duration']:g}s "
        f"seed={summary['seed']} wall={summary['wall_time_s']:.2f}s\n"
        f"  coef RMSE worst agent {fmt(None if coef is None else max(coef))}, centralized "
        f"{fmt(final['coef_rmse_centralized'])}, ratio {fmt(ratios['coef_rmse_worst'])}\n"
        f"  flow RMSE worst agent {fmt(max(final['flow_rmse']))}, centralized "
        f"{fmt(final['flow_rmse_centralized'])}, ratio {fmt(ratios['flow_rmse_worst'])}\n"
        f"  centre spread {fmt(final['center_spread'])}, radius error "
        f"{fmt(final['radius_error'])}, consensus disagreement "
        f"{fmt(final['consensus_disagreement'])}, estimate gap {fmt(final['estimate_gap'])}\n"
        f"  wrote {out / 'summary.json'} and {out / 'timeseries.npz'}"
    )


def _cmd_bench(args: argparse.Namespace) -> int:
    if args.repeat < 1:
        raise _UsageError("--repeat must be >= 1")
    if args.target == "engine":
        from simworld.bench import bench_engine

        report = bench_engine(repeat=args.repeat, quick=args.quick)
    elif args.target == "viz":
        from simworld.bench_viz import bench_viz

        report = bench_viz(quick=args.quick)
    elif args.target == "runtime":
        from simworld.bench_runtime import bench_runtime

        report = bench_runtime(quick=args.quick)
    elif args.target == "realtime":
        from simworld.bench_realtime import bench_realtime

        report = bench_realtime(quick=args.quick)
    else:
        from simworld.bench_faults import bench_faults

        report = bench_faults(quick=args.quick)
        print(report["table"])
        return 0
    print(json.dumps(report, indent=2))
    return 0


def _runtime_config(args: argparse.Namespace):
    from agent.runconfig import load

    overrides = list(args.overrides)
    for option, key in (("clock", "runtime.clock"), ("speed", "runtime.speed"),
                        ("rate", "runtime.rate"), ("run_id", "runtime.run_id"),
                        ("loss", "faults.loss"), ("delay", "faults.delay")):
        value = getattr(args, option, None)
        if value is not None:
            overrides.append(f"{key}={json.dumps(value)}")
    return load(
        args.scenario, overrides, agents=args.agents, duration=args.duration, seed=args.seed
    )


def _cmd_world(args: argparse.Namespace) -> int:
    import logging

    from agent.node import setup_logging
    from agent.transport import endpoints_from_args, for_run
    from simworld.world import check_out_dir, run_world

    setup_logging(None)
    logging.getLogger("flowswarm").info("world starting")
    config = _runtime_config(args)
    endpoints = for_run(endpoints_from_args(args), config)
    return run_world(config, endpoints, check_out_dir(args.out), progress=not args.quiet)


def _cmd_demo(args: argparse.Namespace) -> int:
    from simworld.demo import check_listen, run_demo
    from viz.sinks import default_mode, parse_mode

    config = _runtime_config(args)
    rerun = parse_mode(args.rerun) if args.rerun else default_mode(args.out)
    return run_demo(config, args.out, listen=check_listen(args.listen), progress=not args.quiet,
                    rerun=rerun)


class _UsageError(ValueError):
    pass


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``flowswarm`` console command."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["agent"]:
        from agent.node import main as agent_main

        return agent_main(argv[1:])
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.handler(args)
    except KeyboardInterrupt:
        print("flowswarm: interrupted", file=sys.stderr)
        return 130
    except (ValueError, ArithmeticError, OSError) as error:
        # every refusal of bad input is a ValueError subclass with its reason
        message = str(error).replace("\n", " ")
        print(f"flowswarm {args.command}: error: {message}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
