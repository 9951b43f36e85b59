#!/usr/bin/env bash
# Run a command in a throwaway Linux guest that has SocketCAN (vcan0 up), for hosts whose kernel has no CAN.
#
#   scripts/vcan-vm.sh [--timeout S] [COMMAND ...]   run COMMAND in the checkout's root inside the guest (default: the
#                                                    tests marked socketcan); its output comes back as it is
#                                                    written, and its exit status is this script's
#   scripts/vcan-vm.sh --check                       say whether the guest can be had here, and why not
#   scripts/vcan-vm.sh --setup                       only install and build what the guest needs
#
# The guest: QEMU's software emulation (TCG) of an x86_64 machine running Debian's stock kernel
# (linux-image-amd64), which has can, can_raw and vcan; it shares this host's root filesystem read-only (9p, with
# a RAM overlay: what the command writes is discarded with the guest), boots in a few seconds, runs the command
# as root, and powers off. can-utils (candump, cansend, canplayer) is there. Python runs 10-40 times slower
# inside than on the host: the guest is for behaviour, never for timing figures.
#
# Set-up on a fresh machine, once (cached): apt-get install of qemu-system-x86, linux-image-amd64,
# busybox-static, can-utils, kmod, cpio (needs root and the Debian archive), then the guest's initramfs and an
# uncompressed kernel in $CANLOOP_VCANVM_DIR (default ${XDG_CACHE_HOME:-~/.cache}/canloop/vcanvm), rebuilt when
# missing, when the kernel changes or when scripts/vcanvm/init does.
#
# Exit status: COMMAND's; 77 when the guest cannot be had here (the reason is one line on stderr); 124 when the
# guest did not finish within the timeout; 125 when it broke down (its console is shown).
# Environment: CANLOOP_VCANVM_TIMEOUT (s, default 900), CANLOOP_VCANVM_MEM (MiB, 2048), CANLOOP_VCANVM_CPUS (2),
# CANLOOP_VCANVM_ACCEL (tcg; kvm on a host whose KVM runs a stock kernel), CANLOOP_VCANVM_KEEP=DIR (what the
# command writes to $CANLOOP_VCANVM_OUT in the guest is copied to DIR: the SocketCAN tests leave their candump log,
# recording and node logs there). Every other CANLOOP_* variable is passed to the command; the command also sees
# CANLOOP_IN_VCANVM=1.
set -uo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cache="${CANLOOP_VCANVM_DIR:-${XDG_CACHE_HOME:-$HOME/.cache}/canloop/vcanvm}"
timeout_s="${CANLOOP_VCANVM_TIMEOUT:-900}"
mem_mib="${CANLOOP_VCANVM_MEM:-2048}"
cpus="${CANLOOP_VCANVM_CPUS:-2}"
accel="${CANLOOP_VCANVM_ACCEL:-tcg}"
PACKAGES=(qemu-system-x86 linux-image-amd64 busybox-static can-utils kmod cpio)
SKIP=77

say() { echo "vcan-vm: $*" >&2; }
cannot() { say "cannot run the guest here: $*"; exit "$SKIP"; }

mode=run
while [ "$#" -gt 0 ]; do
    case "$1" in
        --check) mode=check; shift ;;
        --setup) mode=setup; shift ;;
        --timeout) [ "$#" -ge 2 ] || { say "--timeout needs a number of seconds"; exit 2; }
                   timeout_s="$2"; shift 2 ;;
        --timeout=*) timeout_s="${1#--timeout=}"; shift ;;
        -h|--help) sed -n '2,27p' "${BASH_SOURCE[0]}" | sed 's/^# \{0,1\}//'; exit 0 ;;
        --) shift; break ;;
        *) break ;;
    esac
done
[[ "$timeout_s" =~ ^[0-9]+$ ]] && [ "$timeout_s" -gt 0 ] || { say "timeout '$timeout_s' is not a whole number of seconds > 0"; exit 2; }
case "$accel" in
    tcg) accel_args=(-accel tcg,thread=multi -cpu max) ;;
    kvm) accel_args=(-enable-kvm -cpu host) ;;
    *) say "CANLOOP_VCANVM_ACCEL='$accel': accepted: tcg, kvm"; exit 2 ;;
esac

# -- what the guest needs ----------------------------------------------------------------------------------------
kernel_version() {  # the newest installed Debian kernel with the vcan module (the cloud kernels have no CAN)
    local k best=""
    for k in $(ls /lib/modules 2>/dev/null | sort -V); do
        [ -f "/boot/vmlinuz-$k" ] && [ -n "$(find "/lib/modules/$k" -name 'vcan.ko*' -print -quit 2>/dev/null)" ] \
            && best="$k"
    done
    echo "$best"
}

