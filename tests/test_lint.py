"""The code base stays ruff clean (the house rule), checked with the project's settings."""

from __future__ import annotations

import shutil
import subprocess
import sys

import pytest

from tests.helpers import REPO


def test_ruff_is_clean():
    ruff = shutil.which("ruff") or str(REPO / ".venv" / "bin" / "ruff")
    try:
        result = subprocess.run(
            [ruff, "check", "."], cwd=REPO, capture_output=True, text=True, timeout=120
        )
    except FileNotFoundError:
        result = subprocess.run(
            [sys.executable, "-m", "ruff", "check", "."], cwd=REPO, capture_output=True,
            text=True, timeout=120,
        )
        if "No module named ruff" in result.stderr:
            pytest.skip("ruff is not installed (pip install -e '.[dev]')")
    assert result.returncode == 0, result.stdout[-4000:]
