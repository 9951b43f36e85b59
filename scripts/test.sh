#!/usr/bin/env bash
# Run canloop's tests: bootstraps .venv (with the test extra) on a fresh clone, then pytest on this host, then the
# manual's build (mkdocs build --strict: a broken link or reference fails), then the SocketCAN tests in a guest with
# vcan0 when this host has no vcan0 (scripts/vcan-vm.sh; QEMU, set up once). The guest runs beside the host's
# pytest (most of the host's tests wait on real-time runs and subprocesses, not on the CPU), its output kept and
# shown when the host part has finished.
#   scripts/test.sh                  the whole suite: host and docs, the guest part beside them
#   scripts/test.sh [pytest args]    pytest on this host only, e.g. scripts/test.sh -k plant -x
# CANLOOP_GUEST=0 skips the guest part, CANLOOP_GUEST=1 runs it after a run with pytest arguments too.
# The whole suite runs on CANLOOP_TEST_WORKERS pytest-xdist workers (default 2; 0: in this process, one test at a
# time), whole files to a worker (most tests wait on real-time runs and subprocesses; a file's fixtures are built
# once). A run with pytest arguments runs in this process unless they ask for workers (-n).
# CANLOOP_GUEST_TIMEOUT (s, default 900) bounds the guest part. A test that fails in the guest fails the run; a
# guest that cannot be had here (no root to install it, no package archive, not x86_64 Linux) is skipped with
# the reason.
set -uo pipefail
case "${1:-}" in
    -h|--help)
        sed -n '2,15p' "${BASH_SOURCE[0]}" | sed 's/^# \{0,1\}//'
        exit 0
        ;;
esac
cd "$(dirname "$0")/.."
source scripts/_venv.sh test

guest="${CANLOOP_GUEST:-}"
[ -z "$guest" ] && { [ "$#" -eq 0 ] && guest=1 || guest=0; }
guest_pid=""
if [ "$guest" = 1 ] && [ ! -e /sys/class/net/vcan0 ]; then
    guest_log="$(mktemp)"
    trap '[ -n "$guest_pid" ] && kill "$guest_pid" 2>/dev/null; rm -f "$guest_log"' EXIT
    trap 'exit 130' INT
    trap 'exit 143' TERM
    scripts/vcan-vm.sh --timeout "${CANLOOP_GUEST_TIMEOUT:-900}" >"$guest_log" 2>&1 &
    guest_pid=$!
fi

workers=()
if [ "$#" -eq 0 ] && [ "${CANLOOP_TEST_WORKERS:-2}" != 0 ]; then
    workers=(-n "${CANLOOP_TEST_WORKERS:-2}" --dist loadfile)
fi
python -m pytest -q "${workers[@]}" "$@"
host_rc=$?
if [ "$#" -eq 0 ]; then
    site="$(mktemp -d)"
    if NO_MKDOCS_2_WARNING=1 python -m mkdocs build --strict --quiet --site-dir "$site"; then
        echo "canloop: the manual builds (mkdocs build --strict)" >&2
    else
        echo "canloop: the manual does NOT build (mkdocs build --strict failed; see above)" >&2
        [ "$host_rc" -eq 0 ] && host_rc=1
    fi
    rm -rf "$site"
fi

if [ "$guest" != 1 ]; then
    [ "$#" -eq 0 ] && echo "canloop: SocketCAN guest part skipped (CANLOOP_GUEST=$guest)" >&2
    exit "$host_rc"
fi
if [ -z "$guest_pid" ]; then
    echo "canloop: vcan0 exists on this host: the SocketCAN tests ran above; no guest needed" >&2
    exit "$host_rc"
fi
echo "canloop: SocketCAN tests in a guest with vcan0 (scripts/vcan-vm.sh; emulated CPU: behaviour, not timing), run beside the host's:" >&2
wait "$guest_pid"
guest_rc=$?
guest_pid=""
cat "$guest_log" >&2
case "$guest_rc" in
    0) echo "canloop: SocketCAN tests in the guest passed (its own time is on the vcan-vm line above)" >&2 ;;
    77) echo "canloop: SocketCAN tests skipped: the guest cannot be had here (the reason is above)" >&2
        exit "$host_rc" ;;
    *) echo "canloop: SocketCAN tests in the guest FAILED (exit status $guest_rc)" >&2 ;;
esac
[ "$host_rc" -ne 0 ] && exit "$host_rc"
exit "$guest_rc"
