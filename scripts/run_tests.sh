#!/usr/bin/env bash
# Set up the environment if needed, then run the test suite. Fails when no test is collected.
set -uo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup_env.sh || exit 1
.venv/bin/python -m pytest -n 2 "$@"
rc=$?
if [ "$rc" = "5" ]; then
  echo "run_tests: pytest collected no tests; that is a failure" >&2
  exit 1
fi
exit "$rc"
