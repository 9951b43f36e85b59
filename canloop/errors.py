"""The one exception type for a user's mistake.

Anything a user can get wrong (a delay spec, a CSV column, a config key, a truncated recording) raises
:class:`InputError` with a message that says what is wrong, where, and what would be accepted. The command line
turns it into one line on stderr and exit code 2; it is never shown as a traceback.
"""


class InputError(ValueError):
    """Bad user input. ``str(err)`` is the one line shown to the user."""
