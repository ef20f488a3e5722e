#!/usr/bin/env bash
# The README's test command: set up .venv (pinned stack + COLMAP), then run the test suite.
source "$(dirname "${BASH_SOURCE[0]}")/../experiments/setup_env.sh"
cd "$ROOT"
exec python -m pytest -q tests "$@"
