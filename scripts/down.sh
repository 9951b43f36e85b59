#!/usr/bin/env bash
# Stop running canloop runs started by scripts/up.sh (or `canloop run`).
#
#   scripts/down.sh [RUN_DIR ...]
#
# Default: every run under runs/ (or $CANLOOP_RUNS_DIR) whose canloop.pid says it is up. The launcher gets
# SIGTERM and stops its nodes in order (the recording is closed and complete); if it is gone or does not stop
# within 15 s, the nodes' process group gets SIGTERM, then SIGKILL.
set -uo pipefail
case "${1:-}" in
    -h|--help)
        sed -n '2,8p' "${BASH_SOURCE[0]}" | sed 's/^# \{0,1\}//'
        exit 0
        ;;
    -*)
        echo "down.sh: unknown option '$1' (usage: scripts/down.sh [RUN_DIR ...]; --help)" >&2
        exit 2
        ;;
esac
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
runs="${CANLOOP_RUNS_DIR:-$root/runs}"
if [ "$#" -gt 0 ]; then
    dirs=("$@")
else
    dirs=()
    for pidfile in "$runs"/*/canloop.pid; do
        [ -e "$pidfile" ] && dirs+=("$(dirname "$pidfile")")
    done
fi
if [ "${#dirs[@]}" -eq 0 ]; then
    echo "canloop: no run is up (no canloop.pid under $runs)"
    exit 0
fi

is_canloop() {  # pid still names a canloop process (not a recycled pid)
    [ -r "/proc/$1/cmdline" ] && tr '\0' ' ' < "/proc/$1/cmdline" | grep -q canloop
}

status=0
for dir in "${dirs[@]}"; do
    pidfile="$dir/canloop.pid"
    if [ ! -f "$pidfile" ]; then
        echo "canloop: $dir: no canloop.pid (not running, or not a run directory)" >&2
        status=1
        continue
    fi
    read -r pid pgid < "$pidfile" || true
    if [ -n "${pid:-}" ] && is_canloop "$pid"; then
        echo "canloop: stopping run $dir (launcher pid $pid)"
        kill -TERM "$pid" 2>/dev/null
        for _ in $(seq 150); do
            is_canloop "$pid" || break
            sleep 0.1
        done
        if is_canloop "$pid"; then
            echo "canloop: launcher $pid did not stop within 15 s: SIGKILL" >&2
            kill -KILL "$pid" 2>/dev/null
        fi
    fi
    if [ -n "${pgid:-}" ] && kill -0 -- "-$pgid" 2>/dev/null; then
        echo "canloop: nodes of $dir still running (process group $pgid): SIGTERM, then SIGKILL"
        kill -TERM -- "-$pgid" 2>/dev/null
        sleep 2
        kill -KILL -- "-$pgid" 2>/dev/null
    fi
    rm -f "$pidfile"
done
exit "$status"
