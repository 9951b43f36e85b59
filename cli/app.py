"""The ``canloop`` command line.

Each subcommand lives in its own module exposing ``HELP`` (one line), ``add_arguments(parser)`` and
``run(args) -> int``. Modules import only the standard library at top level, so ``canloop --help`` is instant; the
numerical stack is imported inside ``run``. A user's mistake (:class:`canloop.errors.InputError`, or a bad flag)
is one line on stderr and exit code 2, never a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from canloop import __version__
from canloop.errors import InputError, OneLineArgumentParser

# name -> module; the order is the order of ``canloop --help``.
COMMANDS = {
    "sim": "canloop.cli.commands.sim",
    "table": "canloop.cli.commands.table",
    "sweep": "canloop.cli.commands.sweep",
    "sequences": "canloop.cli.commands.sequences",
    "replay": "canloop.analysis.replay",
    "bus": "canloop.cli.commands.bus",
    "dump": "canloop.cli.commands.dump",
    "run": "canloop.cli.commands.run",
    "node": "canloop.cli.commands.node",
    "compare": "canloop.analysis.compare",
    "diagnose": "canloop.diagnosis.diagnose",
    "faults": "canloop.cli.commands.faults",
    "cost": "canloop.cli.commands.cost",
    "network": "canloop.cli.commands.network",
    "optimum": "canloop.cli.commands.optimum",
    "examples": "canloop.cli.commands.examples",
}


def docs_pointer() -> str:
    """Where the documentation is, for ``canloop --help``: docs/ in the repository, and the Documentation URL of
    the installed package's metadata (pyproject.toml's ``[project.urls]``) when canloop is installed."""
    where = "docs: docs/ in the canloop repository (README.md, then the pages; `mkdocs build` makes the site)"
    try:
        from importlib.metadata import PackageNotFoundError, metadata

        urls = dict(u.split(", ", 1) for u in (metadata("canloop").get_all("Project-URL") or []) if ", " in u)
    except (ImportError, PackageNotFoundError):  # run from a checkout that was never installed
        urls = {}
    if "Documentation" in urls:
        where += f"; installed: {urls['Documentation']}"
    return where + ". Example files to edit: canloop examples DIR."


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The command line's parser; with ``only`` (a command's name) that command's alone: a command's module
    imports what its arguments need, and a run of one command need not pay for the others' (nor for the
    installed metadata the top-level help's epilog reads)."""
    parser = OneLineArgumentParser(
        prog="canloop",
        description="Distributed adaptive control over CAN: the seed paper's loop in virtual time and as real "
        "processes, with recording, replay and diagnosis.",
        epilog=None if only else docs_pointer(),
    )
    parser.add_argument("--version", action="version", version=f"canloop {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=OneLineArgumentParser)
    sub.required = True
    for name, module_name in COMMANDS.items():
        if only is not None and name != only:
            continue
        module = importlib.import_module(module_name)
        p = sub.add_parser(name, help=module.HELP, description=module.HELP)
        module.add_arguments(p)
        p.set_defaults(_run=module.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    # one BLAS thread unless the caller chose (set before numpy is imported, inherited by the node processes and
    # the Dask workers): canloop's matrices are at most a few hundred rows square, and on busy cores OpenBLAS's
    # idle threads spin against the working one (canloop/blas.py has the figures)
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    given = sys.argv[1:] if argv is None else argv
    parser = build_parser(only=given[0] if given and given[0] in COMMANDS else None)
    args = parser.parse_args(argv)
    try:
        return int(args._run(args) or 0)
    except InputError as err:
        sys.stderr.write(f"canloop {args.command}: error: {err}\n")
        return 2
    except BrokenPipeError:  # `canloop dump | head`
        return 0
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
