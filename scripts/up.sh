#!/usr/bin/env bash
# Run canloop's distributed loop: plant, sensor, controller, actuator and the recorder as five OS processes
# over CAN, then print the ISE and the recording's path.
#
#   scripts/up.sh [--model 1|2] [--delay SPEC] [--seed N] [--duration S] [--speed S] [--bus BUS]
#                 [--record FILE.mcap] [--live [PORT]] [any other `canloop run` flag, see `canloop run --help`]
#
# --live [PORT] serves the running loop to Foxglove (ws://127.0.0.1:PORT, default 8765; docs/foxglove-layout.json).
# Defaults: model 2, rd100, seed 0, 40 s, speed 1, the bus `canloop bus` resolves (SocketCAN vcan0 when it
# exists, else udp_multicast confined to this host), a recording under runs/ (ignored by git).
# Bootstraps .venv on a fresh clone. Ctrl-C (or scripts/down.sh from another terminal) stops every process
# cleanly: SIGTERM, then SIGKILL after a grace period; no process outlives the run. A node that dies is named,
# with its exit code or signal, the rest are stopped, and what was recorded stays readable.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
case "${1:-}" in
    -h|--help)
        sed -n '2,13p' "${BASH_SOURCE[0]}" | sed 's/^# \{0,1\}//'
        echo
        echo "All flags (canloop run --help):"
        source "$root/scripts/_venv.sh" ""
        exec canloop run --help
        ;;
esac
source "$root/scripts/_venv.sh" ""
export CANLOOP_RUNS_DIR="${CANLOOP_RUNS_DIR:-$root/runs}"
# exec: the launcher is this process, in the terminal's foreground group, so Ctrl-C reaches it (and only it:
# the nodes run in their own process group and are stopped by the launcher, in order)
exec canloop run "$@"
