#!/usr/bin/env bash
# The full confirmation planned for results/calibration.md (not run for mpc, which has 200 episodes
# per seed in run_now.sh): 500 test episodes per evaluation seed (0 and 1), oracle (K=5) and constant
# velocity, one process at a time, frozen defaults (no overrides).
set -u
cd "$(dirname "$0")/../.."
export PYTHONPATH="$PWD"
for planner in idm stopper mpc; do
  for seed in 0 1; do
    python scripts/calibrate.py --episodes 500 --seed "$seed" --planners "$planner" \
      --json-out "results/calibration/${planner}_seed${seed}.json" > "results/calibration/${planner}_seed${seed}.log" 2>&1
  done
done
