# Sourced by scripts/demo.sh and scripts/test.sh: creates .venv/ at the repository root if missing and
# installs the project into it. torch is installed first, pinned, so pip takes the CPU wheel that lies
# on disk instead of resolving a multi-GB CUDA build (see docs/STACK.md).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
PYTHON="${PYTHON:-python3}"
VENV="$ROOT/.venv"
STAMP="$VENV/.installed-$(cat pyproject.toml | sha256sum | cut -c1-16)"
if [ ! -x "$VENV/bin/python" ]; then
  echo "creating $VENV" >&2
  "$PYTHON" -m venv "$VENV"
fi
if [ ! -f "$STAMP" ]; then
  if ! "$VENV/bin/python" -m pip --version > /dev/null 2>&1; then
    echo "recreating $VENV (its creation was interrupted: no pip in it)" >&2
    "$PYTHON" -m venv --clear "$VENV"
  fi
  echo "installing the project into $VENV (first run only; a few minutes)" >&2
  "$VENV/bin/python" -m pip install -q --upgrade pip
  "$VENV/bin/python" -m pip install -q "torch==2.13.0"
  "$VENV/bin/python" -m pip install -q -e ".[dev]"
  rm -f "$VENV"/.installed-*
  touch "$STAMP"
fi
export PATH="$VENV/bin:$PATH"
export OMP_WAIT_POLICY="${OMP_WAIT_POLICY:-PASSIVE}"  # see flows/runtime.py QUIET_ENV
export DO_NOT_TRACK=1 PREFECT_SERVER_ANALYTICS_ENABLED=false DASK_LOGGING__DISTRIBUTED=warning
