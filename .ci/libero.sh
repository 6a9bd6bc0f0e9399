#!/usr/bin/env bash
# The LIBERO backend in its own venv (hf-libero pins mujoco < 3.4): the `libero` extra (installed
# unless .venv-libero is current; .ci/run builds it from nothing beside the main suite), then the
# LIBERO tests and the twin's exactness tests on that MuJoCo. A skipped test fails this step:
# CEREVLA_REQUIRE_LIBERO=1 turns a missing extra into an error, and the summary is checked for skips.
set -euo pipefail
cd "$(dirname "$0")/.."
start=$(date +%s)
make libero
echo "libero install took $(( $(date +%s) - start )) s"
mkdir -p out
set +e
CEREVLA_REQUIRE_LIBERO=1 HF_HUB_OFFLINE=1 MUJOCO_GL=egl .venv-libero/bin/python -m pytest -q -rs -p no:cacheprovider \
  tests/test_libero.py tests/test_twin.py tests/test_twin_check_cli.py 2>&1 | tee out/libero-tests.log
rc=${PIPESTATUS[0]}
set -e
[ "$rc" -eq 0 ] || exit "$rc"
if grep -Eq "[0-9]+ skipped" out/libero-tests.log; then
  echo "LIBERO step: a test was skipped; every LIBERO test must run here" >&2
  exit 1
fi
echo "LIBERO step took $(( $(date +%s) - start )) s"
