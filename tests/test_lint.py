"""The code passes the project's ruff rules (pyproject: E, F, I, UP)."""

import shutil
import subprocess
import sys
from pathlib import Path

import pytest


def test_ruff_check():
    ruff = shutil.which("ruff")
    cmd = [ruff, "check", "."] if ruff else [sys.executable, "-m", "ruff", "check", "."]
    r = subprocess.run(cmd, cwd=Path(__file__).parents[1], capture_output=True, text=True)
    if r.returncode != 0 and "No module named ruff" in r.stderr:
        pytest.fail("ruff is a test dependency: pip install -e '.[test]'")
    assert r.returncode == 0, r.stdout[-3000:]
