# Sourced by the scripts: make sure .venv exists and holds canloop (with the test extra when asked).
# Re-installs when pyproject.toml is newer than the last install, so a pull that adds a dependency works.
#   source scripts/_venv.sh [EXTRA]    (EXTRA: an optional dependency group of pyproject.toml, e.g. test)
if [ "${BASH_SOURCE[0]}" = "$0" ]; then  # run, not sourced: there is nothing to do but say what it is
    sed -n '1,3p' "$0" | sed 's/^# \{0,1\}//'
    case "${1:-}" in -h|--help) exit 0 ;; *) exit 2 ;; esac
fi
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
    # setuptools says "Editable installation ... be careful with folders ... with the same name as your package"
    # for every editable install of a layout like ours; here canloop/ *is* the root package, so the notice has
    # nothing to warn about, and only that message is filtered (any other warning still shows)
    PYTHONWARNINGS="ignore:Editable installation:UserWarning" \
    "$_canloop_venv/bin/python" -m pip install --quiet -e "$_canloop_root${_canloop_extra:+[$_canloop_extra]}" >&2 \
        || { echo "canloop: pip install failed" >&2; exit 1; }
    # canloop's bytecode, written once here as a wheel install has it: an editable install writes it on first
    # import, unless PYTHONDONTWRITEBYTECODE is set (as on CI machines), and then every command compiles canloop's
    # modules again (about 0.1 s of each start-up, benchmarks/bench_diagnose.py --cli); a source changed later is
    # compiled again by Python as usual
    "$_canloop_venv/bin/python" - "$_canloop_root" >&2 <<'PY' || true
import compileall, pathlib, sys
try:
    import tomllib
except ImportError:  # Python 3.10: no bytecode written here, Python compiles on import as before
    sys.exit(0)
root = pathlib.Path(sys.argv[1])
folders = tomllib.loads((root / "pyproject.toml").read_text())["tool"]["setuptools"]["package-dir"].values()
for folder in sorted(set(folders)):
    compileall.compile_dir(root / folder, quiet=1)
PY
    touch "$_canloop_stamp"
    # canloop[extra] includes canloop: scripts that need no extra (up.sh) need not install again
    [ -n "$_canloop_extra" ] && touch "$_canloop_venv/.canloop-installed"
fi
export PATH="$_canloop_venv/bin:$PATH"
