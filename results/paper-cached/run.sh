#!/usr/bin/env bash
# The paper preset on jaywalk version 1 (planner-derived weights computed in the first pass and reused, the control
# error on one step in 5, the MPC's final tolerance 1e-5), in two thirds into
# one store: idm + stopper, then mpc; the last call writes the full tables and plots (everything
# done is skipped). Resumes after an interruption: rerun it. Wall time and peak memory per third:
# $OUT/time-<third>.txt (GNU time -v; a resumed third appends a segment, so sum the segments).
# OUT (default results/paper-cached) lets the run write elsewhere, e.g. from a frozen checkout:
#   PYTHONPATH=<checkout> OUT=/work/paper2 results/paper-cached/run.sh
set -euo pipefail
cd "$(dirname "$0")/../.."
OUT=${OUT:-results/paper-cached}
mkdir -p "$OUT"
/usr/bin/time -a -v -o "$OUT/time-idm-stopper.txt" \
  python -m capo.cli grid --preset paper --out "$OUT" --workers 2 'planners=["idm","stopper"]' 'scenario="jaywalk@1"' --quiet
/usr/bin/time -a -v -o "$OUT/time-mpc.txt" \
  python -m capo.cli grid --preset paper --out "$OUT" --workers 2 'planners=["mpc"]' 'scenario="jaywalk@1"' --quiet
python -m capo.cli grid --preset paper --out "$OUT" --workers 2 'scenario="jaywalk@1"'
