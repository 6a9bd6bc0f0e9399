#!/usr/bin/env bash
# .venv-libero: Python 3.12 with the project's `libero` extra (hf-libero 0.1.6: robosuite 1.4.0 and
# mujoco < 3.4, which is why it is a venv of its own), plus the models/deploy/test extras, one
# OpenCV build, and LIBERO's assets linked where LIBERO reads them. Usage: install_libero.sh [VENV]
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${1:-.venv-libero}
PY=$(scripts/find_python.sh)
[ -x "$VENV/bin/python" ] || "$PY" -m venv "$VENV"
"$VENV/bin/pip" install --quiet --upgrade pip
"$VENV/bin/pip" install --quiet -e ".[libero,models,deploy,test]"
# hf-libero and robosuite need opencv-python, lerobot names opencv-python-headless: both own cv2/.
# Keep one build (the one LIBERO needs): drop the headless one, then restore the files it shared.
"$VENV/bin/pip" uninstall --quiet -y opencv-python-headless
"$VENV/bin/pip" install --quiet --force-reinstall --no-deps "opencv-python>=4.9,<4.14"
"$VENV/bin/python" -m cerevla_data.sim.libero.assets
