"""Run directories: a run never mixes with an earlier one or with other files."""

from __future__ import annotations

import json

import pytest

from agent.errors import ConfigError
from flowswarm.cli import main
from simworld.rundir import MARKER, prepare_run_dir

SHORT = ["--agents", "3", "--duration", "1", "--quiet"]


def test_a_second_sim_into_a_sim_directory_moves_the_first_aside(tmp_path, capsys):
    out = tmp_path / "fig2"
    assert main(["sim", "--scenario", "fig2", *SHORT, "--seed", "1", "--out", str(out)]) == 0
    (out / "fig2a_trajectories.png").write_bytes(b"drawn from seed 1")
    capsys.readouterr()
    assert main(["sim", "--scenario", "fig2", *SHORT, "--seed", "2", "--out", str(out)]) == 0
    assert f"moved the earlier run in {out} to {out}.previous" in capsys.readouterr().err
    assert json.loads((out / "summary.json").read_text())["seed"] == 2
    assert not (out / "fig2a_trajectories.png").exists()  # nothing of seed 1 beside seed 2
    earlier = tmp_path / "fig2.previous"
    assert json.loads((earlier / "summary.json").read_text())["seed"] == 1
    assert (earlier / "fig2a_trajectories.png").exists()


def test_the_world_writes_into_the_directory_its_launcher_prepared_once(tmp_path):
    out = tmp_path / "demo"
    assert prepare_run_dir(out, "demo-1", for_world=True) is None
    (out / "world.log").write_text("the launcher's logs come first\n")
    # the world of that launcher takes the directory as it is, and claims it
    assert prepare_run_dir(out, "demo-1") is None
    assert (out / "world.log").exists() and (out / MARKER).read_text().split() == ["demo-1"]
    (out / "summary.json").write_text("{}")
    # any later run, with the same id or not, finds an earlier run and moves it aside
    assert prepare_run_dir(out, "demo-1") == f"moved the earlier run in {out} to {out}.previous"
    assert (tmp_path / "demo.previous" / "summary.json").exists()
    assert not (out / "summary.json").exists()


def test_a_directory_of_other_files_is_refused_and_left_alone(tmp_path):
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(ConfigError, match="not a flowswarm run's"):
        prepare_run_dir(tmp_path, "run")
    assert (tmp_path / "notes.txt").read_text() == "mine"
    with pytest.raises(ConfigError, match="not a directory"):
        prepare_run_dir(tmp_path / "notes.txt", "run")
