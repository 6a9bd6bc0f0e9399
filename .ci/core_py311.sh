#!/usr/bin/env bash
# The core (cerevla_data) on Python 3.11 with numpy 1.26 and no torch, as in the LIBERO venv
# (docs/field-notes.md, "Replay backends (from the original plan)"): install the core alone and
# run the tests that need nothing more.
# Without a Python 3.11 it installs Debian's (bookworm's own python3.11, as root), else it fails:
# a check that did not run is not a pass.
set -euo pipefail
cd "$(dirname "$0")/.."
find_py311() {
  for c in "${PYTHON311:-}" python3.11 /root/.pyenv/versions/3.11*/bin/python3.11 /usr/bin/python3.11; do
    [ -n "$c" ] && "$c" -c "import sys, venv, ensurepip; assert sys.version_info[:2] == (3, 11)" 2>/dev/null && { echo "$c"; return 0; }
  done
  return 1
}
if ! PY311=$(find_py311); then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null && grep -qs bookworm /etc/os-release; then
    echo "no Python 3.11 here: installing Debian's python3.11 + python3.11-venv"
    apt-get update -qq && apt-get install -y -qq --no-install-recommends --no-upgrade python3.11 python3.11-venv >/dev/null || true
  fi
  PY311=$(find_py311) || { echo "core check FAILED: no Python 3.11 (install python3.11 + venv, or set PYTHON311)" >&2; exit 1; }
fi
echo "core check on $("$PY311" --version) ($PY311)"
VENV=.venv-core311
rm -rf "$VENV"
"$PY311" -m venv "$VENV"
"$VENV/bin/pip" install --quiet "numpy==1.26.*" "pyarrow<23"  # pyarrow >= 23 needs numpy 2
"$VENV/bin/pip" install --quiet -e ".[test]"
"$VENV/bin/python" -c "import importlib.util, sys; assert importlib.util.find_spec('torch') is None, 'torch leaked into the core install'"
HF_HUB_OFFLINE=1 "$VENV/bin/python" -m pytest -q -p no:cacheprovider -k "not ray" \
  tests/test_twin.py tests/test_anchors.py tests/test_replay_labels.py tests/test_features.py tests/test_atomic.py \
  tests/test_h1_geometric.py tests/test_convert.py tests/test_info.py tests/test_twin_check_cli.py tests/test_label_job.py
