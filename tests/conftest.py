"""Test-wide setup: Rerun's usage analytics are off for everything the tests start.

Rerun reads the setting from ``$XDG_CONFIG_HOME``; a private one, written by
``rerun analytics disable`` and checked with ``rerun analytics config``, is set
before any test runs, and every child process inherits it.
"""

from __future__ import annotations

import os

# one BLAS thread, as the flowswarm command sets (it must be set before numpy loads)
for _name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")

import json  # noqa: E402
import shutil  # noqa: E402
import subprocess  # noqa: E402
from pathlib import Path  # noqa: E402

import pytest  # noqa: E402


def _rerun_cli() -> str:
    import rerun_cli  # only locates the binary; does not import the SDK

    return str(Path(rerun_cli.__file__).parent / "rerun")


@pytest.fixture(scope="session", autouse=True)
def rerun_analytics_off(tmp_path_factory):
    """Private XDG dirs with Rerun analytics disabled, inherited by every child process."""
    saved = {name: os.environ.get(name) for name in ("XDG_CONFIG_HOME", "XDG_DATA_HOME")}
    config = tmp_path_factory.mktemp("rerun-config")
    data = tmp_path_factory.mktemp("rerun-data")
    os.environ["XDG_CONFIG_HOME"], os.environ["XDG_DATA_HOME"] = str(config), str(data)
    cli = _rerun_cli()
    subprocess.run([cli, "analytics", "disable"], check=True, capture_output=True, timeout=30)
    # the very first CLI run queues a usage event: drop it
    shutil.rmtree(data / "rerun" / "analytics", ignore_errors=True)
    shown = subprocess.run([cli, "analytics", "config"], check=True, capture_output=True,
                           text=True, timeout=30).stdout
    assert json.loads(shown)["analytics_enabled"] is False
    yield
    for name, value in saved.items():
        if value is None:
            os.environ.pop(name, None)
        else:
            os.environ[name] = value


