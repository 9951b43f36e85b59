#!/usr/bin/env bash
# Run canloop's tests: bootstraps .venv (with the test extra) on a fresh clone, then pytest.
# Extra arguments go to pytest, e.g. scripts/test.sh -k plant -x
set -euo pipefail
case "${1:-}" in
    -h|--help)
        sed -n '2,3p' "${BASH_SOURCE[0]}" | sed 's/^# \{0,1\}//'
        exit 0
        ;;
esac
cd "$(dirname "$0")/.."
source scripts/_venv.sh test
exec python -m pytest -q "$@"
