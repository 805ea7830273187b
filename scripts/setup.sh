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
# System tools the tests use: socat (a pty pair stands in for /dev/rfcommN) and cc (C codec).
if ! command -v socat >/dev/null 2>&1; then
    if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null 2>&1; then
        apt-get update -qq && apt-get install -y -qq socat >/dev/null
    else
        echo "warning: socat not found; serial-link tests will be skipped (apt-get install socat)" >&2
    fi
fi
