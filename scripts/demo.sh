#!/usr/bin/env bash
# Set up the environment if needed, then run the main job on the bundled lab plan.
set -uo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup_env.sh || exit 1
exec .venv/bin/python scripts/map_floorplan.py lab.png "$@"
