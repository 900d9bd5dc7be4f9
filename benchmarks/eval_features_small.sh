#!/usr/bin/env bash
# ORB and RootSIFT on the two small sets (ukbench_subset, vprbench_corridor), flat (k = 1) and forest
# (k auto), each through `vforest build` and `vforest eval` (the shipped query path; given split).
#   bash benchmarks/eval_features_small.sh    (needs the gallery CSVs eval_routing.py writes to
#   /tmp/vforest_cache/eval_routing/, and its model /tmp/vforest_cache/eval_effnet_gem.onnx)
# Results: benchmarks/results/eval_features_small.md (written by hand from the JSON files in $O).
set -e
M=/tmp/vforest_cache/eval_effnet_gem.onnx
O=/tmp/vforest_cache/orb_small; mkdir -p $O
D=/work/shared/datasets
for kind in orb rootsift; do
for set in ukbench_subset vprbench_corridor; do
  root=$D/$set; [ $set = vprbench_corridor ] && root=$D/$set/datasets/corridor; csv=/tmp/vforest_cache/eval_routing/$set.csv
  for k in 1 auto; do
    out=$O/${set}_${kind}_k$k.vfb
    [ -f $out ] || .venv/bin/python -m vforest.sdk.cli build $root --metadata $csv --model $M -o $out --features $kind --clusters $k --quiet --zstd-level 3 >/dev/null
    .venv/bin/python -m vforest.sdk.cli eval --dataset $set --bundle $out --json $O/${set}_${kind}_k$k.json --quiet > /dev/null 2>&1 || echo "eval failed $out"
    .venv/bin/python -c "
import json,sys; d=json.load(open('$O/${set}_${kind}_k$k.json'));
r=d.get('results',d); print('$set $kind k=$k', {k:v for k,v in (r.items() if isinstance(r,dict) else []) if k in ('recall@1','ukbench_score','place_vote_accuracy')})" 2>&1 | head -3
  done
done
done
