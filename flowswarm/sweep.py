"""``flowswarm sweep``: Monte-Carlo sweeps over seeds and grid cells (to be written)."""

from __future__ import annotations

import argparse


def add_sweep_parser(commands) -> None:
    """Register ``flowswarm sweep`` on an argparse subparsers object."""
    sweep = commands.add_parser("sweep", help="run the engine over seeds x grid cells")
    sweep.set_defaults(handler=_not_yet)


def _not_yet(args: argparse.Namespace) -> int:
    raise ValueError("flowswarm sweep is not built yet")
