#!/usr/bin/env bash
# The exact-weights paper preset (weights every batch, control error every step, MPC eps_refine
# 1e-7), planner by planner into one store: the cells and their hashes are those of a single
# `capo grid --preset paper` call, which the last line makes (everything done is skipped; it writes
# the full tables and plots). Resumes after an interruption: rerun it. That preset is the one of
# commit eff3656, so run this from a checkout of it (results/README.md, "How to reproduce").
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