missing_packages() {
    local missing=()
    command -v qemu-system-x86_64 >/dev/null 2>&1 || missing+=(qemu-system-x86)
    [ -n "$(kernel_version)" ] || missing+=(linux-image-amd64)
    [ -x /bin/busybox ] && /bin/busybox --list 2>/dev/null | grep -qx insmod || missing+=(busybox-static)
    command -v candump >/dev/null 2>&1 || missing+=(can-utils)
    command -v modprobe >/dev/null 2>&1 || missing+=(kmod)
    command -v cpio >/dev/null 2>&1 || missing+=(cpio)
    echo "${missing[@]}"
}

preflight() {  # the reasons the guest cannot be had that need no installing: one line, exit 77
    [ "$(uname -s)" = Linux ] || cannot "this is $(uname -s); the guest needs a Linux host"
    [ "$(uname -m)" = x86_64 ] || cannot "this host is $(uname -m); the recipe emulates x86_64 with Debian's amd64 kernel"
    command -v python3 >/dev/null 2>&1 || cannot "python3 is missing"
    local missing; missing="$(missing_packages)"
    if [ -n "$missing" ]; then
        [ "$(id -u)" = 0 ] || cannot "missing Debian packages ($missing), and installing them needs root: sudo apt-get install $missing"
        command -v apt-get >/dev/null 2>&1 || cannot "missing packages ($missing), and there is no apt-get on this host"
    fi
}

install_packages() {
    local missing log="$cache/apt.log"; missing="$(missing_packages)"
    [ -z "$missing" ] && return 0
    say "installing $missing with apt-get (once; a few minutes; log: $log)"
    export DEBIAN_FRONTEND=noninteractive
    local install=(apt-get install -y -q --no-install-recommends "${PACKAGES[@]}")
    if ! "${install[@]}" >"$log" 2>&1; then
        apt-get update -q >>"$log" 2>&1
        "${install[@]}" >>"$log" 2>&1 || cannot "apt-get install ${PACKAGES[*]} failed (no access to the Debian archive?): $(grep -E '^(E|Err):' "$log" | head -n1)"
    fi
    missing="$(missing_packages)"
    [ -z "$missing" ] || cannot "still missing after apt-get install: $missing (see $log)"
}

build_guest() {  # $cache/{vmlinux,initramfs.cpio.gz} for kernel $1, unless the stamp says they are current
    local k="$1" stamp want tmp m f order=""
    want="$k $(cat "$root/scripts/vcanvm/init" "${BASH_SOURCE[0]}" | sha256sum | cut -c1-16)"
    stamp="$(cat "$cache/stamp" 2>/dev/null || true)"
    if [ "$stamp" = "$want" ] && [ -s "$cache/vmlinux" ] && [ -s "$cache/initramfs.cpio.gz" ]; then return 0; fi
    say "building the guest (kernel $k) in $cache"
    tmp="$(mktemp -d "$cache/build.XXXXXX")"
    mkdir -p "$tmp/root/bin" "$tmp/root/mods" "$tmp/root/proc" "$tmp/root/sys" "$tmp/root/dev"
    cp /bin/busybox "$tmp/root/bin/" && install -m 755 "$root/scripts/vcanvm/init" "$tmp/root/init" || {
        rm -rf "$tmp"; cannot "cannot copy busybox and the init into $tmp"; }
    local files
    files="$(for m in virtio_pci 9pnet_virtio 9p overlay virtio_blk ext4 can_raw vcan; do modprobe -S "$k" --show-depends "$m"; done |
             awk '$1=="insmod"{print $2}' | awk '!s[$0]++')"
    [ -n "$files" ] || { rm -rf "$tmp"; cannot "modprobe -S $k --show-depends found no modules"; }
    for f in $files; do
        m="$(basename "$f" | sed 's/\.ko.*//')"; order="$order $m"
        case "$f" in *.xz) xz -dc "$f" ;; *.zst) zstd -dc "$f" ;; *) cat "$f" ;; esac > "$tmp/root/mods/$m.ko" || {
            rm -rf "$tmp"; cannot "cannot unpack module $f"; }
    done
    echo $order > "$tmp/root/mods/order"
    (cd "$tmp/root" && find . | cpio -o -H newc --quiet | gzip -1) > "$tmp/initramfs.cpio.gz"
    # an uncompressed ELF vmlinux lets QEMU boot it directly (PVH): no firmware, no decompression under TCG
    python3 - "/boot/vmlinuz-$k" "$tmp/vmlinux" <<'PY' || { rm -rf "$tmp"; cannot "cannot unpack /boot/vmlinuz-$k"; }
