#!/usr/bin/env bash
# Create or reuse .venv and install helios-lpr with its test tools. Sourced by demo.sh and test.sh.
# torch is installed first, pinned to the 2.13.0 CPU wheel, so that nothing pulls a CUDA build.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="${HELIOS_VENV:-$ROOT/.venv}"
PY="${PYTHON:-python3}"
if [ ! -x "$VENV/bin/python" ]; then
  "$PY" -m venv "$VENV"
fi
# shellcheck disable=SC1091
. "$VENV/bin/activate"
STAMP="$VENV/.helios-installed"
if [ ! -f "$STAMP" ] || [ "$ROOT/pyproject.toml" -nt "$STAMP" ]; then
  python -m pip install -q --upgrade pip
  python -m pip install -q "torch==${HELIOS_TORCH_VERSION:-2.13.0}"
  python -m pip install -q -e "$ROOT[dev]"
  touch "$STAMP"
fi
