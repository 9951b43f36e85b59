# Sourced by the scripts: make sure .venv exists and holds canloop (with the test extra when asked).
# Re-installs when pyproject.toml is newer than the last install, so a pull that adds a dependency works.
_canloop_root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
_canloop_venv="$_canloop_root/.venv"
_canloop_extra="${1:-}"
_canloop_stamp="$_canloop_venv/.canloop-installed${_canloop_extra:+-$_canloop_extra}"
if [ ! -x "$_canloop_venv/bin/python" ]; then
    echo "canloop: creating $_canloop_venv" >&2
    python3 -m venv "$_canloop_venv" || { echo "canloop: python3 -m venv failed (need Python >= 3.10 with venv)" >&2; exit 1; }
fi
if [ ! -f "$_canloop_stamp" ] || [ "$_canloop_root/pyproject.toml" -nt "$_canloop_stamp" ]; then
    if [ -n "${CANLOOP_IN_VCANVM:-}" ]; then  # the test guest (scripts/vcan-vm.sh) has no network and a RAM overlay
        echo "canloop: .venv is not installed or out of date; run scripts/test.sh (or scripts/up.sh) on the host first" >&2
        exit 1
    fi
    echo "canloop: installing canloop${_canloop_extra:+[$_canloop_extra]} into .venv" >&2
    "$_canloop_venv/bin/python" -m pip install --quiet --upgrade pip >&2 || true
    "$_canloop_venv/bin/python" -m pip install --quiet -e "$_canloop_root${_canloop_extra:+[$_canloop_extra]}" >&2 \
        || { echo "canloop: pip install failed" >&2; exit 1; }
    touch "$_canloop_stamp"
    # canloop[extra] includes canloop: scripts that need no extra (up.sh) need not install again
    [ -n "$_canloop_extra" ] && touch "$_canloop_venv/.canloop-installed"
fi
export PATH="$_canloop_venv/bin:$PATH"
