"""The launcher stops everything cleanly: on a child's death, on Ctrl-C, on bad input."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import time

import numpy as np
import pytest

from tests.helpers import children_of, environment, flowswarm, kill_tree, wait_gone


def _start_demo(tmp_path, *extra: str) -> subprocess.Popen:
    return subprocess.Popen(
        flowswarm("demo", "--rerun", "off", "--agents", "4", "--duration", "600", "--quiet",
                  "--set", "topology.offsets=[-1, 1]", "--out", str(tmp_path / "run"), *extra),
        env=environment(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )


def _wait_running(process: subprocess.Popen, tmp_path, agents: int = 4,
                  viewer: bool = False) -> list[int]:
    """Wait until the world is stepping; return the launcher's children."""
    deadline = time.monotonic() + 60
    log = tmp_path / "run" / "world.log"
    while time.monotonic() < deadline:
        if process.poll() is not None:
            pytest.fail(f"demo ended early: {process.stderr.read()[-2000:]}")
        if log.exists() and "running" in log.read_text(errors="replace"):
            children = children_of(process.pid)
            assert len(children) == agents + 1 + viewer
            return children
        time.sleep(0.1)
    kill_tree(process)
    pytest.fail("the swarm never started")


@pytest.mark.slow
def test_a_dying_agent_stops_every_process_and_says_why(tmp_path):
    process = _start_demo(tmp_path)
    try:
        children = _wait_running(process, tmp_path)
        victim = children[2]  # world is first, then agents 0, 1, ...
        subprocess.run(["kill", "-9", str(victim)], check=True)
        _, stderr = process.communicate(timeout=60)
    except BaseException:
        kill_tree(process)
        raise
    assert process.returncode != 0
    assert "agent 1 exited" in stderr
    assert wait_gone(children, 10) == []


@pytest.mark.slow
def test_a_killed_world_ends_the_demo_with_status_1_naming_the_signal(tmp_path):
    """kill -9 of the world: the demo stops every process and exits 1 (docs/outputs.md),
    saying the world was killed by SIGKILL, not 247 (a negative status wrapped)."""
    process = _start_demo(tmp_path)
    try:
        children = _wait_running(process, tmp_path)
        subprocess.run(["kill", "-9", str(children[0])], check=True)
        _, stderr = process.communicate(timeout=60)
    except BaseException:
        kill_tree(process)
        raise
    assert process.returncode == 1, stderr[-2000:]
    assert "the world was killed by signal 9 (SIGKILL)" in stderr
    assert wait_gone(children, 10) == []


@pytest.mark.slow
def test_a_dying_agent_does_not_wait_for_the_viewer(tmp_path):
    """The viewer only stops when the world says stop; after a failure the launcher
    must stop everything at once, not give the viewer its grace (75 s in save mode)."""
    process = _start_demo(tmp_path, "--rerun", "save", str(tmp_path / "run.rrd"))
    try:
        children = _wait_running(process, tmp_path, viewer=True)
        subprocess.run(["kill", "-9", str(children[2])], check=True)
        _, stderr = process.communicate(timeout=40)
    except BaseException:
        kill_tree(process)
        raise
    assert process.returncode != 0
    assert "agent 1 exited" in stderr and "still writing" not in stderr
    assert wait_gone(children, 10) == []


def test_ctrl_c_stops_every_process(tmp_path):
    process = _start_demo(tmp_path)
    try:
        children = _wait_running(process, tmp_path)
        process.send_signal(signal.SIGINT)
        _, stderr = process.communicate(timeout=60)
    except BaseException:
        kill_tree(process)
        raise
    assert process.returncode == 130
    assert "interrupted" in stderr
    assert wait_gone(children, 10) == []


