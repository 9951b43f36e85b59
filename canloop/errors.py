"""The one exception type for a user's mistake.

Anything a user can get wrong (a delay spec, a CSV column, a config key, a truncated recording) raises
:class:`InputError` with a message that says what is wrong, where, and what would be accepted. The command line
turns it into one line on stderr and exit code 2; it is never shown as a traceback.
"""

import argparse


class InputError(ValueError):
    """Bad user input. ``str(err)`` is the one line shown to the user."""


class OneLineArgumentParser(argparse.ArgumentParser):
    """argparse, but a usage error is one line (what and where) and exit code 2: the rule above, applied to
    flags. Used by ``canloop`` and by every ``python -m canloop...`` entry point."""

    def error(self, message: str) -> None:  # type: ignore[override]
        import sys

        sys.stderr.write(f"{self.prog}: error: {message} (see {self.prog} --help)\n")
        raise SystemExit(2)
