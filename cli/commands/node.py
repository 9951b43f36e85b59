"""canloop node NAME --run-dir DIR: one process of a run (started by ``canloop run``; see canloop.realtime.launcher)."""

from __future__ import annotations

HELP = "run one node process of a launched run (plant, recorder, sensor, controller, actuator); used by canloop run"

NODE_NAMES = ("plant", "recorder", "sensor", "controller", "actuator")


def add_arguments(p) -> None:
    p.add_argument("name", choices=NODE_NAMES, help="which node")
    p.add_argument("--run-dir", required=True, metavar="DIR",
                   help="the run directory canloop run prepared (config.json, start.json, sockets)")


def run(args) -> int:
    from pathlib import Path

    from canloop.errors import InputError

    if not (Path(args.run_dir) / "config.json").is_file():
        raise InputError(f"--run-dir {args.run_dir}: no config.json there (start runs with canloop run or "
                         "scripts/up.sh; this command is one of the processes they start)")
    from canloop.realtime.node_main import run_node

    return run_node(args.name, args.run_dir)
