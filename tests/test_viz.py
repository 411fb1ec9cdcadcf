"""Tests for viz/: Rerun recordings read back with Rerun's own tools, the live viewer
over real Zenoh peers, the serve sink, and the report figures.

Rerun analytics are off for everything these tests start (the session fixture
below). Nothing here imports ``rerun`` before that fixture has run.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
import urllib.request
import warnings
from collections import defaultdict
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest

from tests.helpers import REPO, environment, free_port

STEPS = 30  # fig2 with a 3 s duration: steps 0..30
N = 12


def _rerun_cli() -> str:
    import rerun_cli  # only locates the binary; does not import the SDK

    return str(Path(rerun_cli.__file__).parent / "rerun")


def _scenario(duration: float = STEPS / 10, overrides=()):
    from agent.runconfig import load
    from simworld.scenario import build_scenario

    return build_scenario(load("fig2", list(overrides), duration=duration))


def _read(path: Path):
    """``{entity: temporal rows}``, ``{entity: static?}``, timelines, the store, the reader."""
    from rerun.chunk import RrdReader

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a file without footer warns; read it anyway
        reader = RrdReader(str(path))
        try:
            store = reader.store()
        except Exception:
            store = reader.stream().collect()
    rows: dict[str, int] = defaultdict(int)
    static: dict[str, bool] = defaultdict(bool)
    timelines: set[str] = set()
    for chunk in store.stream():
        if chunk.is_static:
            static[chunk.entity_path] = True
        else:
            rows[chunk.entity_path] += chunk.num_rows
            timelines |= set(chunk.timeline_names)
    return rows, static, timelines, store, reader


def _column(store, entity: str, name: str) -> list:
    """One column of an entity's temporal rows, in sim_time order."""
    pairs = []
    for chunk in store.stream():
        if chunk.entity_path == entity and not chunk.is_static:
            batch = chunk.to_record_batch().to_pydict()
            pairs += list(zip(batch["sim_time"], batch[name], strict=True))
    return [value for _, value in sorted(pairs, key=lambda pair: pair[0])]


# ------------------------------------------------------------ engine recording


@pytest.fixture(scope="module")
def engine_rrd(tmp_path_factory):
    from simworld.engine import run
    from viz.cli import engine_recording

    scenario = _scenario()
    path = tmp_path_factory.mktemp("engine") / "sim.rrd"
    started = time.perf_counter()
    with engine_recording(scenario, ["save", str(path)], path.parent) as observer:
        result = run(scenario, observer=observer)
    return path, result, time.perf_counter() - started


def test_engine_recording_verifies_with_rerun_cli(engine_rrd):
    path, _, elapsed = engine_rrd
    assert elapsed < 20
    verify = subprocess.run([_rerun_cli(), "rrd", "verify", str(path)], capture_output=True,
                            text=True, timeout=60)
    assert verify.returncode == 0, verify.stderr
    printed = subprocess.run([_rerun_cli(), "rrd", "print", str(path)], capture_output=True,
                             text=True, timeout=60)
    assert printed.returncode == 0, printed.stderr
    for entity in ("/swarm/agents", "/flow/true", "/metrics/coef_rmse", "/flow/error/focus"):
        assert entity in printed.stdout


