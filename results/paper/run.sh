#!/usr/bin/env bash
# The paper preset (issue 11), planner by planner into one store: the cells and their hashes are
# those of a single `capo grid --preset paper` call, which the last line makes (everything done
# is skipped; it writes the full tables and plots). Resumes after an interruption: rerun it.
# Peak memory and wall time per planner: $OUT/time-<planner>.txt (GNU time -v).
# OUT (default results/paper) lets the run write elsewhere, e.g. from a frozen checkout
# (git worktree) while the working tree changes: PYTHONPATH=<checkout> OUT=... run.sh
set -euo pipefail
cd "$(dirname "$0")/../.."
OUT=${OUT:-results/paper}
mkdir -p "$OUT"
for planner in idm stopper mpc; do
  /usr/bin/time -v -o "$OUT/time-$planner.txt" \
    python -m capo.cli grid --preset paper --out "$OUT" --workers 2 "planners=[\"$planner\"]"
done
python -m capo.cli grid --preset paper --out "$OUT" --workers 2
