#!/usr/bin/env bash
# Creates ./.venv (if missing) and installs vprloc with its test dependencies into it.
# torch is installed first and pinned: on this kind of machine torch==2.13.0 is a local CPU wheel,
# and an unpinned torch would pull a multi-GB CUDA build.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
. .venv/bin/activate
python -m pip install --quiet --upgrade pip >/dev/null 2>&1 || true
python -m pip install --quiet "torch==2.13.0"
python -m pip install --quiet -e ".[test]"
