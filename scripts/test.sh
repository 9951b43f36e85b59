#!/usr/bin/env bash
# Run canloop's tests: bootstraps .venv (with the test extra) on a fresh clone, then pytest.
# Extra arguments go to pytest, e.g. scripts/test.sh -k plant -x
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/_venv.sh test
exec python -m pytest -q "$@"
