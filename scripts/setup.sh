#!/usr/bin/env bash
# Create .venv (if missing) and install labctl with its test extras. Idempotent.
set -euo pipefail
cd "$(dirname "$0")/.."
# Interpreter: $LABCTL_PYTHON if set, else the distribution's python3.11 when it can make a venv
# (Debian builds it with PGO and LTO: the 5 ms tick and the simulator run ~5 % faster than on an
# unoptimised build such as pyenv's default), else python3.
pick_python() {
    if [ -n "${LABCTL_PYTHON:-}" ]; then echo "$LABCTL_PYTHON"; return; fi
    if [ -x /usr/bin/python3.11 ] && /usr/bin/python3.11 -c "import ensurepip, venv" 2>/dev/null; then
        echo /usr/bin/python3.11; return
    fi
    echo python3
}
if [ ! -x .venv/bin/python ]; then
    "$(pick_python)" -m venv .venv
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
