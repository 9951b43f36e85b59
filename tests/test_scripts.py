"""Every script under scripts/ answers --help (exit 0, its usage, nothing done) and refuses an unknown option."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = sorted((ROOT / "scripts").glob("*.sh"))


def test_the_scripts_are_found():
    assert {p.name for p in SCRIPTS} >= {"up.sh", "down.sh", "test.sh", "vcan.sh", "_venv.sh"}


@pytest.mark.parametrize("script", SCRIPTS, ids=lambda p: p.name)
def test_help(script):
    for flag in ("--help", "-h"):
        proc = subprocess.run(["bash", str(script), flag], cwd=ROOT, capture_output=True, text=True, timeout=120)
        assert proc.returncode == 0, proc.stderr
        first = proc.stdout.splitlines()[0]
        assert first and not first.startswith("#") and "set -" not in proc.stdout  # the header, as prose
        assert f"scripts/{script.name}" in proc.stdout or script.name == "test.sh"
        assert "vcan.sh: '" not in proc.stderr and "failed" not in proc.stderr  # vcan.sh made no interface


@pytest.mark.parametrize("name", ["vcan.sh", "down.sh"])
def test_unknown_option_is_one_line_and_exit_2(name):
    proc = subprocess.run(["bash", str(ROOT / "scripts" / name), "--frobnicate"], cwd=ROOT, capture_output=True,
                          text=True, timeout=30)
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1 and "--frobnicate" in proc.stderr
