#!/usr/bin/env bash
# Jaywalk version 2's gates (issue 22; results/calibration.md, "Version 2"): the references'
# safety-speed frontiers on the test split, every planner, evaluation seeds 0 and 1, EPISODES
# (default 500) paired episodes per point, cruise speeds 10 / 13 / 16 m/s and the road's limit
# (20.1168 m/s). One `capo frontier` call per point, written to <planner>-<predictor>-k<K>-s<seed>-c<cruise>.json;
# a point already written is skipped, so rerunning resumes. Cheap points first (constant
# velocity, then the oracle at K = 1, then at K = 5), seed 0 before seed 1.
# Summary: python scripts/v2_gates.py results/calibration/v2
set -euo pipefail
# One thread: beside other work on this 2-core machine torch's two OpenMP threads oversubscribe the
# cores and small tensor ops slow down by up to 300x (measured: isfinite on 56k elements 32 ms vs 0.1 ms).
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
cd "$(dirname "$0")/../../.."
OUT=${OUT:-results/calibration/v2}
EPISODES=${EPISODES:-500}
mkdir -p "$OUT"
. results/calibration/v2/point.sh
for seed in 0 1; do
  for ref in "constant_velocity 1" "oracle 1" "oracle 5"; do
    read -r predictor k <<< "$ref"
    for planner in idm stopper mpc; do
      for cruise in 10 13 16 20.1168; do
        gate_point "$OUT/$planner-$predictor-k$k-s$seed-c$cruise.json" "$planner" "$predictor" "$k" "$cruise" "$seed"
      done
    done
  done
done
