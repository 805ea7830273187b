#!/usr/bin/env bash
# Set up (if needed) and run the paper's experiment 1 on the built-in simulator.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
exec .venv/bin/labctl sim "${@:-paper-exp1-adrc}"