def test_engine_recording_entities_timelines_and_rows(engine_rrd):
    from viz import entities as e

    path, result, _ = engine_rrd
    rows, static, timelines, _, reader = _read(path)
    assert [(r.application_id, r.recording_id) for r in reader.recordings()] == [
        ("flowswarm", "fig2-sim")
    ]
    assert len(reader.blueprints()) == 1
    assert {"sim_time", "step"} <= timelines
    assert "log_time" not in timelines
    for entity in (e.DOMAIN, e.TRUE_FLOW, e.AGENTS, e.ESTIMATE_FOCUS, e.COEF_RMSE):
        assert static[f"/{entity}"], entity
    steps = len(result.series["t"])
    assert steps == STEPS + 1
    for entity in (*e.FRAME_ENTITIES, e.CENTRE_ESTIMATES, e.COEF_RMSE, e.FLOW_RMSE,
                   *(f"metrics/{name}" for name in e.SCALAR_METRICS)):
        assert rows[f"/{entity}"] == steps, entity
    # flow maps once per simulated second (t = 0, 1, 2, 3)
    for entity in (e.ESTIMATE_FOCUS, e.ESTIMATE_MEAN, e.ERROR_MAP):
        assert rows[f"/{entity}"] == 4, entity
    assert not any(name.startswith("/network") for name in rows)  # no network in-process


def test_engine_recording_values_match_the_run(engine_rrd):
    path, result, _ = engine_rrd
    _, _, _, store, _ = _read(path)
    series = result.series
    times = _column(store, "/swarm/agents", "sim_time")
    np.testing.assert_allclose([t.total_seconds() for t in times], series["t"], atol=1e-6)
    logged = np.array(_column(store, "/swarm/agents", "Points2D:positions"))  # (T, N, 2)
    assert logged.shape == (STEPS + 1, N, 2)
    truth = series["positions"]
    np.testing.assert_allclose(logged[..., 0], truth.real, atol=1e-5)
    np.testing.assert_allclose(logged[..., 1], 10.0 - truth.imag, atol=1e-5)  # y flipped
    coef = np.array(_column(store, "/metrics/coef_rmse", "Scalars:scalars"))  # (T, N + 1)
    np.testing.assert_allclose(coef[:, :N], series["coef_rmse"], rtol=1e-12)
    np.testing.assert_allclose(coef[:, N], series["coef_rmse_centralized"], rtol=1e-12)
    spread = np.array(_column(store, "/metrics/center_spread", "Scalars:scalars"))[:, 0]
    np.testing.assert_allclose(spread, series["center_spread"], rtol=1e-12)


# ------------------------------------------------------------ live viewer over Zenoh


def _publish_engine_run(session, keys, scenario, pace: float) -> dict:
    """Run the engine and publish what the world and agents would: fixes, states, truth."""
    import zenoh

    from agent import codec
    from agent.steering import circle_centre, course
    from simworld.engine import run

    layout = scenario.params.layout
    block = zenoh.CongestionControl.BLOCK  # this harness must not lose what it sends
    fix_pub = {k: session.declare_publisher(keys.fix(k), congestion_control=block)
               for k in range(N)}
    state_pub = {k: session.declare_publisher(keys.state(k), congestion_control=block)
                 for k in range(N)}
    truth_pub = session.declare_publisher(keys.truth, congestion_control=block)
    deadline = time.monotonic() + 10
    for publisher in (*fix_pub.values(), *state_pub.values(), truth_pub):
        while not publisher.matching_status.matching:  # the viewer hears every key
            assert time.monotonic() < deadline, f"nobody subscribed to {publisher.key_expr}"
            time.sleep(0.02)
    final: dict = {}

    def observe(step, t, truth, agents, centralized, latest) -> None:
        for k in range(N):
            fix_pub[k].put(codec.encode("fix", "world", step, t=t,
                                        position=complex(agents.position[k]),
                                        heading=float(agents.heading[k])))
        for k in range(N):
            state_pub[k].put(codec.encode(
                "state", k, step, estimate=agents.estimate[k], centre=complex(agents.centre[k]),
                tau=agents.tau[k, : layout.channels],
                counters={"sent": 41 * (step + 1), "received": 40 * (step + 1), "late": k},
                final=False,
            ))
        _, unit = course(truth.heading, scenario.flow.velocity(truth.position))
        truth_pub.put(codec.encode(
            "truth", "world", step, t=t, positions=truth.position, headings=truth.heading,
            centres=circle_centre(truth.position, unit, scenario.params.omega0),
        ))
        final.update(step=step, t=t, latest=latest)
        time.sleep(pace)

    run(scenario, observer=observe)
    return final


