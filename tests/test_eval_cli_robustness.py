"""`vforest eval` on bad options and awkward data: one clear line and exit 2 before any work, strict JSON,
no NaN printed; queries without a correct gallery image dropped and counted.  Tiny datasets made in tmp_path."""

from __future__ import annotations

import json
import math
import warnings
from pathlib import Path

import pytest

from test_hierarchy import FRAMES, _cfg, _write, make_decks
from vforest.builder import evaluation as E
from vforest.builder import walk_eval as W
from vforest.builder.datasets import load_csv_dataset


def _strict(path: Path) -> dict:
    """The file parsed by a strict reader (NaN / Infinity tokens refused)."""
    def refuse(token):
        raise ValueError(f"non-JSON token {token}")

    return json.loads(path.read_text(), parse_constant=refuse)


def _cli(argv, capsys) -> tuple[int, str, str]:
    from vforest.sdk.cli import main as cli

    rc = cli(["eval", *argv])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err.strip()


@pytest.fixture()
def small_csv(tmp_path: Path) -> Path:
    """Loads without images (the options are refused before any image is read)."""
    p = tmp_path / "ds.csv"
    p.write_text("image,place,split,clip,site,deck,area\n"
                 "a.png,A/4/mess,gallery,w1,A,4,mess\nb.png,A/4/mess,query,w1,A,4,mess\n")
    return p


# ------------------------------------------------------------------------------------ refused up front
BAD = [
    # values out of range, on every protocol
    (["--limit-walks", "0", "--protocol", "walk"], "--limit-walks must be >= 1, got 0"),
    (["--limit-walks", "-1", "--protocol", "walk"], "--limit-walks must be >= 1, got -1"),
    (["--budget-ms", "nan"], "--budget-ms must be a positive number of milliseconds, got nan"),
    (["--budget-ms", "nan", "--protocol", "walk"], "--budget-ms must be a positive number of milliseconds, got nan"),
    (["--stop-confidence", "5"], "--stop-confidence must be a number in (0, 1], got 5"),
    (["--d-max", "nan"], "--d-max must be a finite distance >= 0, got nan"),
    (["--d-max", "-1", "--protocol", "walk"], "--d-max must be a finite distance >= 0, got -1"),
    (["--limit", "0"], "--limit must be >= 1, got 0"),
    (["--threads", "0"], "--threads must be >= 1, got 0"),
    (["--trace", "x.txt"], "--trace writes a Rerun recording: give a .rrd path, got 'x.txt'"),
    # options the walk protocol does not use
    (["--protocol", "walk", "--trace", "t.rrd"], "--trace does not apply to --protocol walk"),
    (["--protocol", "walk", "--limit", "3"], "--limit does not apply to --protocol walk"),
    (["--protocol", "walk", "--budget-ms", "50"], "--budget-ms does not apply to --protocol walk"),
    (["--protocol", "walk", "--stop-confidence", "0.5"], "--stop-confidence does not apply to --protocol walk"),
    (["--protocol", "walk", "--metric", "l1"], "--metric does not apply to --protocol walk"),
    (["--protocol", "walk", "--d-max", "1"], "--d-max does not apply to --protocol walk"),
    # options only the walk protocol uses
    (["--filter-level", "nosuch"], "--filter-level applies to --protocol walk only"),
    (["--protocol", "cross-clip", "--limit-walks", "1"], "--limit-walks applies to --protocol walk only"),
]


@pytest.mark.parametrize("extra,message", BAD, ids=[" ".join(a) for a, _ in BAD])
def test_bad_options_are_one_line_before_any_work(small_csv, tmp_path, capsys, extra, message):
    out_json = tmp_path / "out.json"
    # the bundle does not exist: the option is refused before the bundle is looked at
    rc, out, err = _cli(["--dataset", str(small_csv), "--bundle", str(tmp_path / "none.vfb"),
                         "--json", str(out_json), *extra], capsys)
    assert (rc, err, out) == (2, f"vforest eval: error: {message}", "")
    assert not out_json.exists()


