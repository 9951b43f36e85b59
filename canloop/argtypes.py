"""Argument types for counts on a command line, shared by the command line and the rooms that add their own
command's arguments (``canloop diagnose``'s ``--workers``): one message for one mistake.

Contract: each returns the value or raises :class:`argparse.ArgumentTypeError` with the text and what it must be,
which argparse prints as one line with exit code 2.

May import: the standard library. Imported by: the command line, :mod:`canloop.diagnosis.diagnose`.
"""

from __future__ import annotations

import argparse


def nonnegative_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be >= 0")
    return v


def positive_int(text: str) -> int:
    v = nonnegative_int(text)
    if v == 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be >= 1")
    return v
