# Sourced by run.sh and learned.sh (and results/highway/gates/run.sh): one gate point, written once.
# gate_point FILE PLANNER PREDICTOR K CRUISE SEED runs `capo frontier` on $SCENARIO (default jaywalk@2;
# test split, EPISODES paired episodes) into FILE unless FILE is already written, and logs it to
# $OUT/progress.log. OPTIONS_<planner> (e.g. OPTIONS_idm="moving_obstacles=true"), when set, is passed
# as that planner's --planner-option. A point whose FILE.partial exists is being measured by another
# call running beside this one and is left to it (after a killed run, delete its stale .partial files).
gate_point() {
  local file=$1 planner=$2 predictor=$3 k=$4 cruise=$5 seed=$6
  [ -s "$file" ] || [ -e "$file.partial" ] && return 0
  local var="OPTIONS_$planner" options=()
  [ -n "${!var:-}" ] && options=(--planner-option "${!var}")
  python -m capo.cli frontier --scenario "${SCENARIO:-jaywalk@2}" --planner "$planner" "${options[@]}" \
    --predictor "$predictor" --k "$k" --cruise "$cruise" --episodes "$EPISODES" --seed "$seed" --json > "$file.partial"
  mv "$file.partial" "$file"
  echo "$(date -u +%FT%TZ) $file" >> "$OUT/progress.log"
}
