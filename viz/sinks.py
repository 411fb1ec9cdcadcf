"""Where a Rerun recording goes: a file, a local server, a viewer, or nowhere.

=========================  ==========================================================
``save FILE.rrd``          write a file (with its footer once closed)
``serve [GRPC[:WEB]]``     start the ``rerun`` binary as a gRPC server plus web viewer
                           bound to 127.0.0.1 (ports default 9876 and 9090; 0 picks a
                           free one), connect to it and print the viewer URL; the
                           server stops when the sink closes
``connect URL``            stream to a running viewer or server (``rerun+http://...``)
``spawn [PORT]``           start the native viewer (bound to 127.0.0.1) and stream to
                           it; refused without a display; the viewer outlives the run
``off``                    no recording
=========================  ==========================================================

The SDK's own ``serve_grpc`` / ``serve_web_viewer`` / ``spawn`` bind every
interface, so the servers here are the ``rerun`` binary itself, started with
``--bind 127.0.0.1``. It is the real binary of the ``rerun_cli`` package, not
its Python wrapper, so that the process stopped on close is the server.

Rerun analytics are not touched here: they follow the ``rerun analytics``
setting under ``$XDG_CONFIG_HOME`` that every child process inherits.
"""

from __future__ import annotations

import atexit
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import rerun as rr

from agent.errors import ConfigError
from simworld.processes import die_with_parent, free_port, log_tail
from viz.modes import (
    DEFAULT_URL,
    has_display,
    parse_mode,
    serve_ports,
)


def rerun_binary() -> str:
    """Path of the real ``rerun`` executable (``$RERUN_CLI_PATH`` wins)."""
    override = os.environ.get("RERUN_CLI_PATH")
    if override:
        return override
    try:
        import rerun_cli

        candidate = Path(rerun_cli.__file__).parent / ("rerun.exe" if os.name == "nt" else "rerun")
        if candidate.exists():
            return str(candidate)
    except ImportError:
        pass
    found = shutil.which("rerun")
    if found is None:
        raise ConfigError(
            "cannot find the rerun executable: install rerun-sdk into this environment "
            "(it ships the rerun_cli binary) or set RERUN_CLI_PATH"
        )
    return found


def port_in_use(port: int) -> bool:
    """Whether something already listens on 127.0.0.1:``port``."""
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=0.5):
            return True
    except OSError:
        return False


