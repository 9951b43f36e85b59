"""Files canloop writes have the ordinary mode, 0666 minus the umask (canloop.files), whichever writer made them."""

from __future__ import annotations

import stat
import subprocess
import sys

import pytest

CHILD = r"""
import os, sys
from pathlib import Path
os.umask(int(sys.argv[2], 8))
from canloop.files import file_mode, umask
from canloop.realtime.rundir import write_json
from canloop.recording.mcapfile import Recorder, read_recording
from canloop.analysis.replay import export_candump
d = Path(sys.argv[1])
write_json(d / "config.json", {"a": 1})
with Recorder(d / "r.mcap", {}) as rec:
    pass
export_candump(read_recording(d / "r.mcap"), d / "candump.log")
print(oct(umask()), oct(file_mode()))
"""


@pytest.mark.parametrize("mask, expected", [("022", 0o644), ("027", 0o640), ("077", 0o600)])
def test_every_writer_gives_0666_minus_the_umask(tmp_path, mask, expected):
    out = subprocess.run([sys.executable, "-c", CHILD, str(tmp_path), mask], capture_output=True, text=True,
                         timeout=60, check=True).stdout.split()
    assert out == [oct(int(mask, 8)), oct(expected)]  # the umask is read without being changed
    for name in ("config.json", "r.mcap", "candump.log"):
        assert stat.S_IMODE((tmp_path / name).stat().st_mode) == expected, name
    assert not list(tmp_path.glob(".*.tmp"))  # the atomic writers' temporary files are gone
