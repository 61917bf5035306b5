#!/usr/bin/env bash
# Re-resolve the dependencies of pyproject.toml (with the test, dev and dask extras) in a fresh
# virtual environment and write the exact versions to requirements.lock. Run it after changing a
# dependency, then re-measure what the change can move (README "Upgrading dependencies").
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
"$PY" -m venv "$tmp/venv"
"$tmp/venv/bin/python" -m pip install --disable-pip-version-check -q --upgrade pip
extras=$("$PY" - <<'PY'
import tomllib
extras = tomllib.load(open("pyproject.toml", "rb"))["project"].get("optional-dependencies", {})
print(",".join(sorted(extras)))
PY
)
"$tmp/venv/bin/python" -m pip install --disable-pip-version-check -q ".[${extras}]"
{
  echo "# Exact versions of every package the set-up installs (scripts/setup_env.sh), for"
  echo "# CPython $("$tmp/venv/bin/python" -c 'import sys; print(f"{sys.version_info[0]}.{sys.version_info[1]}")') on $(uname -s) $(uname -m). Made by scripts/update_lock.sh on $(date -u +%Y-%m-%d); do not edit by hand."
  "$tmp/venv/bin/python" -m pip freeze --all --exclude-editable | grep -v -i '^euclid-slam' | grep -v '^setuptools=\|^wheel='
} > requirements.lock.tmp
mv requirements.lock.tmp requirements.lock
echo "wrote requirements.lock ($(grep -vc '^#' requirements.lock) packages)"