import lzma, sys
data = open(sys.argv[1], "rb").read()
start = data.find(b"\xfd7zXZ\x00")
if start < 0:
    sys.exit("no xz payload in " + sys.argv[1])
open(sys.argv[2], "wb").write(lzma.LZMADecompressor().decompress(data[start:]))
PY
    mv "$tmp/initramfs.cpio.gz" "$tmp/vmlinux" "$cache/" && echo "$want" > "$cache/stamp"
    rm -rf "$tmp"
}

python_image() {  # $cache/python-<venv hash>.ext4: the interpreter's standard library and the venv's packages
    # Python under TCG spends half its start-up in 9p file-system calls (a node process: ~50 s of CPU from 9p,
    # ~25 s from a block device); a read-only ext4 image of the two trees the imports read, bind-mounted over
    # them in the guest, halves the start-up of every process. The checkout itself stays on 9p (live sources).
    local py="$root/.venv/bin/python" stdlib site key name img staging size
    read -r stdlib site < <("$py" -c 'import sysconfig as s; p = s.get_paths(); print(p["stdlib"], p["purelib"])') || return 1
    # the key: what is installed (the names in site-packages, the install stamps), not when a .pyc was last written
    key="$( { echo "$stdlib $site"; ls "$site" "$stdlib"; ls -l --time-style=+%s "$root/.venv/pyvenv.cfg" \
              "$root"/.venv/.canloop-installed*; } 2>/dev/null | sha256sum | cut -c1-16)"
    name="python-$(echo "$root/.venv" | sha256sum | cut -c1-12)"
    img="$cache/$name.ext4"
    printf 'stdlib %s\nsite %s\n' "$stdlib" "$site" > "$1"
    if [ "$(cat "$cache/$name.key" 2>/dev/null)" = "$key" ] && [ -s "$img" ]; then echo "$img"; return 0; fi
    say "building the guest's Python image ($img; once per venv change)"
    staging="$(mktemp -d "$cache/image.XXXXXX")"
    mkdir -p "$staging/stdlib" "$staging/site"
    tar -C "$stdlib" --exclude=./site-packages --exclude=./dist-packages --exclude=./test -cf - . | tar -C "$staging/stdlib" -xf - &&
        tar -C "$site" -cf - . | tar -C "$staging/site" -xf - || { rm -rf "$staging"; return 1; }
    size=$(( $(du -sm "$staging" | cut -f1) * 5 / 4 + 64 ))
    rm -f "$img"
    mke2fs -q -t ext4 -O ^has_journal -L canloop-python -d "$staging" "$img" "${size}M" >/dev/null 2>&1 || {
        rm -rf "$staging" "$img"; return 1; }
    rm -rf "$staging"
    echo "$key" > "$cache/$name.key"
    echo "$img"
}

# -- one guest at a time (a TCG guest takes whole CPUs) ----------------------------------------------------------
preflight
if [ "$mode" = check ]; then
    missing="$(missing_packages)"
    if [ -n "$missing" ]; then echo "vcan-vm: the guest can be had here (after apt-get install $missing)"
    else echo "vcan-vm: the guest can be had here (kernel $(kernel_version), accel $accel)"; fi
    exit 0
fi
mkdir -p "$cache" || cannot "cannot create the cache directory $cache"
exec 9>"$cache/lock"
if ! flock -n 9; then
    say "another guest is running (lock $cache/lock); waiting for it"
    flock -w "$timeout_s" 9 || { say "still locked after ${timeout_s} s"; exit 124; }
fi
install_packages
kver="$(kernel_version)"
build_guest "$kver"
[ "$mode" = setup ] && { say "ready: $cache (kernel $kver)"; exit 0; }

if [ "$#" -eq 0 ]; then
    # the default command: the tests marked socketcan, chosen on the host (collecting the whole suite in the
    # guest would take minutes)
    source "$root/scripts/_venv.sh" test
    mapfile -t tests < <(cd "$root" && PYTHONDONTWRITEBYTECODE= python -m pytest --collect-only -q -m socketcan -p no:cacheprovider 2>/dev/null |
                         grep '::' | sed 's/::.*//' | sort -u)
    [ "${#tests[@]}" -gt 0 ] || { say "no test is marked socketcan"; exit 5; }
    set -- .venv/bin/python -m pytest -q -rsP --durations=5 -p no:cacheprovider -m socketcan "${tests[@]}"
else
    # the command may use the checkout's .venv: make sure it exists (the guest has no network to create it)
    [ -x "$root/.venv/bin/python" ] || source "$root/scripts/_venv.sh" test
fi

