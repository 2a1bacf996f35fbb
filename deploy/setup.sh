#!/usr/bin/env bash
# Creates .venv (if missing) and installs the project with the versions of requirements.lock.
# `bash deploy/setup.sh` for running, `bash deploy/setup.sh --test` adds the test tools.
# Idempotent, and quick when already set up (a stamp file newer than pyproject.toml, setup.py and
# requirements.lock).
#
# PyTorch (torch==${TORCH_VERSION:-2.13.0}):
# - no NVIDIA GPU (`nvidia-smi` missing or failing): the CPU build, from PyTorch's CPU wheel index
#   (https://download.pytorch.org/whl/cpu, with pip's own index for everything else). Where that
#   index cannot be reached, or pip is configured with an index of its own (a mirror, PIP_INDEX_URL),
#   the plain pinned install from pip's configured index, and a note saying so.
# - an NVIDIA GPU: the default build from pip's index, which on Linux is the CUDA build; then
#   `-e SD_DEVICE=cuda` (the cloud's `--device cuda`) trains on the GPU. TORCH_INDEX picks another
#   wheel index in both cases, e.g. TORCH_INDEX=https://download.pytorch.org/whl/cu126 for an older
#   driver, or TORCH_INDEX=https://download.pytorch.org/whl/cpu for the CPU build on a GPU machine.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$PY" -m venv .venv

fresh() { [ -f "$1" ] && [ "$1" -nt pyproject.toml ] && [ "$1" -nt setup.py ] \
          && { [ ! -f requirements.lock ] || [ "$1" -nt requirements.lock ]; }; }
if [ "${1:-}" = "--test" ]; then
  extras="[test]"; fresh .venv/.installed-test && exit 0
else
  extras=""; { fresh .venv/.installed || fresh .venv/.installed-test; } && exit 0
fi
.venv/bin/python -m pip install -q --upgrade pip
# The lock as constraints, less its torch line: torch's pin is TORCH_VERSION's.
lock=
if [ -f requirements.lock ]; then
  grep -v '^torch==' requirements.lock > .venv/constraints.txt
  lock="-c .venv/constraints.txt"
fi
torch="torch==${TORCH_VERSION:-2.13.0}"
pip_index() {   # pip's configured index, empty for the default (PyPI)
  local url=${PIP_INDEX_URL:-$(.venv/bin/python -m pip config list 2>/dev/null \
                               | sed -n "s/^[a-z:]*\.index-url='\(.*\)'$/\1/p" | tail -n 1)}
  case "${url%/}" in https://pypi.org/simple|https://pypi.python.org/simple) url= ;; esac
  echo "$url"
}
configured=$(pip_index)
reachable() { .venv/bin/python -c "import sys, urllib.request; urllib.request.urlopen(sys.argv[1], timeout=10)" \
                "${1%/}/torch/" >/dev/null 2>&1; }
index=${TORCH_INDEX:-}
if [ -z "$index" ] && ! { command -v nvidia-smi >/dev/null 2>&1 && nvidia-smi >/dev/null 2>&1; }; then
  if [ -z "$configured" ]; then
    index=https://download.pytorch.org/whl/cpu
  else
    echo "deploy/setup.sh: pip has its own index ($configured); $torch from there" >&2
  fi
fi
if [ -n "$index" ] && ! reachable "$index"; then
  echo "deploy/setup.sh: $index cannot be reached; $torch from pip's configured index instead" \
       "(PyPI's Linux torch is the CUDA build, several GB)" >&2
  index=
fi
if [ -n "$index" ]; then
  # torch from that index, everything else from pip's own (PyPI unless configured otherwise)
  .venv/bin/python -m pip install -q "$torch" $lock --index-url "$index" \
      --extra-index-url "${configured:-https://pypi.org/simple}" \
    || { echo "deploy/setup.sh: $torch from $index failed; trying pip's configured index" >&2; index=; }
fi
[ -n "$index" ] || .venv/bin/python -m pip install -q "$torch" $lock
.venv/bin/python -m pip install -q $lock -e ".${extras}"
touch ".venv/.installed${extras:+-test}"
