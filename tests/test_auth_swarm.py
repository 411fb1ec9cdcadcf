"""Authenticated mode, end to end: the swarm runs; a peer without credentials gets nothing."""

from __future__ import annotations

import subprocess
import threading
import time

import pytest

from agent.auth import write_dictionary
from agent.keys import Keys
from agent.transport import Endpoints, Inbox, open_session
from tests.helpers import environment, flowswarm, free_port, kill_tree

pytestmark = [pytest.mark.processes, pytest.mark.slow]

USERS = {"world": "w-secret", "fleet": "f-secret"}


def test_authenticated_swarm_runs_and_an_outsider_hears_nothing(tmp_path):
    dictionary = tmp_path / "swarm.users"
    write_dictionary(dictionary, USERS)
    port = free_port()
    run_id = f"auth-{port}"
    listen = f"tcp/127.0.0.1:{port}"
    process = subprocess.Popen(
        flowswarm(
            "demo", "--rerun", "off", "--agents", "4", "--duration", "3", "--quiet",
            "--listen", listen,
            "--out", str(tmp_path / "run"), "--set", "topology.offsets=[-1, 1]",
            "--set", f"runtime.run_id={run_id}",
            "--set", "auth.user=fleet", "--set", "auth.password=f-secret",
            "--set", f"auth.dictionary_file={dictionary}",
        ),
        env=environment(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    inbox = Inbox()
    stop = threading.Event()
    connected = []

    def outsider() -> None:
        # no credentials: the authenticated peers refuse the session
        with open_session(Endpoints(connect=(listen,))) as session:
            subscriber = session.declare_subscriber(Keys(f"flowswarm/{run_id}").all,
                                                    inbox.callback)
            publisher = session.declare_publisher(f"flowswarm/{run_id}/world/control")
            while not stop.wait(0.2):
                connected.append(len(list(session.info.peers_zid())))
                publisher.put(b"garbage from an outsider")
            subscriber.undeclare()

    thread = threading.Thread(target=outsider, daemon=True)
    time.sleep(0.5)
    thread.start()
    try:
        _, stderr = process.communicate(timeout=180)
    except subprocess.TimeoutExpired:
        kill_tree(process)
        raise
    finally:
        stop.set()
        thread.join(10)
    assert process.returncode == 0, stderr[-2000:]
    # the outsider hears only itself (a session delivers its own puts locally)
    heard = [(key, payload) for key, payload in inbox.drain()
             if payload != b"garbage from an outsider"]
    assert heard == []
    assert connected and max(connected) == 0
    summary = (tmp_path / "run" / "summary.json").read_text()
    assert '"rejected": 0' in summary
