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
# The tests need the mocap extra (libmotioncapture's mock backend). It has no wheel for Linux
# aarch64: there the install goes on without it and the motion-capture tests skip, except under
# CI=true, where a missing extra fails the setup.
if ! .venv/bin/python -c "import labctl, pytest, hypothesis, motioncapture" 2>/dev/null || [ "${CI:-}" = "true" ]; then
    .venv/bin/python -m pip install --quiet --upgrade pip
    if ! .venv/bin/python -m pip install --quiet -e ".[test,mocap]"; then
        if [ "${CI:-}" = "true" ]; then
            echo "error: pip install -e '.[test,mocap]' failed" >&2
            exit 1
        fi
        echo "warning: labctl[mocap] (motioncapture) did not install here; the motion-capture tests will skip" >&2
        .venv/bin/python -m pip install --quiet -e ".[test]"
    fi
fi
# System tools the tests use: socat (a pty pair stands in for /dev/rfcommN) and cc (C codec).
# Optional for the simulator and the daemon: a failed install (no root, apt busy, no network)
# warns and goes on; the tests that need a missing tool skip and say why, except under CI=true,
# where the suite refuses to start without them (tests/conftest.py).
install_system_tool() {
    local tool="$1" package="$2" attempt
    command -v "$tool" >/dev/null 2>&1 && return 0
    if [ "$(id -u)" != "0" ] || ! command -v apt-get >/dev/null 2>&1; then
        echo "warning: $tool not found; tests that need it will be skipped (apt-get install $package)" >&2
        return 0
    fi
    for attempt in 1 2 3; do
        if apt-get -o DPkg::Lock::Timeout=20 update -qq >/dev/null 2>&1 \
            && apt-get -o DPkg::Lock::Timeout=20 install -y -qq "$package" >/dev/null 2>&1; then
            return 0
        fi
        echo "warning: apt-get install $package failed (attempt $attempt of 3; apt busy or offline?)" >&2
        sleep $((attempt * ${LABCTL_APT_RETRY_S:-2}))
    done
    echo "warning: $tool not installed; tests that need it will be skipped (apt-get install $package)" >&2
    return 0
}
install_system_tool socat socat
