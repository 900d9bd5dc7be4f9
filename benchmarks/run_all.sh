#!/usr/bin/env bash
# Full evaluation benchmarks (documented commands, not tests). Caches go to /tmp/vforest_cache
# (VFOREST_CACHE), never into the repository; summaries + PNG plots land in benchmarks/results/.
# Expect tens of minutes on 2 CPU cores.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
OUT=${OUT:-benchmarks/results}

# 1. features: the raw CNN caches of the backbone comparison and the RootSIFT cache of the scale benchmark
# (the bundle benchmarks share the builder's own feature cache, /tmp/vforest_cache/features)
$PY benchmarks/method_common.py
$PY benchmarks/eval_common.py effnet_gem vgg16rand_gem vgg16rand_flatten vgg16rand_gem128 vgg16rand_flatten128

# 1b. global-descriptor-only kNN per backbone / preset (full query sets)
$PY benchmarks/eval_backbones.py --out "$OUT"

# 2. DCNN-vForest vs flat BoW vs global kNN (Figs. 6-9), backbones and presets
$PY benchmarks/eval_compare.py --out "$OUT" \
    --backbones effnet_gem:compact,vgg16rand_gem:compact,vgg16rand_flatten:paper \
    --protocols given,cross-clip --words 100,256,512,1000 --ks 10,25

# 2b. merge weight x visited clusters, accuracy, reach and interleaved search timing
$PY benchmarks/method_merge.py --out "$OUT"

# 3. scale (synthetic databases with ie_tower statistics)
$PY benchmarks/eval_scale.py --out "$OUT" --sizes 2000,10000,50000,100000

# 4. a real bundle through the CLI (build from the gallery CSV, then evaluate)
$PY -m vforest.sdk.cli eval --dataset ie_tower --write-build-csv /tmp/vforest_cache/ie_gallery.csv
$PY -m vforest.sdk.cli build ../shared/datasets/ie_tower/data --metadata /tmp/vforest_cache/ie_gallery.csv \
    --model /tmp/vforest_cache/eval_effnet_gem.onnx -o /tmp/vforest_cache/ie_tower.vfb --clusters 10 \
    --branching 10 --depth 3 --workers 2
for proto in given cross-clip; do
  $PY -m vforest.sdk.cli eval --dataset ie_tower --bundle /tmp/vforest_cache/ie_tower.vfb --protocol "$proto" \
      --visit 3 --top-k 10 --json "/tmp/vforest_cache/eval_ie_tower_$proto.json"
done
