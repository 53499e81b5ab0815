#!/usr/bin/env bash
# The comparison on jaywalk version 2 (issue 22): the paper preset (3 training seeds x 300 paired
# test episodes per cell, all eight objectives, the oracle and constant velocity) with its frontier
# stage (capo/presets/paper.toml: cruise 11 / 14 / 17 m/s and the limit, K = 5 at 14 m/s and the
# limit), on the default world, version 2 (named explicitly so the store keeps its meaning if the
# default moves). Planner by planner into one store, then one call over all (everything done is
# skipped) with the frontier stage held back (frontier.cruise_speeds=[]: every planner's cells
# first), then one call over all that runs the frontier and writes the full tables and plots.
# Resumes after an interruption: rerun it.
# Wall time and peak memory per planner: $OUT/time-<planner>.txt (GNU time -v, appended per segment).
set -euo pipefail
cd "$(dirname "$0")/../.."
OUT=${OUT:-results/v2}
mkdir -p "$OUT"
for planner in idm stopper mpc; do
  /usr/bin/time -a -v -o "$OUT/time-$planner.txt" \
    python -m capo.cli grid --preset paper --out "$OUT" --workers 2 "planners=[\"$planner\"]" 'scenario="jaywalk@2"' \
      'frontier.cruise_speeds=[]' --quiet
done
/usr/bin/time -a -v -o "$OUT/time-frontier.txt" \
  python -m capo.cli grid --preset paper --out "$OUT" --workers 2 'scenario="jaywalk@2"'
