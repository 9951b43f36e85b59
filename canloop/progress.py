"""Progress of a long command on the terminal: one line on stderr, redrawn in place, only when stderr is a terminal.

Long-running work (the paper's tables and their sensitivity, the fault campaign's process scenarios, the diagnosis
benchmark, sweeps) takes an optional ``progress`` callable and calls ``progress(label, done, total)`` as it goes;
:class:`TerminalProgress` is the one that draws. When stderr is not a terminal (a pipe, a file, CI) it draws
nothing at all, so logs and ``--json`` output hold only the results. Standard library only.
"""

from __future__ import annotations

import sys
import time
from typing import Callable, TextIO

#: the signature long work accepts: progress(label, done, total)
ProgressFn = Callable[[str, int, int], None]


def no_progress(label: str, done: int, total: int) -> None:
    """The default: report nothing."""


class TerminalProgress:
    """``label: done/total (pct %), elapsed s, about N s left``, redrawn at most every ``min_interval_s``."""

    def __init__(self, stream: TextIO | None = None, *, enabled: bool | None = None,
                 min_interval_s: float = 0.2) -> None:
        self.stream = stream if stream is not None else sys.stderr
        if enabled is None:
            isatty = getattr(self.stream, "isatty", None)
            enabled = bool(isatty and isatty())
        self.enabled = enabled
        self.min_interval_s = min_interval_s
        self._label: str | None = None
        self._started = time.monotonic()
        self._last_draw = 0.0
        self._drawn = False

    def __call__(self, label: str, done: int, total: int) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if label != self._label:
            self._label = label
            self._started = now
            self._last_draw = 0.0
        if done < total and now - self._last_draw < self.min_interval_s:
            return
        self._last_draw = now
        elapsed = now - self._started
        text = f"{label}: {done}/{total}"
        if total:
            text += f" ({100.0 * done / total:.0f} %)"
        text += f", {elapsed:.0f} s"
        if 0 < done < total:
            text += f", about {elapsed / done * (total - done):.0f} s left"
        self.stream.write("\r\x1b[K" + text)
        self.stream.flush()
        self._drawn = True

    def close(self) -> None:
        """Erase the line, so that what the command prints next starts clean."""
        if self.enabled and self._drawn:
            self.stream.write("\r\x1b[K")
            self.stream.flush()
            self._drawn = False

    def __enter__(self) -> "TerminalProgress":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
