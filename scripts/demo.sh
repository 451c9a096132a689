#!/usr/bin/env bash
# README command 1: install, then run the demo (synthetic street scene, perturbed poses refined).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
. scripts/env.sh
exec .venv/bin/mcloc demo "$@"
