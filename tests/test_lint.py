"""The code base stays ruff clean (the house rule), checked with the project's settings, and
the packages checked by a type checker stay clean under it."""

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


#: Packages ``mypy --strict`` passes on (docs/extending.md).
STRICT = ("agent", "topologies")


def test_mypy_strict_passes_on_the_typed_packages():
    result = subprocess.run(
        [sys.executable, "-m", "mypy", "--strict", "--no-incremental", "--follow-imports=silent",
         *STRICT], cwd=REPO,
        capture_output=True, text=True, timeout=300,
    )
    assert result.returncode == 0, result.stdout[-4000:] + result.stderr[-2000:]
