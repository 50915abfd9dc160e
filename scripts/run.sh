#!/usr/bin/env bash
# The main job: set up .venv if needed, then train BLCT on a scenario and evaluate it on
# the scenario's 100 fixed test instances. Extra arguments are Hydra overrides.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
bash scripts/setup.sh
if [ "$#" -eq 0 ]; then set -- +scenario=left; fi
exec .venv/bin/python examples/dqct.py "$@"
