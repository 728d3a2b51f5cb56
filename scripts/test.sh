#!/usr/bin/env bash
# The README's test command, as it is written there. Run from anywhere; works in the
# repository root. .ci/run calls this script so the two cannot drift apart.
set -euo pipefail
cd "$(dirname "$0")/.."

python -m venv .venv && . .venv/bin/activate && pip install -e '.[test]' && pytest -q
