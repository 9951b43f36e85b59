"""``canloop bus``: print the resolved bus configuration and where each value came from."""

from __future__ import annotations

import json
import sys

HELP = "show the resolved CAN bus configuration (flags > CAN_* environment > busconf/bus.toml > defaults)"


def add_arguments(parser) -> None:
    from canloop.busconf.config import add_bus_arguments

    add_bus_arguments(parser)
    parser.add_argument("--json", action="store_true", help="one JSON document on stdout")
    parser.add_argument("--probe", action="store_true",
                        help="also open the bus once and report what the socket says (hop limit on udp_multicast)")


def run(args) -> int:
    from canloop.busconf.config import config_from_args

    from canloop.realtime.launcher import live_runs

    config = config_from_args(args)
    doc = config.to_json()
    doc["spec"] = config.spec()
    if config.per_run("probe") is not config:
        doc["per_run"] = ("canloop run / scripts/up.sh give each run a udp_multicast group and port of its own "
                          "(printed when it starts); the processes of one run use that bus")
    doc["live_runs"] = [{"run_dir": str(path), "bus": spec} for path, spec in live_runs()]
    if args.probe:
        from canloop.busconf.busio import multicast_hops, open_bus, receive_buffer_bytes

        bus = open_bus(config)
        try:
            probe = {"opened": True, "state": str(getattr(bus, "state", ""))}
            if config.interface == "udp_multicast":
                probe["multicast_hops"] = multicast_hops(bus)
                probe["receive_buffer_bytes"] = receive_buffer_bytes(bus)
        finally:
            bus.shutdown()
        doc["probe"] = probe
    if args.json:
        json.dump(doc, sys.stdout, indent=2)
        sys.stdout.write("\n")
        return 0
    src = doc["source"]
    lines = [
        f"interface  {doc['interface']:<42} ({src['interface']})",
        f"channel    {doc['channel']:<42} ({src['channel']})",
        f"bitrate    {doc['bitrate']:<42} ({src['bitrate']})",
    ]
    for key, value in doc["options"].items():
        lines.append(f"option     {key + '=' + str(value):<42} ({src['options.' + key]})")
    lines.append(f"spec       {doc['spec']}")
    for key, value in doc.get("probe", {}).items():
        lines.append(f"probe      {key}={value}")
    if "per_run" in doc:
        lines.append(f"runs       {doc['per_run']}")
    for live in doc["live_runs"]:
        lines.append(f"live run   {live['run_dir']}: --bus '{live['bus']}'")
    print("\n".join(lines))
    return 0
