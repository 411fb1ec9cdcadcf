"""Run directories: one run each, never two runs mixed.

A run writes ``summary.json``, ``timeseries.npz``, ``run.toml`` and one log
per process into its ``--out`` directory. A directory that already holds an
earlier run is moved aside as a whole to ``OUT.previous`` (an older
``OUT.previous`` is removed), and the process says so; a directory that holds
anything else is refused rather than mixed with. The launcher marks the
directory it prepared for its world (:data:`MARKER`: the run id and "prepared"),
so the world it starts writes into it as it is, and claims it; any other run
into it later finds an earlier run there and moves it aside.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

from agent.errors import ConfigError

#: Names a flowswarm run writes; a directory holding only these is a run directory.
RUN_FILES = ("summary.json", "timeseries.npz", "run.toml", "recording.rrd", ".flowswarm-run",
             "world.endpoints", "credentials")  # the demo's certificates with roles on
MARKER = ".flowswarm-run"


def _is_run_dir(path: Path) -> bool:
    names = {p.name for p in path.iterdir()}
    return bool(names & set(RUN_FILES)) and all(
        name in RUN_FILES or name.endswith((".log", ".png", ".npz", ".json", ".tmp"))
        for name in names)


#: The marker's second word while the directory waits for the world the launcher starts.
PREPARED = "prepared"


def prepare_run_dir(out: Path, run_id: str, *, for_world: bool = False) -> str | None:
    """Make ``out`` an empty run directory for run ``run_id``; returns what was done, if notable.

    ``for_world``: the launcher prepares the directory for the world it starts
    (its logs go there first). A directory so prepared for this same run (its
    :data:`MARKER` reads ``run_id prepared``) is used as it is, once: the world
    claims it, so a later run into it moves this one aside.

    Raises
    ------
    ConfigError
        ``out`` is a file, or a directory holding things that are not a run's.
    """
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out} exists and is not a directory")
    note = None
    if out.is_dir() and any(out.iterdir()):
        marker = out / MARKER
        if marker.exists() and marker.read_text().split() == [run_id, PREPARED]:
            if not for_world:
                marker.write_text(run_id + "\n")  # claimed: the next run moves this one aside
            return None
        if not _is_run_dir(out):
            raise ConfigError(
                f"--out {out} holds files that are not a flowswarm run's; choose another "
                "directory (a run never mixes its outputs with other files)")
        aside = out.with_name(out.name + ".previous")
        if aside.exists():
            shutil.rmtree(aside)
        out.rename(aside)
        note = f"moved the earlier run in {out} to {aside}"
    out.mkdir(parents=True, exist_ok=True)
    (out / MARKER).write_text(f"{run_id} {PREPARED}\n" if for_world else run_id + "\n")
    return note


def write_atomically(path: Path, text: str) -> None:
    """Write ``path`` whole or not at all: other processes may be reading it."""
    temporary = path.with_name(path.name + ".tmp")
    temporary.write_text(text)
    os.replace(temporary, path)