def test_output_paths_are_checked_before_the_run(small_csv, tmp_path, capsys):
    none = str(tmp_path / "none.vfb")
    base = ["--dataset", str(small_csv), "--bundle", none]
    assert _cli([*base, "--json", str(tmp_path)], capsys) == (2, "", f"vforest eval: error: --json: cannot write "
                                                                     f"{tmp_path}: it is a directory")
    assert _cli([*base, "--json", ""], capsys) == (2, "", "vforest eval: error: --json needs a file path")
    assert _cli([*base, "--protocol", "walk", "--json", str(tmp_path)], capsys)[2].startswith(
        "vforest eval: error: --json: cannot write")
    assert _cli([*base, "--trace", str(tmp_path / "no" / "t.rrd")], capsys)[2] == (
        f"vforest eval: error: --trace: cannot write {tmp_path / 'no' / 't.rrd'}: its folder does not exist")
    assert _cli(["--dataset", str(small_csv), "--write-build-csv", str(tmp_path)], capsys)[2] == (
        f"vforest eval: error: --write-build-csv: cannot write {tmp_path}: it is a directory")


def test_options_that_do_not_apply_to_the_dataset_or_mode(small_csv, tmp_path, capsys):
    none = str(tmp_path / "none.vfb")
    base = ["--dataset", str(small_csv), "--bundle", none]
    # checked after the (quick) dataset load, still before the bundle is opened
    assert _cli([*base, "--d-max", "1"], capsys)[2] == (
        "vforest eval: error: --d-max needs positions (x,y,z for every image); dataset 'ds' has none")
    assert _cli([*base, "--levels", "deck"], capsys)[2].startswith("vforest eval: error: --levels changes nothing here")
    assert _cli([*base, "--data-root", str(tmp_path)], capsys)[2].startswith(
        "vforest eval: error: --data-root locates the built-in datasets")
    assert _cli(["--dataset", "ie_tower", "--levels", "floor", "--bundle", none], capsys)[2] == (
        "vforest eval: error: --levels is for CSV datasets; ie_tower has its own levels")
    csv_out = tmp_path / "g.csv"
    assert _cli(["--dataset", str(small_csv), "--write-build-csv", str(csv_out), "--bundle", none], capsys)[2] == (
        "vforest eval: error: --bundle does not apply to --write-build-csv (it writes the gallery CSV and exits)")
    assert not csv_out.exists()
    # where levels make the places, --levels is taken
    no_place = tmp_path / "levels_only.csv"
    no_place.write_text("image,split,site,deck\na.png,gallery,A,4\nb.png,query,A,4\n")
    rc, _, err = _cli(["--dataset", str(no_place), "--levels", "site,deck", "--bundle", none], capsys)
    assert (rc, err) == (2, f"vforest eval: error: bundle not found: {none}")


# ------------------------------------------------------------------------------------ means over nothing
def test_walk_summaries_over_no_frames_are_null_and_print_a_dash():
    names = ["site", "deck"]
    modes = ("none", "filter")
    rec = {m: {k: [] for k in [f"{p}_{n}" for p in ("raw", "raw_p", "smooth", "settled", "settled_wrong")
                                for n in ["place", *names]] + ["top_hit_place"]} for m in modes}
    empty = {m: [] for m in modes}
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # numpy's "Mean of empty slice" would fail here
        res = {"dataset": "d", "bundle": "b.vfb", "levels": names, "filter_level": "deck", "n_walks": 0,
               "n_frames": 0, "reliability": {"site": float("nan"), "deck": 0.5}, "walk_evidence_exponent": 1.0,
               "modes": W.summarize_modes(names, rec, {m: [] for m in modes}, empty, empty),
               "filtered_over_unfiltered": W.summarize_timing(empty, [])}
        table = W.format_walk_table(res)
    per = res["modes"]["filter"]["per_level"]["deck"]
    assert per["raw_r1"] is None and per["settled_wrong_fraction"] is None and per["calibration"]["ece"] is None
    assert res["modes"]["none"]["search_ms"] == {"p50": None, "mean": None}
    assert set(res["filtered_over_unfiltered"].values()) == {None}
    assert "nan" not in table.lower() and "site -, deck 0.500" in table
    assert "search p50 -" in table and "time: - (means)" in table


def test_limit_walks_below_one_is_refused_by_the_api_too(small_csv):
    ds = load_csv_dataset(small_csv, levels="site,deck,area")
    assert [c for c, _ in W.dataset_walks(ds, 1)] == ["w1"]
    for bad in (0, -1):
        with pytest.raises(W.WalkEvalError, match=rf"^--limit-walks must be a positive integer, got {bad}$"):
            W.dataset_walks(ds, bad)


