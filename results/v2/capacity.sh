#!/usr/bin/env bash
# Issue 22 item 4, the capacity sweep: R2P2's width (train.hidden 16 and 32; 64 is the paper preset's,
# whose idm nll / cf_max cells are results/v2's own, hash for hash) for nll against cf_max on idm,
# 3 seeds, with the paper preset's frontier stage for those two arms, on jaywalk version 2. One
# store per width under results/v2/capacity-h<width>; each links results/v2/datasets, whose
# content-keyed expert data are the same for every width (collection does not depend on the model),
# so only pretraining, training and evaluation run. Resumes: rerun it. Run after results/v2/run.sh
# has collected idm's data (else each store collects it afresh into the shared folder).
# The last step writes results/v2/capacity/frontier_sweep.{md,json,png}.
set -euo pipefail
cd "$(dirname "$0")/../.."
mkdir -p results/v2/datasets
for hidden in 16 32; do
  out="results/v2/capacity-h$hidden"
  mkdir -p "$out"
  [ -e "$out/datasets" ] || ln -s ../datasets "$out/datasets"
  /usr/bin/time -a -v -o "$out/time.txt" \
    python -m capo.cli grid --preset paper --out "$out" --workers 2 'scenario="jaywalk@2"' 'planners=["idm"]' \
      'objectives=["nll","cf_max"]' 'baselines=[]' "train.hidden=$hidden" \
      'frontier.objectives=["nll","cf_max"]' 'frontier.baselines=[]'
done
# The sweep at matched speed: nll and cf_max per width (16, 32 and the paper store's 64) in one bootstrap,
# each width's cf_max − nll and its gain against width 64's (capo.report.frontier_sweep).
python -m capo.cli frontier-sweep results/v2/capacity-h16 results/v2/capacity-h32 results/v2 \
  --field train.hidden --planner idm --arm cf_max --reference nll --out results/v2/capacity
