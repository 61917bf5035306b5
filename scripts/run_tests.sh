#!/usr/bin/env bash
# Set up the environment if needed, then run the test suite. Fails when no test is collected.
# The tests marked `simd` (the mapper and the real-log pipeline, whose results depend on every
# rounding) run again with numpy's SIMD paths above X86_V3 (AVX-512) turned off, where the CPU has
# them, and with X86_V3 (AVX2, FMA) off too, so a result that holds only on one CPU's code paths
# fails here rather than on another machine.
set -uo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup_env.sh || exit 1

run_pytest() {
  .venv/bin/python -m pytest -n 2 "$@"
  local rc=$?
  if [ "$rc" = "5" ]; then
    echo "run_tests: pytest collected no tests; that is a failure" >&2
    return 1
  fi
  return "$rc"
}

run_pytest "$@" || exit $?
if [ "$#" -eq 0 ]; then
  # Which of numpy's dispatch targets this CPU has: each setting below that changes something is run.
  found=$(.venv/bin/python -c 'from numpy._core._multiarray_umath import __cpu_features__ as f; print(" ".join(k for k in ("X86_V3", "X86_V4", "AVX512_ICL", "AVX512_SPR") if f.get(k)))')
  above_v3=$(echo "$found" | tr ' ' '\n' | grep -v '^X86_V3$' | paste -sd, -)
  if [ -n "$above_v3" ]; then
    echo "run_tests: the simd-marked tests again with NPY_DISABLE_CPU_FEATURES=$above_v3 (AVX-512 off)"
    NPY_DISABLE_CPU_FEATURES="$above_v3" run_pytest -m simd -p no:cacheprovider || exit $?
  fi
  if echo "$found" | grep -qw X86_V3; then
    off=$(echo "X86_V3 $found" | tr ' ' '\n' | sort -u | paste -sd, -)
    echo "run_tests: the simd-marked tests again with NPY_DISABLE_CPU_FEATURES=$off (AVX2 and above off)"
    NPY_DISABLE_CPU_FEATURES="$off" run_pytest -m simd -p no:cacheprovider || exit $?
  fi
fi