# -- the guest's run ---------------------------------------------------------------------------------------------
cd "$root"
run="$(mktemp -d "$cache/run.XXXXXX")"
drive=()
if image="$(python_image "$run/binds")"; then
    drive=(-drive "file=$image,if=virtio,format=raw,readonly=on")
else
    say "no Python image (mke2fs missing or failed): the guest reads Python over 9p, about twice as slowly"
    rm -f "$run/binds"
fi
# bytecode for the checkout's own modules (the host may run with PYTHONDONTWRITEBYTECODE): compiling them in every
# guest process would cost seconds each
PYTHONDONTWRITEBYTECODE= "$root/.venv/bin/python" -m compileall -q -j 0 -x '/\.(venv|git)/' "$root" >/dev/null 2>&1 || true
qpid=""
cleanup() { [ -n "$qpid" ] && kill "$qpid" 2>/dev/null; rm -rf "$run"; }
trap cleanup EXIT
trap 'say "interrupted"; exit 130' INT TERM
{
    printf 'cd %q || exit 1\n' "$PWD"
    while IFS='=' read -r name value; do
        case "$name" in CANLOOP_VCANVM_*|CANLOOP_IN_VCANVM) ;; CANLOOP_*) printf 'export %s=%q\n' "$name" "${!name}" ;; esac
    done < <(env)
    # a node process takes a minute to import under emulation: the launcher's start-up timeouts are lengthened
    echo ': "${CANLOOP_STARTUP_TIMEOUT_S:=600}"; export CANLOOP_STARTUP_TIMEOUT_S'
    [ -n "${CANLOOP_VCANVM_KEEP:-}" ] && printf 'mkdir -p %q && export CANLOOP_VCANVM_OUT=%q\n' "$run/keep" "$run/keep"
    if [ "$#" -eq 1 ]; then printf '%s\n' "$1"; else printf '%q ' "$@"; echo; fi
} > "$run/cmd.sh"
: > "$run/out"; : > "$run/err"
t_start=$(date +%s.%N)
timeout -k 5 "$timeout_s" qemu-system-x86_64 "${accel_args[@]}" -smp "$cpus" -m "$mem_mib" \
    -machine q35 -nodefaults -no-user-config -nographic -no-reboot -nic none -monitor none \
    -serial "file:$run/console.log" -kernel "$cache/vmlinux" -initrd "$cache/initramfs.cpio.gz" \
    -append "console=ttyS0 quiet loglevel=3 panic=-1 cryptomgr.notests tsc=reliable no_timer_check mitigations=off i8042.noprobe vcanrun=$run" \
    -virtfs local,path=/,mount_tag=hostroot,security_model=none,readonly=on,multidevs=remap \
    -virtfs "local,path=$run,mount_tag=io,security_model=none" "${drive[@]}" \
    </dev/null >"$run/qemu.log" 2>&1 &
qpid=$!
tail -n +1 -f --pid="$qpid" "$run/out" &
tail_out=$!
tail -n +1 -f --pid="$qpid" "$run/err" >&2 &
tail_err=$!
wait "$qpid"; qemu_rc=$?
qpid=""
wait "$tail_out" "$tail_err" 2>/dev/null
t_end=$(date +%s.%N)

if [ -n "${CANLOOP_VCANVM_KEEP:-}" ] && [ -d "$run/keep" ]; then
    mkdir -p "$CANLOOP_VCANVM_KEEP" && cp -a "$run/keep/." "$CANLOOP_VCANVM_KEEP/" &&
        say "kept what the command left in \$CANLOOP_VCANVM_OUT: $CANLOOP_VCANVM_KEEP"
fi
if [ ! -f "$run/rc" ]; then
    if [ "$qemu_rc" = 124 ] || [ "$qemu_rc" = 137 ]; then
        say "the guest did not finish within ${timeout_s} s (CANLOOP_VCANVM_TIMEOUT or --timeout); stopped"
        rc=124
    else
        say "the guest stopped without finishing the command (qemu exit status $qemu_rc); its console and qemu's output:"
        rc=125
    fi
    tail -n 20 "$run/console.log" "$run/qemu.log" >&2 2>/dev/null
    exit "$rc"
fi
rc="$(cat "$run/rc")"
awk -v t0="$t_start" -v t1="$t_end" -v boot="$(cat "$run/boot" 2>/dev/null || echo 0)" -v a="$accel" -v rc="$rc" \
    'BEGIN{printf "vcan-vm: guest (%s, emulated CPU: timing inside is not the host'"'"'s) exit status %s; boot %.1f s, %.1f s in all\n", a, rc, boot, t1-t0}' >&2
exit "$rc"
