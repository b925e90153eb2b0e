#!/usr/bin/env bash
# Create or reuse .venv and install helios-lpr with its test tools, the simulator, the bag
# reader and the ONNX export (`.[dev,sim,bags,onnx]`: tests/test_deploy_onnx.py runs in the
# default suite).
# Sourced by demo.sh and test.sh.
# torch comes first and explicitly as the CPU build: torch==$HELIOS_TORCH_VERSION (2.13.0) from
# PyTorch's CPU index ($HELIOS_TORCH_INDEX, https://download.pytorch.org/whl/cpu), so nothing pulls
# a CUDA build. Where that index cannot be reached, pip falls back to the wheels its own
# configuration names (find-links), after two retries. For a CUDA build set e.g.
# HELIOS_TORCH_INDEX=https://download.pytorch.org/whl/cu126.
# Everything else is pinned by constraints.txt ($HELIOS_CONSTRAINTS; set it empty for no pins).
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
CONSTRAINTS="${HELIOS_CONSTRAINTS-$ROOT/constraints.txt}"
if [ ! -f "$STAMP" ] || [ "$ROOT/pyproject.toml" -nt "$STAMP" ] \
  || { [ -n "$CONSTRAINTS" ] && [ "$CONSTRAINTS" -nt "$STAMP" ]; }; then
  python -m pip install -q --upgrade pip
  # torch alone from that index (--no-deps); its own dependencies come with the next install.
  python -m pip install -q --no-deps --retries 2 "torch==${HELIOS_TORCH_VERSION:-2.13.0}" \
    --index-url "${HELIOS_TORCH_INDEX:-https://download.pytorch.org/whl/cpu}"
  pins=()
  if [ -n "$CONSTRAINTS" ]; then
    pins=(-c "$CONSTRAINTS")
  fi
  python -m pip install -q "${pins[@]}" -e "${ROOT}[dev,sim,bags,onnx]"
  touch "$STAMP"
fi
