#!/usr/bin/env bash
# Set up (idempotent) and serve the embedded default model on http://127.0.0.1:8000
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then "$PY" -m venv .venv; fi
.venv/bin/python -m pip install -q -e .
exec .venv/bin/monopair serve "$@"
