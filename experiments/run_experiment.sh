#!/usr/bin/env bash
# The README's first command: set up .venv (pinned stack + COLMAP), then run an experiment.
#   experiments/run_experiment.sh            the embedded default
#   experiments/run_experiment.sh slice4     Extended CMU Seasons slice 4 (downloaded by the user)
source "$(dirname "${BASH_SOURCE[0]}")/setup_env.sh"
cd "$ROOT"
exec python experiments/run_experiment.py "$@"
