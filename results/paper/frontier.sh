#!/usr/bin/env bash
# The frontier stage on the committed exact-weights store (issue 21): every cell is done, so this
# runs only the frontier points the store lacks (resumes after an interruption: rerun it), then
# writes the tables. Wall time and peak memory: $OUT/time-frontier.txt (GNU time -v).
set -euo pipefail
cd "$(dirname "$0")/../.."
OUT=${OUT:-results/paper}
/usr/bin/time -v -o "$OUT/time-frontier.txt" \
  python -m capo.cli grid --preset results/paper/grid.toml --out "$OUT" --workers 2 "$@"
