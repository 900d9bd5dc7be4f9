#!/usr/bin/env bash
# ORB trees of depth 4 and 5 on the two small sets, flat (k = 1) and forest (k auto), through `vforest build`
# and `vforest eval` (given split). Needs the gallery CSVs eval_routing.py writes to /tmp/vforest_cache/eval_routing/
# and its model /tmp/vforest_cache/eval_effnet_gem.onnx. Figures: benchmarks/results/query_orb_depth.md.
set -e
M=/tmp/vforest_cache/eval_effnet_gem.onnx
O=/tmp/vforest_cache/orb_small_depth; mkdir -p $O
D=${VFOREST_DATA:-../shared/datasets}
for set in ukbench_subset vprbench_corridor; do
  root=$D/$set; [ $set = vprbench_corridor ] && root=$D/$set/datasets/corridor; csv=/tmp/vforest_cache/eval_routing/$set.csv
  for depth in 4 5; do for k in 1 auto; do
    out=$O/${set}_orb_L${depth}_k$k.vfb
    [ -f $out ] || .venv/bin/python -m vforest.sdk.cli build $root --metadata $csv --model $M -o $out --features orb --clusters $k --depth $depth --quiet --zstd-level 3 >/dev/null
    .venv/bin/python -m vforest.sdk.cli eval --dataset $set --bundle $out --json $O/${set}_orb_L${depth}_k$k.json --quiet > /dev/null 2>&1 || echo "eval failed $out"
    .venv/bin/python -c "
import json; d=json.load(open('$O/${set}_orb_L${depth}_k$k.json')); r=d.get('results',d)
print('$set orb depth=$depth k=$k', round(100*r['recall@1'],1), r.get('ukbench_score'), r['bundle']['n_clusters'], r['bundle']['size_bytes'])"
  done; done
done