_VIZ_MAIN = (
    "import argparse, sys\n"
    "from viz.cli import add_subcommands\n"
    "parser = argparse.ArgumentParser()\n"
    "add_subcommands(parser.add_subparsers(dest='command'))\n"
    "args = parser.parse_args(sys.argv[1:])\n"
    "sys.exit(args.handler(args))\n"
)


@contextmanager
def _viz_process(run_id: str, port: int, rrd: Path):
    """``flowswarm viz`` listening on 127.0.0.1:``port``, saving to ``rrd``; killed if left."""
    argv = [sys.executable, "-c", _VIZ_MAIN, "viz", "--scenario", "fig2", "--duration",
            str(STEPS / 10), "--run-id", run_id, "--listen", f"tcp/127.0.0.1:{port}",
            "--rerun", "save", str(rrd)]
    viz = subprocess.Popen(argv, cwd=REPO, env=environment(), stdout=subprocess.PIPE,
                           stderr=subprocess.PIPE, text=True)
    try:
        yield viz
    finally:
        if viz.poll() is None:
            viz.kill()
            viz.communicate(timeout=10)


def _wait_subscribed(publisher, viz: subprocess.Popen, timeout: float = 30.0) -> None:
    deadline = time.monotonic() + timeout
    while not publisher.matching_status.matching:  # the viewer's subscribers are up
        assert viz.poll() is None, viz.communicate()[1][-2000:]
        assert time.monotonic() < deadline, "the viz peer never subscribed"
        time.sleep(0.05)


def _finish(viz: subprocess.Popen, timeout: float = 30.0) -> str:
    """Wait for the viz process to end by itself; its standard error."""
    return viz.communicate(timeout=timeout)[1]


def test_live_viz_follows_a_run_over_zenoh(tmp_path):
    from agent.codec import encode
    from agent.keys import Keys, default_prefix
    from agent.transport import Endpoints, open_session

    run_id = f"viztest-{os.getpid()}"
    scenario = _scenario(overrides=[f"runtime.run_id={json.dumps(run_id)}"])
    keys = Keys(default_prefix(run_id))
    port = free_port()
    rrd = tmp_path / "live.rrd"
    with _viz_process(run_id, port, rrd) as viz, open_session(
        Endpoints(connect=(f"tcp/127.0.0.1:{port}",))
    ) as session:
        control = session.declare_publisher(keys.control)
        _wait_subscribed(control, viz)
        final = _publish_engine_run(session, keys, scenario, pace=0.04)
        control.put(encode("control", "world", STEPS, command="stop", reason="done"))
        stderr = _finish(viz)
    assert viz.returncode == 0, stderr[-2000:]
    counts = re.search(r"(\d+) frames logged \((\d+) with a new true state\)", stderr)
    frames, moved = int(counts.group(1)), int(counts.group(2))
    assert "centralized metrics" not in stderr  # no fix was lost: the replay held
    rows, _, timelines, store, _ = _read(rrd)
    assert {"sim_time", "step"} <= timelines
    assert 5 <= moved <= frames <= moved + 1 <= STEPS + 2  # <= ~10 frames per wall second
    for entity in ("/swarm/agents", "/swarm/trails", "/swarm/centres", "/metrics/center_spread"):
        assert rows[entity] == moved, entity
    for entity in ("/metrics/coef_rmse", "/network/sent", "/network/total"):
        # each subscriber's callback has its own thread, so the first true state can be
        # filed before the first agent states: that frame then has no estimates
        assert frames - 1 <= rows[entity] <= frames, entity
    assert rows["/flow/error/focus"] >= 2
    # the last frame is the last step, and the replayed centralized filter is the engine's
    last = _column(store, "/swarm/agents", "sim_time")[-1].total_seconds()
    assert last == pytest.approx(final["t"], abs=1e-6)
    coef = np.array(_column(store, "/metrics/coef_rmse", "Scalars:scalars")[-1])
    latest = final["latest"]
    np.testing.assert_allclose(coef[:N], latest["coef_rmse"], rtol=1e-12)
    assert coef[N] == pytest.approx(latest["coef_rmse_centralized"], rel=1e-12)
    gap = _column(store, "/metrics/consensus_disagreement", "Scalars:scalars")[-1][0]
    assert gap == pytest.approx(latest["consensus_disagreement"], rel=1e-9)
    sent = _column(store, "/network/sent", "Scalars:scalars")[-1]
    assert sent == [41.0 * (STEPS + 1)] * N


