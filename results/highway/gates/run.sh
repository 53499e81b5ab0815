#!/usr/bin/env bash
# The highway scenario's gates (issue 23; results/highway/calibration.md, "Version 2: the gates"): the
# references' safety-speed frontiers on highway@2's test split, every planner (idm with its
# moving-obstacle option, as the highway preset runs it), evaluation seeds 0 and 1, EPISODES (default
# 500) paired episodes per point. Constant velocity at cruise 14 / 16 / 18 / 20 / 24 / 30 m/s (30: the
# road's limit, the default cruise speed), the oracle at K = 1 at 14 / 18 / 22 / 30 and at K = 5 (its
# default K) at 18 / 30. One `capo frontier` call per point, written to
# <planner>-<predictor>-k<K>-s<seed>-c<cruise>.json; a point already written is skipped, so rerunning
# resumes. Cheap points first, seed 0 before seed 1; SEEDS="1" runs one seed (two such calls run the
# seeds side by side).
# Summary: python scripts/v2_gates.py results/highway/gates --limit 30 --targets 14,15,16,17
set -euo pipefail
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
cd "$(dirname "$0")/../../.."
OUT=${OUT:-results/highway/gates}
EPISODES=${EPISODES:-500}
SCENARIO=highway@2
OPTIONS_idm="moving_obstacles=true"
mkdir -p "$OUT"
. results/calibration/v2/point.sh
for seed in ${SEEDS:-0 1}; do
  for ref in "constant_velocity 1 14 16 18 20 24 30" "oracle 1 14 18 22 30" "oracle 5 18 30"; do
    read -r predictor k cruises <<< "$ref"
    for planner in idm stopper mpc; do
      for cruise in $cruises; do
        gate_point "$OUT/$planner-$predictor-k$k-s$seed-c$cruise.json" "$planner" "$predictor" "$k" "$cruise" "$seed"
      done
    done
  done
done
