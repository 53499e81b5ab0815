#!/usr/bin/env bash
# The comparison on the highway (issue 23): the paper preset (3 training seeds x 300 paired test
# episodes per cell, all eight objectives, the oracle and constant velocity) with its frontier stage
# on highway@2 (named explicitly so the store keeps its meaning if the default moves), idm with its
# moving-obstacle option (the IDM of the gates: results/highway/gates/run.sh). The frontier's cruise
# speeds are the highway's: 16 / 20 / 24 m/s and the road's limit, 30 m/s (the cells' own rows), K = 5
# at 20 and 30 m/s, the oracle also at K = 1 (results/highway/calibration.md: where constant velocity
# and the oracle share speeds). Planner by planner into one store with the frontier held back
# (frontier.cruise_speeds=[]: every planner's cells first), then one call over all that runs the
# frontier and writes the full tables and plots. Resumes after an interruption: rerun it.
# PLANNERS (default "idm stopper mpc") limits the cell calls, e.g. PLANNERS=idm for the learned gate.
# Wall time and peak memory per planner: $OUT/time-<planner>.txt (GNU time -v, appended per segment).
set -euo pipefail
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
cd "$(dirname "$0")/../.."
OUT=${OUT:-results/highway}
WORKERS=${WORKERS:-2}
mkdir -p "$OUT"
HIGHWAY=('scenario="highway@2"' 'planner_options.idm.moving_obstacles=true' 'frontier.cruise_speeds=[16.0, 20.0, 24.0]'
         'frontier.extra_k_speeds=[20.0, 30.0]')
for planner in ${PLANNERS:-idm stopper mpc}; do
  /usr/bin/time -a -v -o "$OUT/time-$planner.txt" \
    python -m capo.cli grid --preset paper --out "$OUT" --workers "$WORKERS" "planners=[\"$planner\"]" "${HIGHWAY[@]}" \
      'frontier.cruise_speeds=[]' --quiet
done
if [ -n "${PLANNERS:-}" ]; then  # a partial call stops before the frontier
  # Its grid call wrote tables and plots of its own planners only: rewrite them for the whole store.
  for format in md:md latex:tex csv:csv json:json; do
    python -m capo.cli table "$OUT" --format "${format%%:*}" > "$OUT/table.${format##*:}"
  done
  python -m capo.cli plot "$OUT" > /dev/null
  exit 0
fi
/usr/bin/time -a -v -o "$OUT/time-frontier.txt" \
  python -m capo.cli grid --preset paper --out "$OUT" --workers "$WORKERS" "${HIGHWAY[@]}"
