#!/usr/bin/env bash
# The README's test command: set up .venv (pinned stack + COLMAP), then run the test suite.
source "$(dirname "${BASH_SOURCE[0]}")/../experiments/setup_env.sh"
cd "$ROOT"
# two workers, one per core of the 2-core machines the suite is sized for; a file's tests stay on
# one worker (its module fixtures are built once, and test_jobs.py's README scheduler port is its own)
exec python -m pytest -q -n 2 --dist loadfile tests "$@"
