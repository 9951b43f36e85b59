"""One module per ``canloop`` subcommand: ``HELP``, ``add_arguments(parser)``, ``run(args) -> int``."""
