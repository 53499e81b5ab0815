# Sourced by run.sh and learned.sh: one gate point, written once.
# gate_point FILE PLANNER PREDICTOR K CRUISE SEED runs `capo frontier` on jaywalk version 2 (test split,
# EPISODES paired episodes) into FILE unless FILE is already written, and logs it to $OUT/progress.log.
gate_point() {
  local file=$1 planner=$2 predictor=$3 k=$4 cruise=$5 seed=$6
  [ -s "$file" ] && return 0
  python -m capo.cli frontier --scenario jaywalk@2 --planner "$planner" --predictor "$predictor" --k "$k" \
    --cruise "$cruise" --episodes "$EPISODES" --seed "$seed" --json > "$file.partial"
  mv "$file.partial" "$file"
  echo "$(date -u +%FT%TZ) $file" >> "$OUT/progress.log"
}
