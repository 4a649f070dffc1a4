#!/usr/bin/env bash
# Set up (idempotent) and run every check: lint, format, types, tests.
# PYTHON picks the interpreter, VENV the environment (default .venv), EXTRAS the extras
# (default train,test; torch's CPU wheel exists here for Python 3.11 only, so other Pythons
# take EXTRAS=test and the torch tests skip, saying so). STATIC=0 skips ruff and mypy (CI's
# second interpreter: lint and types are checked once, on 3.11, with its resolved stubs).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
VENV=${VENV:-.venv}
EXTRAS=${EXTRAS:-train,test}
if [ ! -x "$VENV/bin/python" ]; then "$PY" -m venv "$VENV"; fi
"$VENV/bin/python" -m pip install -q --upgrade pip
"$VENV/bin/python" -m pip install -q -e ".[$EXTRAS]"
echo "== $("$VENV/bin/python" --version) ($VENV, extras $EXTRAS)"
if [ "${STATIC:-1}" != 0 ]; then
  echo "== ruff"; "$VENV/bin/ruff" check . && "$VENV/bin/ruff" format --check .
  echo "== mypy (torch-free packages)"; "$VENV/bin/mypy"
fi
echo "== pytest"; "$VENV/bin/python" -m pytest "$@"
