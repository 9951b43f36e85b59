"""Progress lines (canloop.progress): drawn on a terminal, nothing at all otherwise; wired into the long commands."""

from __future__ import annotations

import io
import os
import pty

from harness import start_canloop

from canloop.progress import TerminalProgress


class FakeTerminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_a_terminal_gets_one_line_redrawn_and_erased_a_pipe_gets_nothing():
    tty = FakeTerminal()
    with TerminalProgress(tty, min_interval_s=0.0) as progress:
        for done in range(5):
            progress("cases", done, 4 if done < 5 else 4)
    text = tty.getvalue()
    assert text.count("\r\x1b[K") == 6  # five draws and the final erase
    assert "cases: 2/4 (50 %)" in text and "about" in text and "\n" not in text
    assert text.endswith("\r\x1b[K")  # what the command prints next starts on a clean line
    pipe = io.StringIO()
    with TerminalProgress(pipe, min_interval_s=0.0) as progress:
        progress("cases", 1, 4)
    assert pipe.getvalue() == ""


def test_faults_shows_progress_on_a_terminal_only(tmp_path):
    # on a pseudo-terminal: the progress lines are on stderr, the results on stdout as without one (the piped case,
    # nothing at all on stderr, is the TerminalProgress test above)
    master, slave = pty.openpty()
    proc = start_canloop("faults", "--only", "loss-10pct", "--only", "duplicates-20pct", "--only", "saturation",
                         stderr=slave)
    os.close(slave)
    out, _ = proc.communicate(timeout=300)
    chunks = []
    while True:
        try:
            data = os.read(master, 65536)
        except OSError:
            break
        if not data:
            break
        chunks.append(data)
    os.close(master)
    err = b"".join(chunks).decode()
    assert proc.returncode == 0
    assert "fault scenarios: 0/3 (0 %)" in err and "fault scenarios: 3/3 (100 %)" in err
    assert err.endswith("\r\x1b[K")
    assert "loss-10pct" in out and "\x1b" not in out
