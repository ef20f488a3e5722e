# Sourced by experiments/run_experiment.sh and tests/run_tests.sh: create or reuse .venv at the
# repo root with the pinned stack, and install COLMAP from Debian's packages when it is missing.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="$ROOT/.venv"
PY="${PYTHON:-python3}"

if ! "$PY" -c 'import sys; sys.exit(0 if sys.version_info[:2] in ((3, 10), (3, 11)) else 1)'; then
  echo "setup_env: need Python 3.10 or 3.11 (DGL 2.1.0 wheels); found $("$PY" --version 2>&1)" >&2
  exit 1
fi
[ -x "$VENV/bin/python" ] || "$PY" -m venv "$VENV"

# Reinstall only when the pins or the package metadata changed.
stamp="$(cat "$ROOT/constraints.txt" "$ROOT/setup.py" | sha256sum | cut -d' ' -f1)"
if [ "$(cat "$VENV/.dglmapsparse-stamp" 2>/dev/null)" != "$stamp" ]; then
  echo "setup_env: installing the pinned stack into $VENV (a few minutes the first time)" >&2
  "$VENV/bin/python" -m pip install -q -c "$ROOT/constraints.txt" "setuptools<70"
  "$VENV/bin/python" -m pip install -q -c "$ROOT/constraints.txt" -e "$ROOT[test]"
  echo "$stamp" > "$VENV/.dglmapsparse-stamp"
fi

if ! command -v colmap >/dev/null 2>&1; then
  echo "setup_env: COLMAP not found, installing Debian's colmap package" >&2
  SUDO=""; [ "$(id -u)" = 0 ] || SUDO="sudo"
  $SUDO apt-get update -q >&2
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -q colmap >&2
fi

export PATH="$VENV/bin:$PATH"
export DGLBACKEND=pytorch
export DGLMAPSPARSE_ROOT="$ROOT"
