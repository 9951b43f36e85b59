"""``canloop faults``: run the fault campaign and print what was injected, detected and survived.

The scenarios, their columns and the exact meaning of "survived" are defined in :mod:`canloop.faults.campaign`. The
virtual-time scenarios run by default (about a second in all); ``--processes`` adds the real-process ones
(node SIGKILL with and without ``--restart``, an intruder process against the running loop), which take
seconds each.
"""

from __future__ import annotations

from ._common import add_experiment_arguments, loop_experiment_fields, print_json

HELP = "fault campaign: frame loss, duplicates, reordering, corruption, babbling node, intruders, watchdog"


def add_arguments(p) -> None:
    add_experiment_arguments(p, duration=False)  # every scenario's model, delay sequence and seed
    p.add_argument("--only", metavar="NAME", action="append",
                   help="run only this scenario (repeatable; see --list)")
    p.add_argument("--list", action="store_true", help="list the scenarios and exit")
    p.add_argument("--processes", action="store_true",
                   help="also run the real-process scenarios (node SIGKILL, --restart, intruder process; slow)")
    p.add_argument("--speed", type=float, default=None, metavar="S",
                   help="with --processes: run the processes S times faster than real time (default 10)")
    p.add_argument("--bus", metavar="SPEC", default=None,
                   help="with --processes: the bus of the process runs, e.g. socketcan:vcan0 (default: udp_multicast, "
                        "hop limit 0, on a free port per scenario)")
    p.add_argument("--no-acknowledge", dest="acknowledge", action="store_false",
                   help="run the paper's loop, whose actuator does not acknowledge its writes (default: the "
                        "supervised loop, with acknowledged inputs: canloop.nodes.controller)")
    p.add_argument("--json", action="store_true", help="print one JSON document")


def run(args) -> int:
    import math

    from canloop.config.delays import parse_delay
    from canloop.errors import InputError
    from canloop.config.experiment import ExperimentConfig
    from canloop.faults.campaign import SCENARIOS, render_table, run_campaign
    from canloop.faults.processes import PROCESS_SCENARIOS

    known = [s.name for s in SCENARIOS]
    process_known = [s.name for s in PROCESS_SCENARIOS]
    if args.list:
        for s in SCENARIOS:
            print(f"{s.name:24} {s.description}")
        for s in PROCESS_SCENARIOS:
            print(f"{s.name:24} {s.description} (--processes)")
        return 0
    for name in args.only or ():
        if name in process_known and not args.processes:
            raise InputError(f"--only {name!r}: a real-process scenario; add --processes")
        if name not in known + process_known:
            raise InputError(f"--only {name!r}: no such scenario (known: {', '.join(known + process_known)})")
    if args.speed is not None and not (math.isfinite(args.speed) and args.speed > 0):
        raise InputError(f"--speed {args.speed!r}: must be a finite number > 0")
    parse_delay(args.delay)
    base = ExperimentConfig(model=args.model, delay=args.delay, seed=args.seed, **loop_experiment_fields(args))
    options = {} if args.speed is None else {"speed": args.speed}
    if args.bus is not None:
        from canloop.busconf.config import load_bus_config

        if not args.processes:
            raise InputError("--bus is for the real-process scenarios: add --processes")
        bus = load_bus_config(args.bus)
        if bus.interface == "virtual":
            raise InputError(f"--bus {args.bus}: the virtual bus lives inside one process; the process scenarios "
                             "need udp_multicast or socketcan")
        from canloop.busconf.busio import open_bus

        open_bus(bus).shutdown()  # a missing interface is one line here, not a failed node later
        options["bus"] = bus.spec()
    from canloop.progress import TerminalProgress

    with TerminalProgress() as progress:  # on stderr, and only when it is a terminal
        doc = run_campaign(base, names=args.only, processes=args.processes, process_options=options,
                           progress=progress, acknowledge=args.acknowledge)
    if args.json:
        print_json(doc)
    else:
        print(render_table(doc))
    return 0 if doc["all_survived"] else 1
