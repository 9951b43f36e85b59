#!/usr/bin/env bash
# Create the virtual SocketCAN interface vcan0 (or the one named in $1), so that canloop's default bus becomes
# socketcan:vcan0 and plain `candump vcan0` shows the loop.
#   scripts/vcan.sh [IFACE]        create and bring up IFACE (default vcan0)
#   scripts/vcan.sh --down [IFACE] remove it again
# Needs root (or CAP_NET_ADMIN) and a kernel with the vcan module; says which is missing when it cannot.
set -euo pipefail

case "${1:-}" in
    -h|--help)
        sed -n '2,6p' "${BASH_SOURCE[0]}" | sed 's/^# \{0,1\}//'
        exit 0
        ;;
    -*)
        if [[ "$1" != "--down" ]]; then
            echo "vcan.sh: unknown option '$1' (accepted: --down, --help)" >&2; exit 2
        fi
        ;;
esac
down=0
if [[ "${1:-}" == "--down" ]]; then down=1; shift; fi
iface="${1:-vcan0}"
if [[ ! "$iface" =~ ^[A-Za-z0-9_.-]{1,15}$ ]]; then
    echo "vcan.sh: '$iface' is not a network interface name (1-15 letters, digits, _ . -)" >&2; exit 2
fi
sudo=""
if [[ "$(id -u)" != 0 ]]; then
    if command -v sudo >/dev/null 2>&1; then sudo="sudo"; else
        echo "vcan.sh: needs root (or CAP_NET_ADMIN) to add $iface, and sudo is not installed" >&2; exit 1
    fi
fi
if ! command -v ip >/dev/null 2>&1; then
    echo "vcan.sh: the 'ip' command (iproute2) is missing: apt-get install iproute2" >&2; exit 1
fi

if (( down )); then
    if [[ -e "/sys/class/net/$iface" ]]; then $sudo ip link delete dev "$iface"; echo "vcan.sh: removed $iface"
    else echo "vcan.sh: $iface does not exist, nothing to remove"; fi
    exit 0
fi

if [[ -e "/sys/class/net/$iface" ]]; then
    $sudo ip link set up "$iface"
    echo "vcan.sh: $iface already exists and is up"; exit 0
fi
why=""
if [[ ! -d /sys/module/vcan ]]; then
    if ! command -v modprobe >/dev/null 2>&1; then
        why="modprobe is not installed (apt-get install kmod)"
    elif ! $sudo modprobe vcan 2>/tmp/vcan.$$.err; then
        why="modprobe vcan: $(head -n1 /tmp/vcan.$$.err 2>/dev/null)"
    fi
    rm -f /tmp/vcan.$$.err
fi
# try anyway: a kernel with vcan built in (or auto-loading) needs no modprobe
if ! $sudo ip link add dev "$iface" type vcan 2>/tmp/vcan.$$.err; then
    echo "vcan.sh: 'ip link add dev $iface type vcan' failed: $(head -n1 /tmp/vcan.$$.err)" >&2
    [[ -n "$why" ]] && echo "vcan.sh: the vcan kernel module is not loaded: $why" >&2
    echo "vcan.sh: this kernel or container has no vcan (containers usually cannot load modules)." \
         "canloop then uses udp_multicast, confined to this host; see 'canloop bus'." >&2
    rm -f /tmp/vcan.$$.err; exit 1
fi
rm -f /tmp/vcan.$$.err
$sudo ip link set up "$iface"
if [[ "$iface" == vcan0 ]]; then
    echo "vcan.sh: vcan0 is up; 'canloop bus' now resolves to socketcan:vcan0, and 'candump vcan0' shows the loop"
else
    echo "vcan.sh: $iface is up; use it with --bus socketcan:$iface (candump $iface)"
fi
