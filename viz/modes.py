"""The ``--rerun MODE [TARGET]`` option: its modes, checked, without importing Rerun.

The command line checks ``--rerun`` before anything starts; importing the
Rerun SDK takes a second, so this module does not (:mod:`viz.sinks` opens
the recording).
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

from agent.errors import ConfigError

MODES = ("save", "serve", "connect", "spawn", "off")
DEFAULT_GRPC_PORT = 9876
DEFAULT_WEB_PORT = 9090
DEFAULT_URL = f"rerun+http://127.0.0.1:{DEFAULT_GRPC_PORT}/proxy"
_URL_SCHEMES = ("rerun://", "rerun+http://", "rerun+https://")


def has_display() -> bool:
    """Whether a native window can open here."""
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def default_mode(run_dir: Path | str) -> tuple[str, str | None]:
    """``("spawn", None)`` where a display exists, else ``("save", RUN_DIR/recording.rrd)``."""
    if has_display():
        return "spawn", None
    return "save", str(Path(run_dir) / "recording.rrd")


def parse_mode(values: list[str] | tuple[str, ...] | None) -> tuple[str, str | None]:
    """``--rerun MODE [TARGET]`` -> ``(mode, target)``, checked."""
    if not values:
        raise ConfigError(f"--rerun needs a mode: one of {', '.join(MODES)}")
    mode, *rest = values
    if mode not in MODES:
        raise ConfigError(f"--rerun mode {mode!r} is not one of {', '.join(MODES)}")
    if len(rest) > 1:
        raise ConfigError(f"--rerun {mode} takes at most one target, got {rest}")
    target = rest[0] if rest else None
    if mode == "save" and target is None:
        raise ConfigError("--rerun save needs a file: --rerun save FILE.rrd")
    if mode == "off" and target is not None:
        raise ConfigError("--rerun off takes no target")
    if mode == "connect" and target is not None and not target.startswith(_URL_SCHEMES):
        raise ConfigError(
            f"--rerun connect URL must start with {' or '.join(_URL_SCHEMES)}, got {target!r} "
            f"(e.g. {DEFAULT_URL})"
        )
    if mode == "serve" and target is not None:
        serve_ports(target)
    if mode == "spawn" and target is not None:
        _port(target, "spawn")
    return mode, target


def _port(text: str, what: str) -> int:
    if not text.isdigit() or not 0 <= int(text) <= 65535:
        raise ConfigError(f"--rerun {what}: {text!r} is not a port number (0-65535)")
    return int(text)


def serve_ports(target: str | None) -> tuple[int, int]:
    if target is None:
        return DEFAULT_GRPC_PORT, DEFAULT_WEB_PORT
    grpc, _, web = target.partition(":")
    return _port(grpc, "serve"), _port(web, "serve") if web else DEFAULT_WEB_PORT



def viewer_url(target: str | None) -> str | None:
    """The web viewer's URL for ``--rerun serve [GRPC[:WEB]]`` when both ports are fixed."""
    grpc, web = serve_ports(target)
    if not grpc or not web:
        return None
    return f"http://127.0.0.1:{web}/?url=rerun%2Bhttp://127.0.0.1:{grpc}/proxy"