def wait_for_port(port: int, timeout: float, process: subprocess.Popen | None = None) -> None:
    """Wait until something accepts TCP connections on 127.0.0.1:``port``."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.5):
                return
        except OSError:
            pass
        if process is not None and process.poll() is not None:
            raise ConfigError(f"rerun exited (status {process.returncode}) before "
                              f"listening on port {port}")
        if time.monotonic() > deadline:
            raise ConfigError(f"nothing listens on 127.0.0.1:{port} after {timeout:.0f} s")
        time.sleep(0.05)


@dataclass
class RerunSink:
    """An open recording and what it streams to.

    Attributes
    ----------
    recording : rerun.RecordingStream or None
        ``None`` in mode ``off``.
    mode, target : str
    grpc_url : str or None
        The gRPC proxy the recording streams to (serve, connect, spawn).
    viewer_url : str or None
        The web viewer URL (serve).
    process : subprocess.Popen or None
        The server this sink started and stops on :meth:`close` (serve).
    """

    recording: rr.RecordingStream | None
    mode: str
    target: str | None = None
    grpc_url: str | None = None
    viewer_url: str | None = None
    process: subprocess.Popen | None = None
    log_path: Path | None = None
    _closed: bool = field(default=False, repr=False)

    def close(self, timeout: float = 5.0) -> None:
        """Flush and close the recording (the file gets its footer); stop our server."""
        if self._closed:
            return
        self._closed = True
        try:
            if self.recording is not None:
                self.recording.flush(timeout_sec=timeout)
                self.recording.disconnect()
        finally:
            stop_process(self.process, timeout)
            if self.log_path is not None:
                self.log_path.unlink(missing_ok=True)

    def __enter__(self) -> RerunSink:
        return self

    def __exit__(self, *_exc) -> None:
        self.close()


def stop_process(process: subprocess.Popen | None, timeout: float = 5.0) -> None:
    """SIGTERM, then SIGKILL after ``timeout``, of one process we started."""
    if process is None or process.poll() is not None:
        return
    process.terminate()
    try:
        process.wait(timeout)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait(timeout)


def _refuse_busy(*ports: int) -> None:
    for port in ports:
        if port_in_use(port):
            raise ConfigError(
                f"port {port} on 127.0.0.1 is already in use: choose others, e.g. "
                "--rerun serve 0:0 picks free ones"
            )


def _start_binary(args: list[str], detach: bool) -> tuple[subprocess.Popen, Path]:
    """Start the rerun binary; unless ``detach``, it dies with us even if we are killed."""
    handle, name = tempfile.mkstemp(prefix="flowswarm-rerun-", suffix=".log")
    with os.fdopen(handle, "wb") as log:
        process = subprocess.Popen(
            [rerun_binary(), *args], stdin=subprocess.DEVNULL, stdout=log,
            stderr=subprocess.STDOUT, start_new_session=True,
            preexec_fn=None if detach or not sys.platform.startswith("linux")
            else die_with_parent,
        )
    if not detach:
        atexit.register(stop_process, process)
    return process, Path(name)


def _last_line(path: Path) -> str:
    return log_tail(path, 1)[:300]


def open_recording(
    mode: str,
    target: str | None = None,
    application_id: str = "flowswarm",
    recording_id: str | None = None,
    *,
    blueprint=None,
    announce: Callable[[str], None] | None = None,
    server_memory_limit: str = "1GiB",
    timeout: float = 15.0,
) -> RerunSink:
    """Open a recording for ``mode`` (see the module docstring).

    Parameters
    ----------
    mode : {"save", "serve", "connect", "spawn", "off"}
    target : str, optional
        FILE (save), ``GRPC[:WEB]`` ports (serve), URL (connect), PORT (spawn).
    application_id, recording_id : str
        Rerun's identity of the recording (the viewer groups by application).
    blueprint : rerun.blueprint.Blueprint, optional
        Sent as the default layout.
    announce : callable, optional
        Receives the human-readable line with the URL (serve, spawn); default:
        print to standard error.
    server_memory_limit : str
        How much the serve-mode server buffers for late viewers.
    timeout : float
        Seconds to wait for a server to listen.

    Raises
    ------
    ConfigError
        A bad mode or target, no display for ``spawn``, a server that does not start.
    """
    mode, target = parse_mode([mode] if target is None else [mode, target])
    say = announce or (lambda line: print(line, file=sys.stderr, flush=True))
    if mode == "off":
        return RerunSink(None, mode)
    if mode == "spawn" and not has_display():
        raise ConfigError(
            "--rerun spawn needs a display (neither DISPLAY nor WAYLAND_DISPLAY is set): use "
            "--rerun serve for a web viewer, or --rerun save FILE.rrd and open it later with "
            "`rerun FILE.rrd`"
        )
    recording = rr.RecordingStream(application_id, recording_id=recording_id)
    recording.set_log_time_enabled(False)
    if mode == "save":
        path = Path(target)
        path.parent.mkdir(parents=True, exist_ok=True)
        recording.save(path, default_blueprint=blueprint)
        return RerunSink(recording, mode, str(path))
    if mode == "connect":
        url = target or DEFAULT_URL
        recording.connect_grpc(url, default_blueprint=blueprint)
        return RerunSink(recording, mode, url, grpc_url=url)
    if mode == "serve":
        grpc_port, web_port = serve_ports(target)
        grpc_port = grpc_port or free_port()
        web_port = web_port or free_port()
        _refuse_busy(grpc_port, web_port)
        args = ["--serve-web", "--bind", "127.0.0.1", "--port", str(grpc_port),
                "--web-viewer-port", str(web_port), "--server-memory-limit",
                server_memory_limit]
        detach = False
    else:  # spawn
        grpc_port = int(target) if target else free_port()
        web_port = None
        _refuse_busy(grpc_port)
        args = ["--bind", "127.0.0.1", "--port", str(grpc_port), "--expect-data-soon"]
        detach = True
    process, log_path = _start_binary(args, detach)
    try:
        wait_for_port(grpc_port, timeout, process)
        if web_port is not None:
            wait_for_port(web_port, timeout, process)
    except ConfigError as error:
        tail = _last_line(log_path)
        stop_process(process)
        log_path.unlink(missing_ok=True)
        raise ConfigError(f"rerun {mode}: {error}" + (f" ({tail})" if tail else "")) from None
    url = f"rerun+http://127.0.0.1:{grpc_port}/proxy"
    recording.connect_grpc(url, default_blueprint=blueprint)
    if mode == "serve":
        viewer = f"http://127.0.0.1:{web_port}/?url=rerun%2Bhttp://127.0.0.1:{grpc_port}/proxy"
        say(f"Rerun web viewer: {viewer}  (gRPC {url})")
        return RerunSink(recording, mode, target, grpc_url=url, viewer_url=viewer,
                         process=process, log_path=log_path)
    say(f"Rerun viewer started (gRPC {url}); close its window when done")
    log_path.unlink(missing_ok=True)
    return RerunSink(recording, mode, target, grpc_url=url)
