#!/usr/bin/env bash
# The README's main command. Sets up .venv on first use (deploy/setup.sh: a few minutes, once), then
# runs the stack of deploy/compose.yaml as local processes with selfdreamer-launch: the cloud learner
# (the CPU-friendly `small` preset, with the Zenoh router inside), 2 edges with P=2 on
# finger_spin, and the live dashboard, whose address it prints. Ctrl-C stops everything in
# order and writes <logdir>/report.html.
#
#   bash deploy/run.sh [--scale edge=3] [--logdir runs/local] [-e SD_TASK=reacher_easy] ...
#   bash deploy/run.sh status            # what the running launcher runs (another terminal)
#
# Knobs (environment or -e): SD_TASK, SD_PRESET, SD_ALGO, SD_DEVICE, SD_CONFIG, SD_EDGES,
# SD_MASK_PERIOD, SD_WORKERS, SD_LEARNERS, SD_RUN, SD_ZENOH_PORT (7447), SD_DASHBOARD_PORT (8080),
# SD_BIND_HOST (127.0.0.1; 0.0.0.0 lets edges on other machines connect).
set -euo pipefail
cd "$(dirname "$0")/.."
bash deploy/setup.sh
export MUJOCO_GL=${MUJOCO_GL:-egl}
exec .venv/bin/selfdreamer-launch "$@"
