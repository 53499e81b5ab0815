#!/usr/bin/env bash
# The paper preset (issue 11), planner by planner into one store: the cells and their hashes are
# those of a single `capo grid --preset paper` call, which the last line makes (everything done
# is skipped; it writes the full tables and plots). Resumes after an interruption: rerun it.
# Peak memory and wall time per planner: results/paper/time-<planner>.txt (GNU time -v).
set -euo pipefail
cd "$(dirname "$0")/../.."
for planner in idm stopper mpc; do
  /usr/bin/time -v -o "results/paper/time-$planner.txt" \
    capo grid --preset paper --out results/paper --workers 2 "planners=[\"$planner\"]"
done
capo grid --preset paper --out results/paper --workers 2
