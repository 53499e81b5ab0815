#!/usr/bin/env bash
# The confirmation runs results/calibration.md reports (frozen defaults, no overrides; one process
# at a time, in this order): idm and stopper 500 episodes, mpc 200, per evaluation seed.
set -u
cd "$(dirname "$0")/../.."
export PYTHONPATH="$PWD"
run() {  # planner seed episodes
  python scripts/calibrate.py --episodes "$3" --seed "$2" --planners "$1" \
    --json-out "results/calibration/$1_seed$2_n$3.json" > "results/calibration/$1_seed$2_n$3.log" 2>&1
}
run mpc 0 200
run idm 1 500
run idm 0 500
run stopper 0 500
run stopper 1 500
run mpc 1 200
