#!/usr/bin/env bash
# The test command: set up .venv if needed, lint (ruff), type-check (mypy, bilevel and blct)
# and run the default (non-slow) suite; extra arguments go to pytest (`-m slow`: the slow tier).
# The suite runs on every core (pytest-xdist, one test file per worker at a time, at most 4;
# BLCT_TEST_WORKERS=0 runs it in this process) while mypy runs beside it: its report follows
# the tests'. Exit status: pytest's, else mypy's.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
bash scripts/setup.sh
.venv/bin/python -m ruff check .
types_out="$(mktemp)"
trap 'rm -f "$types_out"' EXIT
.venv/bin/python -m mypy >"$types_out" 2>&1 &
types_pid=$!
workers=()
if .venv/bin/python -c "import xdist" 2>/dev/null; then
  workers=(-n "${BLCT_TEST_WORKERS:-auto}" --maxprocesses 4 --dist loadfile)
fi
set +e
.venv/bin/python -m pytest -q ${workers[@]+"${workers[@]}"} "$@"
tests=$?
wait "$types_pid"
types=$?
set -e
echo "mypy: $(tail -n 1 "$types_out")"
if [ "$types" -ne 0 ]; then cat "$types_out"; fi
if [ "$tests" -ne 0 ]; then exit "$tests"; fi
exit "$types"
