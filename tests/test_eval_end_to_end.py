"""Reduced end-to-end `vforest eval` on ukbench_subset: real export_model (VGG16 RANDOM-INIT, 64 px),
real build_bundle, real Index queries, then the metrics must be sane (well above chance)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from vforest.builder import evaluation as E
from vforest.builder.datasets import load_dataset, write_build_csv


@pytest.fixture(scope="module")
def ukb_bundle(ukbench_dir: Path, tmp_path_factory, vgg16_gem64):
    from vforest.builder.build import BuildConfig, build_bundle

    work = tmp_path_factory.mktemp("eval_e2e")
    model = vgg16_gem64[0]
    ds = load_dataset("ukbench_subset", ukbench_dir.parent)
    csv_path = work / "gallery.csv"
    assert write_build_csv(ds, csv_path) == 56
    cfg = BuildConfig.preset("compact", clusters=2, branching=8, depth=3, max_features=400, max_side=400,
                             zstd_level=3, embed_model=True)
    out = work / "ukb.vfb"
    build_bundle(ds.image_root, out, metadata_csv=csv_path, model_path=model, config=cfg, progress=False)
    return out, ukbench_dir.parent, work


def test_eval_cli_ukbench_sane_numbers(ukb_bundle, capsys):
    bundle, root, work = ukb_bundle
    out_json = work / "eval.json"
    rc = E.main(["--dataset", "ukbench_subset", "--bundle", str(bundle), "--data-root", str(root),
                 "--visit", "2", "--top-k", "10", "--json", str(out_json), "--quiet"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "Recall@1" in text and "UKBench score" in text and "RANDOM-INIT" in text
    res = json.loads(out_json.read_text())
    assert res["n_queries"] == 56 and res["bundle"]["n_images_matched"] == 56
    # chance: Recall@1 = 3/55 = 5.5 %, UKBench score ~ 1 + 3 * 3/55 = 1.16
    assert res["recall@1"] > 3 * res["chance"]["recall@1"], res
    assert res["recall@10"] >= res["recall@5"] >= res["recall@1"]
    assert res["ukbench_score"] > 1.8, res  # the database holds the query image (the standard protocol)
    # the query left out: other views only (at most 3), fewer than the standard score, which also finds the query
    assert 0.0 <= res["ukbench_held_out_score"] < res["ukbench_score"], res
    assert len(res["right_at_1"]) == 56 and sum(res["right_at_1"]) == round(56 * res["recall@1"])  # per query, paired tests
    assert 0.0 < res["mAP@10"] <= 1.0
    lat = res["latency_ms"]
    assert lat["total"]["p50"] > 0 and lat["search"]["p95"] >= lat["search"]["p50"]
    assert res["open_ms"] > 0 and res["bundle"]["size_bytes"] > 0
    # the place vote runs over the same hits as the ranking, the query's own image excluded: it can only
    # be right when a correct image is among the top 10 (with the query voting for itself it would be ~1)
    assert 0.0 < res["place_vote_accuracy"] <= res["recall@10"]


def test_eval_limit_and_single_cluster_route(ukb_bundle):
    bundle, root, _ = ukb_bundle
    ds = load_dataset("ukbench_subset", root).limit(12)
    res = E.evaluate_bundle(ds, bundle, top_k=5, visit=1)
    assert res["n_queries"] == 12 and res["query"]["mean_clusters_visited"] == 1.0
    assert "recall@10" not in res and "recall@5" in res


def test_eval_refuses_a_bundle_of_another_dataset(ukb_bundle, corridor_dir: Path):
    bundle, _, _ = ukb_bundle
    ds = load_dataset("vprbench_corridor", corridor_dir.parent)
    with pytest.raises(E.EvalError, match="matches a gallery image"):
        E.evaluate_bundle(ds, bundle)


def test_eval_bad_arguments_are_clear_errors(tmp_path: Path, capsys):
    """Needs no dataset: a registered name that is not there, an unknown name, a small CSV dataset in tmp_path."""
    from vforest.sdk.cli import main as cli

    ds_csv = tmp_path / "ds.csv"
    ds_csv.write_text("image,place,split\na.png,p1,gallery\nb.png,p1,query\n")
    assert cli(["eval", "--dataset", "nosuch", "--bundle", "x.vfb"]) == 2
    assert capsys.readouterr().err.strip() == ("vforest eval: error: unknown dataset 'nosuch': use one of ie_tower, "
                                               "ukbench_subset, vprbench_corridor or a path to a CSV file")
    nodata = tmp_path / "nodata"
    assert cli(["eval", "--dataset", "ukbench_subset", "--bundle", "x.vfb", "--data-root", str(nodata)]) == 2
    assert capsys.readouterr().err.strip() == (f"vforest eval: error: dataset 'ukbench_subset' not found at "
                                               f"{nodata / 'ukbench_subset'} (use --data-root DIR or set VFOREST_DATA)")
    assert cli(["eval", "--dataset", str(ds_csv), "--bundle", str(tmp_path / "none.vfb")]) == 2
    assert capsys.readouterr().err.strip() == f"vforest eval: error: bundle not found: {tmp_path / 'none.vfb'}"
    with pytest.raises(E.EvalError, match=r"^--bundle is required \(or --write-build-csv\)$"):
        E.main(["--dataset", str(ds_csv)])  # no --bundle


def test_eval_on_ukbench_missing_bundle_and_build_csv(tmp_path: Path, ukbench_dir: Path, capsys):
    from vforest.sdk.cli import main as cli

    assert cli(["eval", "--dataset", "ukbench_subset", "--bundle", str(tmp_path / "none.vfb"),
                "--data-root", str(ukbench_dir.parent)]) == 2
    assert capsys.readouterr().err.strip() == f"vforest eval: error: bundle not found: {tmp_path / 'none.vfb'}"
    csv_out = tmp_path / "g.csv"
    assert E.main(["--dataset", "ukbench_subset", "--data-root", str(ukbench_dir.parent),
                   "--write-build-csv", str(csv_out)]) == 0
    lines = csv_out.read_text().splitlines()
    assert lines[0] == "image,place" and len(lines) == 1 + 56


def test_eval_writes_a_rerun_trace(ukb_bundle, capsys):
    pytest.importorskip("rerun")
    from rrd_recording import Recording, one

    bundle, root, work = ukb_bundle
    rrd = work / "eval.rrd"
    assert E.main(["--dataset", "ukbench_subset", "--bundle", str(bundle), "--data-root", str(root),
                   "--limit", "4", "--top-k", "5", "--trace", str(rrd), "--quiet"]) == 0
    assert "Recall@1" in capsys.readouterr().out
    rec = Recording(rrd)
    assert [r.application_id for r in rec.recordings] == ["vforest-query"]
    assert {"/query/image", "/query/prediction", "/query/hits_table", "/timings_ms", "/summary"} <= rec.entities
    assert sorted(rec.values("query/image", "EncodedImage:blob")) == [0, 1, 2, 3]  # the 4 queries of --limit 4
    # eval knows each query's true place and hands it to the tracer: every query is marked right or wrong
    assert sorted(rec.values("metrics/correct", "Scalars:scalars")) == [0, 1, 2, 3]
    summary = [c for t, c in rec.rows["/summary"] if not t][0]
    assert "queries: 4" in one(summary["TextDocument:text"])