@pytest.mark.parametrize(
    "args, reason",
    [
        (["--set", "consensus.kp=1"], "unknown key consensus.kp"),
        (["--set", "topology.kind=directed_ring", "--set", "formation.law=consensus"],
         "does not converge"),
        (["--scenario", "nope"], "unknown scenario"),
        (["--listen", "udp/127.0.0.1:1"], "must be a tcp/ endpoint"),
        (["--clock", "realtime", "--rate", "0"], "runtime.rate must be > 0"),
        (["--listen", "tcp/127.0.0.1"], "expected tcp/ADDRESS:PORT"),
        (["--listen", "tcp/127.0.0.1:70000"], "expected tcp/ADDRESS:PORT"),
        (["--listen", "tcp/127.0.0.1:0"], "expected tcp/ADDRESS:PORT"),
        # a documentation address (RFC 5737): bound locally for the check, nothing is sent
        (["--listen", "tcp/192.0.2.1:7447"], "cannot listen there on this machine"),
    ],
)
def test_bad_input_is_refused_before_anything_starts(tmp_path, args, reason):
    result = subprocess.run(
        flowswarm("demo", "--rerun", "off", "--quiet", "--out", str(tmp_path / "run"), *args),
        env=environment(), capture_output=True, text=True, timeout=60,
    )
    assert result.returncode == 2
    assert reason in result.stderr
    assert "Traceback" not in result.stderr
    assert not (tmp_path / "run" / "world.log").exists()


def test_a_listen_port_in_use_is_refused_before_anything_starts(tmp_path):
    import socket

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen(1)
        port = taken.getsockname()[1]
        result = subprocess.run(
            flowswarm("demo", "--rerun", "off", "--quiet", "--out", str(tmp_path / "run"),
                      "--listen", f"tcp/127.0.0.1:{port}"),
            env=environment(), capture_output=True, text=True, timeout=60,
        )
    assert result.returncode == 2
    assert f"--listen tcp/127.0.0.1:{port}: cannot listen there on this machine" in result.stderr
    assert "in use" in result.stderr
    assert not (tmp_path / "run" / "world.log").exists()


def test_world_names_the_agents_that_never_joined(tmp_path):
    result = subprocess.run(
        flowswarm("world", "--agents", "3", "--quiet", "--out", str(tmp_path / "w"),
                  "--set", "runtime.join_timeout=1", "--set", "topology.offsets=[-1, 1]",
                  "--set", f"runtime.run_id=lonely-{tmp_path.name}"),
        env=environment(), capture_output=True, text=True, timeout=60,
    )
    assert result.returncode == 3
    assert "agents [0, 1, 2] did not announce themselves" in result.stderr


def test_agent_refuses_an_id_outside_the_swarm():
    result = subprocess.run(
        flowswarm("agent", "--id", "12", "--scenario", "fig2"),
        env=environment(), capture_output=True, text=True, timeout=60,
    )
    assert result.returncode == 2
    assert "--id must be in [0, 11], got 12" in result.stderr


def test_the_launcher_acts_on_the_newest_truth_it_has():
    """A launcher that fell behind the world's truth stream acts on the newest
    well-formed message (so a crash is carried out at the time the world has
    reached), skipping older ones and anything malformed after it."""
    from agent import codec
    from agent.codec import TruthMessage
    from agent.transport import Endpoints, Inbox, open_session
    from simworld.launcher import newest_truth

    shapes = codec.Shapes(1, 1, 2, 1)
    inbox = Inbox(capacity=64)

    def truth(step: int) -> bytes:
        return TruthMessage(step, step * 0.01, np.zeros(2, complex), np.zeros(2),
                            np.zeros(2, complex)).encode()

    with open_session(Endpoints(listen=("tcp/127.0.0.1:0",))) as session:
        subscriber = session.declare_subscriber("flowswarm-test/truth", inbox.callback)
        assert newest_truth(inbox, shapes) is None  # nothing came within 0.1 s
        for payload in (truth(100), truth(300), truth(500), b"\xc1 not msgpack"):
            session.put("flowswarm-test/truth", payload)
        deadline = time.monotonic() + 5
        message = None
        while message is None and time.monotonic() < deadline:
            time.sleep(0.2)  # all four are waiting by then
            message = newest_truth(inbox, shapes)
        assert message is not None and message.step == 500
        assert message.t == pytest.approx(5.0)
        assert inbox.drain() == []
        subscriber.undeclare()


