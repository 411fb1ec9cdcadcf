"""Command-line pieces every flowswarm process shares, and ``flowswarm agent``.

:func:`add_run_options` is the one definition of the run options
(``--scenario --agents --duration --seed --set``), :func:`add_log_options` of
the logging options; ``flowswarm`` (:mod:`flowswarm.cli`) builds its whole
command tree from them, and ``python -m agent`` is the agent subcommand alone.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import threading
import time
from pathlib import Path

from agent.join import fetch_run
from agent.keys import Keys, default_prefix
from agent.node import run_agent
from agent.roles import agent_role
from agent.spec import PRESETS, SECTIONS, RunSpec, load_spec, spec_from_dict
from agent.transport import add_endpoint_options, endpoints_from_args, for_run, open_session

log = logging.getLogger("flowswarm.agent")

#: Exit status of every refusal of bad input.
EXIT_USAGE = 2


def add_run_options(parser: argparse.ArgumentParser) -> None:
    """``--scenario --agents --duration --seed --set``: which run, with which changes."""
    parser.add_argument("--scenario", default="fig2",
                        help=f"preset ({', '.join(PRESETS)}) or a TOML run file (default: fig2)")
    parser.add_argument("--agents", type=int, help="number of agents N (run.agents)")
    parser.add_argument("--duration", type=float, help="simulated seconds (run.duration)")
    parser.add_argument("--seed", type=int,
                        help="run seed; every random stream derives from it (run.seed)")
    parser.add_argument(
        "--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
        help="override a run-file value (repeatable); sections: " + ", ".join(SECTIONS)
        + " (`flowswarm keys` lists every key)",
    )


def add_log_options(parser: argparse.ArgumentParser, file: bool = True) -> None:
    """``--log --log-level --log-format`` (``--log`` only where ``file``: a launcher gives
    each of its processes a log file of its own)."""
    if file:
        parser.add_argument("--log", type=Path, help="log file (default: standard error)")
    parser.add_argument("--log-level", default="info",
                        choices=["debug", "info", "warning", "error"], help="default: info")
    parser.add_argument("--log-format", default="text", choices=["text", "json"],
                        help="text lines, or one JSON object a line")


def log_arguments(args: argparse.Namespace) -> list[str]:
    """``--log-level`` and ``--log-format`` as given, to hand on to child processes."""
    return ["--log-level", args.log_level, "--log-format", args.log_format]


class JsonFormatter(logging.Formatter):
    """One JSON object a line: time, logger, level, message."""

    def format(self, record: logging.LogRecord) -> str:
        return json.dumps({
            "time": time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(record.created))
            + f".{int(record.msecs):03d}Z",
            "logger": record.name, "level": record.levelname.lower(),
            "message": record.getMessage(),
        })


def setup_logging(path: Path | None = None, level: str = "info", fmt: str = "text") -> None:
    """Send the ``flowswarm`` loggers to ``path`` (or standard error) at ``level``."""
    handler = logging.FileHandler(path) if path else logging.StreamHandler(sys.stderr)
    handler.setFormatter(JsonFormatter() if fmt == "json" else logging.Formatter(
        "%(asctime)s %(name)s %(levelname)s %(message)s"))
    root = logging.getLogger("flowswarm")
    root.handlers[:] = [handler]
    root.setLevel(getattr(logging, level.upper()))
    root.propagate = False


def spec_from_args(args: argparse.Namespace, extra: list[str] | None = None) -> RunSpec:
    """The run description the run options describe (``extra`` overrides applied last)."""
    return load_spec(args.scenario, [*args.overrides, *(extra or [])], agents=args.agents,
                     duration=args.duration, seed=args.seed)


def add_agent_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``flowswarm agent``."""
    parser.add_argument("--id", type=int, required=True, dest="agent_id", help="agent index K")
    add_run_options(parser)
    parser.add_argument("--run-id", help="runtime.run_id (the key prefix is flowswarm/<run-id>)")
    parser.add_argument("--run-from-world", action="store_true",
                        help="take the run description from the world (no run file needed "
                        "on this host); --set items still apply to [zenoh]")
    add_endpoint_options(parser)
    add_log_options(parser)


def world_spec(args: argparse.Namespace) -> RunSpec:
    """``--run-from-world``: the world's run description, with this host's own [zenoh]."""
    local = spec_from_args(args)
    endpoints = for_run(endpoints_from_args(args), local, agent_role(args.agent_id))
    keys = Keys(default_prefix(local.runtime.run_id))
    deadline = time.monotonic() + float(local.runtime.join_timeout)
    with open_session(endpoints) as session:
        world = fetch_run(session, keys, deadline, threading.Event())
    if world is None:
        raise ValueError(f"--run-from-world: no world answered on {keys.run}")
    values = dict(world.run)
    values["zenoh"] = local.to_dict()["zenoh"]
    values["auth"] = local.to_dict()["auth"]
    return spec_from_dict(values, where="the world's run description")


def run_agent_command(args: argparse.Namespace) -> int:
    """``flowswarm agent``: one agent process until the world says stop."""
    setup_logging(args.log, args.log_level, args.log_format)
    if args.run_id is not None:
        args.overrides = [*args.overrides, f"runtime.run_id={json.dumps(args.run_id)}"]
    spec = world_spec(args) if args.run_from_world else spec_from_args(args)
    return run_agent(spec, args.agent_id,
                     for_run(endpoints_from_args(args), spec, agent_role(args.agent_id)))


def main(argv: list[str] | None = None) -> int:
    """``python -m agent``: the same as ``flowswarm agent``."""
    parser = argparse.ArgumentParser(prog="flowswarm agent",
                                     description="one vehicle of the swarm, as a Zenoh peer")
    add_agent_arguments(parser)
    args = parser.parse_args(argv)
    try:
        return run_agent_command(args)
    except (ValueError, ArithmeticError, OSError) as error:
        log.error("%s", error)
        if args.log:  # the log file has it; the terminal (or the launcher's log) too
            print(f"flowswarm agent: error: {error}", file=sys.stderr)
        return EXIT_USAGE
