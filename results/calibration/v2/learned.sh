#!/usr/bin/env bash
# Jaywalk version 2's learned gate (issue 22; results/calibration.md, "Version 2"): each committed
# `nll` R2P2 checkpoint of results/v2 (the paper budget, one per training seed) on the same points
# as the references' gates (run.sh): test split, evaluation seeds 0 and 1, EPISODES (default 500)
# paired episodes per point, cruise 10 / 13 / 16 m/s and the road's limit, K = 1 (the cells' test-time
# K). One `capo frontier` call per point, written to <planner>-nll_t<training seed>-k1-s<seed>-c<cruise>.json
# beside the references'; a point already written is skipped, so rerunning resumes. PLANNERS (default
# idm) names the planners whose results/v2 cells are done. STORE (default results/v2), CRUISES (default
# "10 13 16 20.1168") and SCENARIO (point.sh's) let another world's gates use it
# (results/highway/gates/learned.sh).
# Summary (gate 3 among them): python scripts/v2_gates.py results/calibration/v2
set -euo pipefail
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
cd "$(dirname "$0")/../../.."
OUT=${OUT:-results/calibration/v2}
EPISODES=${EPISODES:-500}
PLANNERS=${PLANNERS:-idm}
STORE=${STORE:-results/v2}
CRUISES=${CRUISES:-10 13 16 20.1168}
. results/calibration/v2/point.sh
for planner in $PLANNERS; do
  for train in 0 1 2; do
    checkpoint=$(ls "$STORE"/checkpoints/"$planner"-nll-s"$train"-*.safetensors 2>/dev/null | head -1)
    if [ -z "$checkpoint" ]; then
      echo "no $STORE nll checkpoint for $planner seed $train: run $STORE/run.sh first" >&2
      exit 1
    fi
    for seed in 0 1; do
      for cruise in $CRUISES; do
        gate_point "$OUT/$planner-nll_t$train-k1-s$seed-c$cruise.json" "$planner" "$checkpoint" 1 "$cruise" "$seed"
      done
    done
  done
done
