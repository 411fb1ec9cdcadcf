"""Shared helpers for the tests that start real processes."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def flowswarm(*args: str) -> list[str]:
    """The argv of ``flowswarm ARGS`` run with this interpreter."""
    return [sys.executable, "-m", "flowswarm", *args]


def environment() -> dict[str, str]:
    """The environment of every process a test starts: this checkout importable, and
    no display, so the demo's default viewer saves a recording on any machine."""
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    for name in ("DISPLAY", "WAYLAND_DISPLAY"):
        env.pop(name, None)
    return env


def children_of(pid: int) -> list[int]:
    """Direct child PIDs of ``pid`` (from /proc)."""
    found: list[int] = []
    task_dir = Path(f"/proc/{pid}/task")
    try:
        for task in task_dir.iterdir():
            text = (task / "children").read_text().split()
            found.extend(int(p) for p in text)
    except OSError:
        pass
    return found


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return False
    return "State:\tZ" not in status


def wait_gone(pids: list[int], timeout: float) -> list[int]:
    """Wait until every pid has exited; return those still alive after ``timeout``."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        left = [p for p in pids if alive(p)]
        if not left:
            return []
        time.sleep(0.05)
    return [p for p in pids if alive(p)]


def kill_tree(process: subprocess.Popen) -> None:
    """Last-resort cleanup of a launcher and its children."""
    pids = children_of(process.pid)
    for pid in [process.pid, *pids]:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    process.wait(10)


def finish(process: subprocess.Popen, timeout: float, what: str) -> tuple[str, str]:
    """``communicate`` with a bound; on timeout kill the whole tree and fail."""
    try:
        return process.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        kill_tree(process)
        raise AssertionError(f"{what} did not finish within {timeout:.0f} s") from None


def finish_alongside(
    process: subprocess.Popen, peer, stop: threading.Event, timeout: float, what: str
) -> tuple[str, str]:
    """:func:`finish` while ``peer()`` runs on a thread; ``stop`` it and join it either way."""
    thread = threading.Thread(target=peer, daemon=True)
    thread.start()
    try:
        return finish(process, timeout, what)
    finally:
        stop.set()
        thread.join(15)
