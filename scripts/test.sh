#!/usr/bin/env bash
# Installs everything the tests need into ./.venv, then runs the whole test suite.
# Tests that need the real benchmark data read ../shared/data and skip, saying so, where it is absent.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
. .venv/bin/activate
exec python -m pytest -q "$@"
