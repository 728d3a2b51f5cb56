#!/usr/bin/env bash
# The README's main command, as it is written there: install, then fit the twin to test 6.
set -euo pipefail
cd "$(dirname "$0")/.."

python -m venv .venv && . .venv/bin/activate && pip install -e . && capper-tune fit --test 6
