"""The ``canloop`` command line (:mod:`.app`, one module per subcommand in :mod:`.commands`): a thin shell that
parses flags, calls the rooms below and prints. A user's mistake is one line and exit code 2.

May import: everything. Imported by: nothing but ``canloop.__main__`` and the ``canloop`` entry point.
"""
