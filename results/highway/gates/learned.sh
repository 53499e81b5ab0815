#!/usr/bin/env bash
# The highway's learned gate (issue 23; results/highway/calibration.md, "Version 2: the gates"): each
# committed `nll` R2P2 checkpoint of results/highway (the paper budget, one per training seed) on the
# points of the references' gates (run.sh): highway@2's test split, evaluation seeds 0 and 1, EPISODES
# (default 500) paired episodes per point, cruise 16 / 20 / 24 / 30 m/s, K = 1 (the cells' test-time
# K), idm with its moving-obstacle option; jaywalk's learned gate (results/calibration/v2/learned.sh)
# pointed at this world. PLANNERS (default idm) names the planners whose results/highway nll cells
# are done (results/highway/run.sh). Rerunning resumes.
# Summary (gate 3 among them): python scripts/v2_gates.py results/highway/gates --limit 30 --targets 14,15,16,17
set -euo pipefail
cd "$(dirname "$0")/../../.."
OUT=results/highway/gates STORE=results/highway SCENARIO=highway@2 OPTIONS_idm="moving_obstacles=true" \
  CRUISES="16 20 24 30" exec bash results/calibration/v2/learned.sh
