#!/usr/bin/env bash
# Installs everything the tests need into ./.venv, then runs the whole test suite.
# Tests that need the real benchmark data read ../shared/data and skip, saying so, where it is absent.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
. .venv/bin/activate
# Best effort and user-level: axe-core for the dashboard's accessibility check (npm; without it that one test
# skips, saying so). The browser tests need Debian's chromium (apt-get install chromium, as root); without it
# they skip, saying so. PostgreSQL tests skip where 127.0.0.1:5432 is unreachable (.ci/run starts it).
AXE="$HOME/.cache/vprloc-npm/node_modules/axe-core/axe.min.js"
if [ ! -f "$AXE" ] && command -v npm >/dev/null 2>&1; then
  npm install --prefix "$HOME/.cache/vprloc-npm" --silent --no-audit --no-fund axe-core >/dev/null 2>&1 \
    || echo "test.sh: axe-core not installed (npm failed): the accessibility check will skip" >&2
fi
export VPRLOC_AXE_JS="${VPRLOC_AXE_JS:-$AXE}"
[ -x "${VPRLOC_CHROMIUM:-/usr/bin/chromium}" ] \
  || echo "test.sh: no chromium at ${VPRLOC_CHROMIUM:-/usr/bin/chromium}: the browser tests will skip (apt-get install chromium)" >&2
# Lint and type-check the package first (configured in pyproject.toml); both must be clean.
ruff check service
mypy
exec python -m pytest -q "$@"
