#!/usr/bin/env bash
# Create .venv (if missing) and install labctl with its test extras. Idempotent.
set -euo pipefail
cd "$(dirname "$0")/.."
if [ ! -x .venv/bin/python ]; then
    python3 -m venv .venv
fi
if ! .venv/bin/python -c "import labctl, pytest, hypothesis" 2>/dev/null || [ "${CI:-}" = "true" ]; then
    .venv/bin/python -m pip install --quiet --upgrade pip
    .venv/bin/python -m pip install --quiet -e ".[test]"
fi
