#!/usr/bin/env bash
# README command 2: install, then run the test suite (CPU; GPU tests skip without a GPU).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
. scripts/env.sh
exec .venv/bin/python -m pytest test -ra "$@"
