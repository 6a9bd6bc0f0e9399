#!/usr/bin/env bash
# Print a Python 3.12 interpreter (LeRobot 0.6 needs >= 3.12). pyenv shims may exist without
# the version selected, so each candidate must actually run.
for c in "${PYTHON:-}" python3.12 /root/.pyenv/versions/3.12*/bin/python3.12 /usr/local/bin/python3.12 /usr/bin/python3.12; do
  [ -n "$c" ] || continue
  if "$c" -c 'import sys; assert sys.version_info[:2] == (3, 12)' >/dev/null 2>&1; then
    command -v "$c" || echo "$c"
    exit 0
  fi
done
echo "no Python 3.12 found: install it or set PYTHON=/path/to/python3.12" >&2
exit 1