def test_live_viz_stops_on_sigterm_and_closes_its_file(tmp_path):
    import signal

    from agent.keys import Keys, default_prefix
    from agent.transport import Endpoints, open_session

    run_id = f"vizterm-{os.getpid()}"
    port = free_port()
    rrd = tmp_path / "term.rrd"
    with _viz_process(run_id, port, rrd) as viz, open_session(
        Endpoints(connect=(f"tcp/127.0.0.1:{port}",))
    ) as session:
        _wait_subscribed(session.declare_publisher(Keys(default_prefix(run_id)).truth), viz)
        viz.send_signal(signal.SIGTERM)
        stderr = _finish(viz, timeout=15)
    assert viz.returncode == 130, stderr[-2000:]
    assert "interrupted" in stderr
    verify = subprocess.run([_rerun_cli(), "rrd", "verify", str(rrd)], capture_output=True,
                            text=True, timeout=60)
    assert verify.returncode == 0, verify.stderr  # the footer is written: the sink closed


def test_live_viz_ends_when_the_world_leaves_without_a_stop(tmp_path):
    from agent.keys import Keys, default_prefix
    from agent.transport import Endpoints, open_session

    run_id = f"vizgone-{os.getpid()}"
    keys = Keys(default_prefix(run_id))
    port = free_port()
    rrd = tmp_path / "gone.rrd"
    with _viz_process(run_id, port, rrd) as viz, open_session(
        Endpoints(connect=(f"tcp/127.0.0.1:{port}",))
    ) as session:
        token = session.liveliness().declare_token(keys.alive("world", 0))
        _wait_subscribed(session.declare_publisher(keys.truth), viz)
        time.sleep(0.3)  # the viewer has seen the token
        token.undeclare()
        stderr = _finish(viz, timeout=15)
    assert viz.returncode == 3, stderr[-2000:]
    assert "the world left without a stop" in stderr


# ------------------------------------------------------------ serve mode


def _listening_addresses(port: int) -> set[str]:
    """Local addresses with a LISTEN socket on ``port`` (from /proc/net/tcp{,6})."""
    found = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            local, _, state = line.split()[1:4]
            address, _, hex_port = local.partition(":")
            if state == "0A" and int(hex_port, 16) == port:
                found.add(address)
    return found


