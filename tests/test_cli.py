"""Every command's --help works (argparse %-formats help strings: a stray % breaks it) and exits 0."""

import pytest
from harness import canloop

from canloop.cli.app import COMMANDS, main


@pytest.mark.parametrize("command", [None, *COMMANDS])
def test_help(command, capsys):
    argv = ["--help"] if command is None else [command, "--help"]
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: canloop")


def test_unknown_command_is_one_line_exit_2():
    proc = canloop("frobnicate")
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1 and "invalid choice" in proc.stderr
