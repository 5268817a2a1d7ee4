#!/usr/bin/env bash
# Installs vprloc into ./.venv and runs the main job on the embedded default: `vprloc demo` draws a
# synthetic route, builds and trains its map, starts the server (gRPC 50051, HTTP 8000), streams the
# second traversal through gRPC as a robot would, prints the accuracy and keeps serving (Ctrl-C stops;
# pass --once to exit after the robot's run).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
. .venv/bin/activate
exec vprloc demo "$@"
