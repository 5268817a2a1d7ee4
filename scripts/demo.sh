#!/usr/bin/env bash
# Installs vprloc into ./.venv and runs the main job on the embedded default: an evaluation of the
# DrosoNet family and the baselines on a synthetic route that vprloc draws itself.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
. .venv/bin/activate
exec vprloc eval --synthetic 300 --methods "region_drosonet,voting,drosonet,hog,sad,sic(sad),music(region_drosonet,hog,sad)" \
  --json out/demo.json --plot out/demo_pr.png "$@"
