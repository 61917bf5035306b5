#!/usr/bin/env bash
# Set up (or refresh) the project's virtual environment in .venv.
# Re-running is cheap: nothing is reinstalled unless pyproject.toml or requirements.lock changed.
# Packages come from requirements.lock (exact versions; scripts/update_lock.sh remakes it).
# The numba kernels are compiled again only when the sources changed.
set -euo pipefail
cd "$(dirname "$0")/.."

PY=${PYTHON:-python3}
if ! command -v "$PY" >/dev/null 2>&1; then
  echo "setup: python3 not found; install Python 3.10 or newer" >&2; exit 1
fi
if ! "$PY" -c 'import sys; sys.exit(0 if sys.version_info >= (3, 10) else 1)'; then
  echo "setup: Python 3.10 or newer is needed, found $("$PY" --version 2>&1)" >&2; exit 1
fi

# open3d's wheel loads the system library libusb-1.0 at import time.
if [ "$(uname -s)" = "Linux" ] && ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null 2>&1; then
    echo "setup: installing the system package libusb-1.0-0 (open3d needs it)"
    apt-get update -qq >/dev/null && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 >/dev/null
  else
    echo "setup: the system library libusb-1.0-0 is missing (open3d needs it); install it: sudo apt-get install libusb-1.0-0" >&2
    exit 1
  fi
fi

# Debian and Ubuntu ship venv's pip bootstrap (ensurepip) in a separate package.
if [ ! -x .venv/bin/python ] && ! "$PY" -c 'import ensurepip' >/dev/null 2>&1; then
  venv_pkg="python$("$PY" -c 'import sys; print(f"{sys.version_info[0]}.{sys.version_info[1]}")')-venv"
  if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null 2>&1; then
    echo "setup: installing the system package $venv_pkg (python3 -m venv needs it)"
    apt-get update -qq >/dev/null && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "$venv_pkg" >/dev/null
  else
    echo "setup: Python's venv module cannot bootstrap pip; install it: sudo apt-get install $venv_pkg" >&2
    exit 1
  fi
fi

if [ ! -x .venv/bin/python ]; then
  echo "setup: creating .venv"
  "$PY" -m venv .venv
fi
stamp=.venv/.euclid-slam-installed
want=$(cat pyproject.toml requirements.lock | sha256sum | cut -d' ' -f1)
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  echo "setup: installing euclid-slam and its dependencies into .venv (first run takes a few minutes)"
  log=.venv/pip-install.log
  # The lock file pins every package for the platform it was made on (its first lines say which);
  # elsewhere the ranges of pyproject.toml are resolved afresh.
  lock_target=$(sed -n 2p requirements.lock | grep -o 'CPython [0-9.]* on [A-Za-z]* [a-z0-9_]*' || true)
  here="CPython $(.venv/bin/python -c 'import sys; print(f"{sys.version_info[0]}.{sys.version_info[1]}")') on $(uname -s) $(uname -m)"
  if [ "$lock_target" = "$here" ]; then
    install=(-r requirements.lock)
    deps=(--no-deps)
  else
    echo "setup: requirements.lock is for ${lock_target:-another platform}, this is $here; resolving pyproject.toml's ranges instead" >&2
    install=()
    deps=()
  fi
  if ! { { [ ${#install[@]} -eq 0 ] || .venv/bin/python -m pip install --disable-pip-version-check "${install[@]}"; } &&
         .venv/bin/python -m pip install --disable-pip-version-check "${deps[@]}" -e ".[test,dev]"; } >"$log" 2>&1; then
    tail -n 30 "$log" >&2
    echo "setup: pip install failed; the full log is in $log" >&2
    exit 1
  fi
  echo "$want" > "$stamp"
fi

# Compile the numba kernels into their cache now, so that no first run waits for the JIT: after
# an install, and whenever the sources changed since the last warm-up.
warm_stamp=.venv/.euclid-slam-warm
src=$(find mapping sim_lidar floorplans -name '*.py' -print0 | sort -z | xargs -0 cat | sha256sum | cut -d' ' -f1)
if [ ! -f "$warm_stamp" ] || [ "$(cat "$warm_stamp")" != "$want $src" ]; then
  echo "setup: compiling the numba kernels into their cache (once after a change: about 3 min on 2 cores)"
  # numba checks a cached kernel against its own file only, not the files of the kernels it
  # inlines (mapper_step inlines scan_filter's): after any change, compile everything afresh.
  find mapping sim_lidar floorplans -path '*/__pycache__/*' \( -name '*.nbi' -o -name '*.nbc' \) -delete
  log=.venv/warm-up.log
  if ! .venv/bin/python scripts/warm_up.py >"$log" 2>&1; then
    tail -n 30 "$log" >&2
    echo "setup: the warm-up run failed; the full log is in $log" >&2
    exit 1
  fi
  # Byte-compile the project's modules too: Python then reads them instead of compiling about 60
  # modules from source at every start where it may not write bytecode (PYTHONDONTWRITEBYTECODE,
  # a read-only checkout): about 0.25 s of every run.
  .venv/bin/python -m compileall -q mapping sim_lidar floorplans scripts >/dev/null
  echo "$want $src" > "$warm_stamp"
fi