# ------------------------------------------------------------------------------------ unanswerable queries
def test_unanswerable_queries_are_dropped_and_counted(tmp_path):
    p = tmp_path / "mixed.csv"
    p.write_text("image,place,split\na.png,p1,gallery\nb.png,p2,gallery\nq1.png,p1,query\nq2.png,elsewhere,query\n")
    ds = E.drop_unanswerable(load_csv_dataset(p))
    assert [q.source for q in ds.queries] == ["q1.png"] and ds.queries[0].index == 0
    assert ds.n_dropped_queries == 1 and ds.summary()["n_queries"] == 1
    p.write_text("image,place,split\na.png,p1,gallery\nq2.png,elsewhere,query\n")
    with pytest.raises(E.EvalError, match=r"none of its 1 queries has a correct answer among the 1 gallery images"):
        E.drop_unanswerable(load_csv_dataset(p))
    with pytest.raises(E.EvalError, match=r"^query 'q2.png' has no correct gallery image"):
        E.score_rankings(load_csv_dataset(p), [[0]])


# ------------------------------------------------------------------------------------ through a real bundle
@pytest.fixture(scope="module")
def deck_bundle(tmp_path_factory, vgg16_gem64):
    """Six walks (deck x area) of FRAMES frames; the last frame of each is a query, the rest the gallery."""
    from vforest.builder.build import build_bundle

    root = tmp_path_factory.mktemp("robust_decks")
    rows = make_decks(root)
    for r in rows:
        r["clip"] = r["image"].rsplit("_frame_", 1)[0]
        r["split"] = "query" if r["image"].endswith(f"_frame_{FRAMES:06d}.png") else "gallery"
        r["place"] = f"{r['site']}/{r['deck']}/{r['area']}"
    walk_csv = _write(root / "walks.csv", rows, ["image", "site", "deck", "area", "clip", "split"])
    out = root / "decks.vfb"
    build_bundle(root, out, metadata_csv=walk_csv, model_path=vgg16_gem64[0], config=_cfg(level_calibration_queries=4),
                 progress=False)
    return out, root, rows, walk_csv


def test_eval_drops_a_query_whose_place_the_gallery_lacks(deck_bundle, tmp_path, capsys):
    out, root, rows, _ = deck_bundle
    queries = [r for r in rows if r["split"] == "query"][:2]
    mixed = [r for r in rows if r["split"] == "gallery"] + [queries[0], dict(queries[1], place="B/9/nowhere")]
    csv_path = _write(root / "mixed.csv", mixed, ["image", "place", "split"])
    out_json = tmp_path / "m.json"
    rc, text, err = _cli(["--dataset", str(csv_path), "--bundle", str(out), "--json", str(out_json), "--quiet",
                          "--top-k", "3"], capsys)
    assert (rc, err) == (0, "")
    assert "1 queries, 12 gallery images, 1 queries dropped" in text and "nan" not in text.lower()
    res = _strict(out_json)
    assert res["n_queries"] == 1 and res["dataset"]["n_dropped_queries"] == 1


def test_walk_cli_writes_strict_json_and_the_hint_is_kept(deck_bundle, tmp_path, capsys):
    out, _, _, walk_csv = deck_bundle
    out_json = tmp_path / "w.json"
    rc, text, err = _cli(["--dataset", str(walk_csv), "--bundle", str(out), "--protocol", "walk",
                          "--levels", "site,deck,area", "--limit-walks", "2", "--json", str(out_json), "--quiet"],
                         capsys)
    assert (rc, err) == (0, "")
    assert "nan" not in text.lower() and "2 walks, 6 frames" in text
    res = _strict(out_json)
    assert res["n_walks"] == 2 and res["filter_level"] == "deck"
    deck = res["modes"]["filter"]["per_level"]["deck"]
    # each walk stays on one deck: with the true deck as filter and prior it is never settled wrong
    assert deck["smoothed_r1"] == 1.0 and deck["settled_wrong_fraction"] == 0.0
    assert all(isinstance(v, float) and math.isfinite(v) for v in res["filtered_over_unfiltered"].values())
    # a bad --filter-level is one line, from the bundle's levels
    rc, _, err = _cli(["--dataset", str(walk_csv), "--bundle", str(out), "--protocol", "walk",
                       "--levels", "site,deck,area", "--filter-level", "nosuch"], capsys)
    assert (rc, err) == (2, "vforest eval: error: --filter-level 'nosuch' is not a level of the bundle (site, deck, area)")
