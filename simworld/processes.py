"""Child processes of the launchers (``flowswarm demo``, ``flowswarm agents``).

Children get ``PR_SET_PDEATHSIG`` so that even a killed launcher leaves no
orphans; each writes its own log, opened fresh for every run; a launcher
reports any child's death with the end of its log.
"""

from __future__ import annotations

import ctypes
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from agent.errors import ConfigError
from agent.transport import check_endpoint

_PR_SET_PDEATHSIG = 1


def die_with_parent() -> None:
    """Run in a child between fork and exec: it gets SIGTERM when the launcher dies."""
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)
    except OSError:
        pass


#: Niceness of the launchers' children: the world is the simulation's clock and keeps the
#: launcher's priority; the agents, when they share its machine, yield to it a little (a
#: world starved of CPU ticks late and every agent's command with it); the viewer yields
#: to everyone.
NICENESS = {"world": 0, "agent": 2, "viewer": 19}


def _dying_with_parent_at(niceness: int):
    def prepare() -> None:  # runs in the child between fork and exec
        die_with_parent()
        if niceness:
            os.nice(niceness)
    return prepare


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port free on ``host`` right now."""
    with socket.socket() as probe:
        probe.bind((host, 0))
        return probe.getsockname()[1]


def flowswarm_argv(*args: str) -> list[str]:
    """The argv of ``flowswarm ARGS`` with this interpreter."""
    return [sys.executable, "-m", "flowswarm", *args]


def log_tail(path: Path, lines: int = 3) -> str:
    """The last ``lines`` lines of a log, joined with `` | ``."""
    try:
        text = path.read_text(errors="replace").strip().splitlines()
    except OSError:
        return ""
    return " | ".join(text[-lines:])


@dataclass
class Child:
    name: str
    process: subprocess.Popen
    log: Path
    argv: list[str]
    role: str = "world"
    crashed: bool = False  # killed on purpose by a fault plan

    def tail(self, lines: int = 3) -> str:
        return log_tail(self.log, lines)

    def restart(self) -> Child:
        """The same command again, appending to the same log (one run, one log)."""
        return spawn(self.name, self.argv, self.log, self.role, append=True)


def spawn(name: str, argv: list[str], log: Path, role: str = "world",
          append: bool = False) -> Child:
    """Start a child with its output in ``log`` (a fresh file unless ``append``), at the
    niceness of its ``role`` (:data:`NICENESS`)."""
    handle = open(log, "ab" if append else "wb")  # noqa: SIM115 - the child owns it
    process = subprocess.Popen(
        argv, stdin=subprocess.DEVNULL, stdout=handle, stderr=subprocess.STDOUT,
        preexec_fn=_dying_with_parent_at(NICENESS[role]),
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    handle.close()
    return Child(name, process, log, argv, role)


def exits_within(process: subprocess.Popen, seconds: float) -> bool:
    try:
        process.wait(seconds)
        return True
    except subprocess.TimeoutExpired:
        return False


def stop_all(children: list[Child], grace: float = 5.0) -> None:
    """SIGTERM every live child, then SIGKILL what is left after ``grace`` seconds."""
    for child in children:
        if child.process.poll() is None:
            child.process.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + grace
    for child in children:
        if not exits_within(child.process, max(0.0, deadline - time.monotonic())):
            child.process.kill()
            child.process.wait()


def first_death(children: list[Child]) -> Child | None:
    """A child that exited with a non-zero status, not on purpose; ``None`` if none did."""
    for child in children:
        code = child.process.poll()
        if code is not None and code != 0 and not child.crashed:
            return child
    return None


def host_and_port(endpoint: str) -> tuple[str, str]:
    """``tcp/[::1]:7447`` -> ``("::1", "7447")`` (the port as written, maybe empty)."""
    address = check_endpoint(endpoint).partition("/")[2]
    host, _, port = address.rpartition(":") if ":" in address else (address, "", "")
    return host.strip("[]"), port


def check_listen(listen: str | None) -> str | None:
    """Refuse a ``--listen`` a launcher cannot use, before any process starts.

    A numeric address is bound for a moment (nothing is sent): an address that
    is not this machine's, or a port in use, is then one clear error instead of
    every child failing to open its session.
    """
    if listen is None:
        return None
    if not listen.startswith(("tcp/", "tls/")):
        raise ConfigError(f"--listen for the demo must be a tcp/ endpoint (tls/ with [auth] "
                          f"roles = true), got {listen!r}")
    host, port_text = host_and_port(listen)
    if not port_text.isdigit() or not 1 <= int(port_text) <= 65535:
        # port 0 too: the agents must be told the world's port, so it must be fixed
        raise ConfigError(f"--listen {listen}: expected tcp/ADDRESS:PORT with a port in "
                          "[1, 65535], like tcp/0.0.0.0:7447 (leave --listen out for a "
                          "free port on 127.0.0.1)")
    try:
        family = socket.getaddrinfo(host, None, flags=socket.AI_NUMERICHOST)[0][0]
    except (socket.gaierror, UnicodeError):
        return listen  # a host name: Zenoh resolves it and says what is wrong
    with socket.socket(family, socket.SOCK_STREAM) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            probe.bind((host, int(port_text)))
        except OSError as error:
            raise ConfigError(
                f"--listen {listen}: cannot listen there on this machine ({error.strerror}); "
                "give an address of this machine and a free port, e.g. tcp/0.0.0.0:7447"
            ) from None
    return listen


def parse_ids(text: str, agents: int) -> list[int]:
    """``"0-5"``, ``"0,2,4"`` or ``"0-3,8"`` -> agent indices, each in ``[0, agents)``."""
    ids: list[int] = []
    for part in text.split(","):
        first, dash, last = part.strip().partition("-")
        try:
            low, high = int(first), int(last) if dash else int(first)
        except ValueError:
            raise ConfigError(f"--ids {text!r}: expected indices like 0-5 or 0,2,4") from None
        if not 0 <= low <= high < agents:
            raise ConfigError(f"--ids {text!r}: indices must be in [0, {agents - 1}]")
        ids.extend(range(low, high + 1))
    if len(set(ids)) != len(ids):
        raise ConfigError(f"--ids {text!r} names an agent twice")
    return ids
