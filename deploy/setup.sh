#!/usr/bin/env bash
# Creates .venv (if missing) and installs the project with the CPU build of PyTorch.
# `bash deploy/setup.sh` for running, `bash deploy/setup.sh --test` adds the test tools.
# Idempotent, and quick when already set up (a stamp file newer than pyproject.toml/setup.py).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$PY" -m venv .venv

fresh() { [ -f "$1" ] && [ "$1" -nt pyproject.toml ] && [ "$1" -nt setup.py ]; }
if [ "${1:-}" = "--test" ]; then
  extras="[test]"; fresh .venv/.installed-test && exit 0
else
  extras=""; { fresh .venv/.installed || fresh .venv/.installed-test; } && exit 0
fi
.venv/bin/python -m pip install -q --upgrade pip
# torch first and pinned: 2.13.0 is the CPU build; a bare `torch` would pull a multi-GB CUDA build.
.venv/bin/python -m pip install -q "torch==${TORCH_VERSION:-2.13.0}"
.venv/bin/python -m pip install -q -e ".${extras}"
touch ".venv/.installed${extras:+-test}"
