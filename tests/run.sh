#!/usr/bin/env bash
# Sets up .venv (and headless Chromium for the dashboard's browser test) and runs the whole
# test suite, its files spread over parallel workers (pytest-xdist, one per CPU; SD_TEST_WORKERS=N
# sets how many, 0 runs them all in this process). Extra arguments go to pytest.
set -euo pipefail
cd "$(dirname "$0")/.."
bash deploy/setup.sh --test
if ! command -v chromium >/dev/null 2>&1 && [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
  echo "tests/run.sh: installing Debian's chromium for the browser test" >&2
  (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null) \
    || echo "tests/run.sh: could not install chromium; the browser tests will be skipped" >&2
fi
export MUJOCO_GL=${MUJOCO_GL:-egl}
exec .venv/bin/python -m pytest -n "${SD_TEST_WORKERS:-auto}" --dist loadfile "$@"
