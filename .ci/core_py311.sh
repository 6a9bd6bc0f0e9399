#!/usr/bin/env bash
# The core (cerevla_data) on Python 3.11 with numpy 1.26 and no torch, as in the LIBERO venv
# (DESIGN.md): install the core alone and run the tests that need nothing more.
set -euo pipefail
cd "$(dirname "$0")/.."
PY311=$(PYTHON="${PYTHON311:-}" bash -c 'for c in "$PYTHON" python3.11 /root/.pyenv/versions/3.11*/bin/python3.11 /usr/bin/python3.11; do [ -n "$c" ] && "$c" -c "import sys; assert sys.version_info[:2] == (3, 11)" 2>/dev/null && { echo "$c"; exit 0; }; done; exit 1') || {
  echo "no Python 3.11 here: core check skipped"; exit 0; }
VENV=.venv-core311
rm -rf "$VENV"
"$PY311" -m venv "$VENV"
"$VENV/bin/pip" install --quiet "numpy==1.26.*" "pyarrow<23"  # pyarrow >= 23 needs numpy 2
"$VENV/bin/pip" install --quiet -e ".[test]"
"$VENV/bin/python" -c "import importlib.util, sys; assert importlib.util.find_spec('torch') is None, 'torch leaked into the core install'"
HF_HUB_OFFLINE=1 "$VENV/bin/python" -m pytest -q -p no:cacheprovider -k "not ray" \
  tests/test_twin.py tests/test_anchors.py tests/test_replay_labels.py tests/test_features.py \
  tests/test_h1_geometric.py tests/test_convert.py tests/test_info.py tests/test_twin_check_cli.py tests/test_label_job.py
