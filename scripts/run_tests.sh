#!/usr/bin/env bash
# Set up the environment if needed, then run the test suite. Fails when no test is collected.
# The tests marked `simd` (the mapper and the real-log pipeline, whose results depend on every
# rounding) run a second time with numpy's SIMD paths above X86_V3 (AVX-512) turned off, so a
# result that holds only on one CPU's code paths fails here rather than on another machine.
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
  echo "run_tests: the simd-marked tests again with NPY_DISABLE_CPU_FEATURES=X86_V4,AVX512_ICL,AVX512_SPR"
  NPY_DISABLE_CPU_FEATURES="X86_V4,AVX512_ICL,AVX512_SPR" run_pytest -m simd -p no:cacheprovider || exit $?
fi
