"""The comparison benchmark pipeline, reduced to ukbench_subset so it cannot rot (the full ie_tower
runs are documented commands in benchmarks/, not tests)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))


def test_compare_pipeline_on_ukbench(ukbench_dir: Path, tmp_path: Path, vgg16_gem64):
    import eval_compare as C

    from vforest.builder.datasets import load_dataset

    model_path, model = vgg16_gem64
    ds = load_dataset("ukbench_subset", ukbench_dir.parent)
    label = "VGG16 RANDOM-INIT 64px GeM"
    rows = C.run_compare({"given": ds}, {"vgg": C.Backbone(label, str(model_path), "compact")}, workdir=tmp_path / "work",
                         words=(100,), ks=(2,), ls=(1, 2), sweep_words=100, flat_totals=False,
                         local={"max_features": 300, "max_side": 400}, log=lambda s: None)
    assert (tmp_path / "work" / "feature_cache").is_dir()  # one extraction served every build
    methods = {r["method"] for r in rows}
    assert {"global kNN (exhaustive)", "flat BoW", "DCNN-vForest"} <= methods
    chance = 3 / 55
    flat = next(r for r in rows if r["method"] == "flat BoW")
    assert flat["recall@1"] > 3 * chance, flat  # SIFT BoW finds other views of the same object
    assert flat["ukbench_score"] > 1.5
    forest = [r for r in rows if r["method"] == "DCNN-vForest"]
    assert {r["l"] for r in forest} == {1, 2} and all(r["k"] == 2 for r in forest)
    # visiting every cluster searches the whole database: well above chance (it need not equal flat BoW:
    # per-cluster trees and per-cluster score normalisation differ)
    full = next(r for r in forest if r["l"] == 2 and r["merge"] == "bow")
    assert full["recall@1"] > 3 * chance, full
    one = next(r for r in forest if r["l"] == 1 and r["merge"] == "bow")
    assert one["recall@1"] > 2 * chance, one
    for r in rows:
        assert 0.0 <= r["recall@1"] <= r["recall@5"] <= r["recall@10"] <= 1.0
        assert r["search_ms_p50"] > 0
    md = C.markdown_table(rows)
    assert md.count("\n") == len(rows) + 1
    assert C.verdict(rows, "given", label)
    made = C.plots(rows, tmp_path, "given", label, 100)
    assert all((tmp_path / m).stat().st_size > 1000 for m in made)