@pytest.mark.slow
def test_a_crashed_agent_is_restarted_and_rejoins(tmp_path):
    """faults.crashes: the launcher kills agent 2 at t=3 s and starts it again at t=5 s;
    the others stop waiting for it while it is gone, the run completes, and the
    restarted agent's estimate comes back towards the others'."""
    result = subprocess.run(
        flowswarm("demo", "--rerun", "off", "--agents", "6", "--duration", "20", "--quiet",
                  "--out", str(tmp_path / "run"), "--set",
                  "faults.crashes=[{agent = 2, at = 3.0, restart = 5.0}]"),
        env=environment(), capture_output=True, text=True, timeout=180,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    # the launcher acts on the world's truth stream (best effort), so under CPU load it
    # may act a little late; it reports the time it acted at
    killed = re.search(r"killed agent 2 at t=([0-9.]+) s", result.stderr)
    restarted = re.search(r"restarted agent 2 at t=([0-9.]+) s", result.stderr)
    assert killed and restarted, result.stderr[-2000:]
    assert 3.0 <= float(killed.group(1)) < 5.0
    assert 5.0 <= float(restarted.group(1)) < 10.0
    world_log = (tmp_path / "run" / "world.log").read_text()
    assert "agent 2 is gone" in world_log and "agent 2 joined again" in world_log
    assert "neighbour 2 restarted" in (tmp_path / "run" / "agent-1.log").read_text()
    assert "as a restarted process" in (tmp_path / "run" / "agent-2.log").read_text()
    assert "restarted process" not in (tmp_path / "run" / "agent-1.log").read_text()
    series = np.load(tmp_path / "run" / "timeseries.npz")
    t, estimates = series["t"], series["estimates"]
    others = np.delete(estimates, 2, axis=1).mean(axis=1)
    distance = np.sqrt(np.mean(np.abs(estimates[:, 2] - others) ** 2, axis=1))
    after = t > 5.5
    # its estimate heads back (with the PI consensus it lacks what it missed, so it
    # does not return to the others exactly in 15 s)
    assert distance[-1] < 0.5 * distance[after].max()


@pytest.mark.slow
def test_the_launcher_says_when_the_viewer_did_not_finish(tmp_path, monkeypatch, capsys):
    """A viewer peer starved of CPU (lowest priority, busy machine) gets more time when it
    writes the recording, and the launcher says when it had to stop it anyway."""
    import sys

    from simworld import launcher
    from simworld.processes import Child

    monkeypatch.setattr(launcher, "VIEWER_GRACE", 0.5)
    monkeypatch.setattr(launcher, "VIEWER_SAVE_GRACE", 5.0)
    saving = launcher.Viewer(("--rerun", "save", "x.rrd"), True, "save: x.rrd")
    serving = launcher.Viewer(("--rerun", "serve"), False, "serve")

    def viewer(code: str) -> Child:
        argv = [sys.executable, "-c", code]
        return Child("viz", subprocess.Popen(argv), tmp_path / "viz.log", argv)

    quick = viewer("pass")
    launcher.wait_for_viewer(quick, saving, tmp_path)
    assert capsys.readouterr().err == ""

    slow_but_in_time = viewer("import time; time.sleep(1.0)")  # needs the save grace
    launcher.wait_for_viewer(slow_but_in_time, saving, tmp_path)
    err = capsys.readouterr().err
    assert "still writing" in err and "stopped the viewer" not in err

    stuck = viewer("import time; time.sleep(30)")
    try:
        launcher.wait_for_viewer(stuck, saving, tmp_path)
        err = capsys.readouterr().err
        assert "stopped the viewer, which had not finished 5.5 s after the run" in err
        assert "its recording may be incomplete" in err
        launcher.wait_for_viewer(stuck, serving, tmp_path)  # no file to wait for
        err = capsys.readouterr().err
        assert "still writing" not in err and "may be incomplete" not in err
    finally:
        stuck.process.kill()
        stuck.process.wait()

    failed = viewer("raise SystemExit(3)")
    (tmp_path / "viz.log").write_text("flowswarm viz: error: no display\n")
    launcher.wait_for_viewer(failed, serving, tmp_path)
    assert "the viewer exited with 3: flowswarm viz: error: no display" in capsys.readouterr().err


def test_log_options_reach_every_process_of_the_demo(tmp_path):
    out = tmp_path / "run"
    result = subprocess.run(
        flowswarm("demo", "--rerun", "off", "--agents", "3", "--duration", "1", "--quiet",
                  "--log-format", "json", "--log-level", "debug", "--out", str(out)),
        env=environment(), capture_output=True, text=True, timeout=120,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    text_line = re.compile(r"^\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d+ flowswarm")
    for name in ("world.log", "agent-0.log", "agent-2.log"):
        lines = (out / name).read_text().splitlines()
        records = [json.loads(line) for line in lines if line.startswith("{")]
        assert records, f"{name} has no JSON log line"
        assert {"time", "logger", "level", "message"} <= set(records[0])
        assert not [line for line in lines if text_line.match(line)], name