def test_serve_mode_binds_loopback_and_a_second_client_receives(tmp_path):
    from simworld.engine import run
    from viz.cli import engine_observer
    from viz.entities import SwarmLogger
    from viz.sinks import open_recording, stop_process

    said: list[str] = []
    sink = open_recording("serve", "0:0", "flowswarm", "serve-test", announce=said.append)
    receiver = None
    try:
        grpc_port = int(re.search(r":(\d+)/proxy", sink.grpc_url).group(1))
        web_port = int(re.search(r"http://127\.0\.0\.1:(\d+)/", sink.viewer_url).group(1))
        assert said and sink.viewer_url in said[0]
        for port in (grpc_port, web_port):
            assert _listening_addresses(port) == {"0100007F"}, port  # 127.0.0.1 only
        with urllib.request.urlopen(f"http://127.0.0.1:{web_port}/", timeout=10) as page:
            assert page.status == 200
            assert b"<html" in page.read().lower()
        scenario = _scenario(duration=2.0)
        run(scenario, observer=engine_observer(SwarmLogger(sink.recording, scenario, 5)))
        got = tmp_path / "got.rrd"
        receiver = subprocess.Popen(
            [_rerun_cli(), "--connect", sink.grpc_url, "--bind", "127.0.0.1", "--port",
             str(free_port()), "--save", str(got)],
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )
        deadline = time.monotonic() + 20
        rows: dict = {}
        while time.monotonic() < deadline and rows.get("/swarm/agents", 0) < 21:
            time.sleep(0.3)
            if got.exists() and got.stat().st_size:
                try:
                    rows = _read(got)[0]
                except Exception:  # caught mid-write; try again
                    rows = {}
        assert rows.get("/swarm/agents") == 21
        assert rows.get("/metrics/flow_rmse") == 21
    finally:
        stop_process(receiver)
        sink.close()
    assert sink.process.poll() is not None  # the server stopped with the sink


# ------------------------------------------------------------ modes and CLI


def test_modes_are_checked_and_spawn_needs_a_display(monkeypatch, tmp_path):
    from agent.errors import ConfigError
    from viz.sinks import default_mode, open_recording, parse_mode

    assert parse_mode(["save", "x.rrd"]) == ("save", "x.rrd")
    assert parse_mode(["serve"]) == ("serve", None)
    assert parse_mode(["connect", "rerun+http://127.0.0.1:9876/proxy"])[0] == "connect"
    for bad in (["save"], ["nope"], ["serve", "port"], ["connect", "http://x"], ["off", "y"]):
        with pytest.raises(ConfigError):
            parse_mode(bad)
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert default_mode(tmp_path) == ("save", str(tmp_path / "recording.rrd"))
    with pytest.raises(ConfigError, match="display"):
        open_recording("spawn")
    assert open_recording("off").recording is None


def test_subcommands_register_with_handlers(tmp_path):
    import argparse

    from agent.errors import ConfigError
    from viz.cli import add_subcommands

    parser = argparse.ArgumentParser()
    add_subcommands(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["viz", "--rerun", "serve", "0:0", "--focus-agent", "3",
                              "--connect", "tcp/127.0.0.1:7447", "--set", "consensus.rounds=5"])
    assert args.rerun == ["serve", "0:0"] and args.focus_agent == 3 and callable(args.handler)
    args = parser.parse_args(["report", str(tmp_path), "--out", str(tmp_path / "png")])
    with pytest.raises(ConfigError, match="not a run directory"):
        args.handler(args)


# ------------------------------------------------------------ report


def test_report_without_matplotlib_says_what_to_install(monkeypatch, tmp_path):
    from viz.report import ReportDependencyError, make_report

    for name in ("matplotlib", "matplotlib.figure", "matplotlib.backends.backend_agg"):
        monkeypatch.setitem(sys.modules, name, None)  # import now fails, as if not installed
    with pytest.raises(ReportDependencyError, match=r"pip install 'flowswarm\[report\]'"):
        make_report(tmp_path)


def test_report_writes_the_figures(tmp_path):
    pytest.importorskip("matplotlib")
    from agent.runconfig import dump
    from simworld.engine import run
    from simworld.outputs import write_summary, write_timeseries
    from viz.report import make_report

    scenario = _scenario(duration=12.0)  # the first flow map is at t = 10 s
    result = run(scenario)
    write_summary(tmp_path, result.summary)
    write_timeseries(tmp_path, result.series)
    (tmp_path / "run.toml").write_text(dump(scenario.config))
    written = make_report(tmp_path, tmp_path / "figures")
    assert [p.name for p in written] == [
        "fig2a_trajectories.png", "fig2b_coefficient_errors.png", "fig3_flow_maps.png"
    ]
    for path in written:
        data = path.read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000, path
