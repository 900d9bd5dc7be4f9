"""Hierarchical places: a three-level CSV through build, bundle (format 1.1) and query result."""

from __future__ import annotations

import csv
from pathlib import Path

import cv2
import numpy as np
import pytest

from vforest.builder.build import BuildConfig, build_bundle
from vforest.builder.errors import MetadataError
from vforest.builder.hierarchy import fit_reliability, levels_of_row, parse_level_names
from vforest.format import open_bundle, write_bundle
from vforest.format.errors import CorruptBundleError, InvalidContentError
from vforest.format.model import FLAG_TRANSIT

DECKS = ("4", "5")
AREAS = ("pump room", "mess", "stairs")
FRAMES = 3


def _texture(rng: np.random.Generator, h: int = 170, w: int = 230) -> np.ndarray:
    img = np.zeros((h, w), np.float32)
    for scale in (4, 8, 16, 32):
        small = rng.random((h // scale + 2, w // scale + 2)).astype(np.float32)
        img += cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC) * (scale / 16.0)
    img = (img - img.min()) / (np.ptp(img) + 1e-6) * 255
    out = cv2.cvtColor(img.astype(np.uint8), cv2.COLOR_GRAY2BGR)
    for _ in range(12):
        c = tuple(int(v) for v in rng.integers(0, 255, 3))
        x, y = int(rng.integers(0, w)), int(rng.integers(0, h))
        cv2.rectangle(out, (x, y), (x + int(rng.integers(8, 40)), y + int(rng.integers(8, 40))), c, -1)
    return out


def make_decks(root: Path, seed: int = 0) -> list[dict]:
    """Site A, decks 4 and 5, three areas each; each (deck, area) is one walk of FRAMES frames."""
    rng = np.random.default_rng(seed)
    rows = []
    for deck in DECKS:
        for area in AREAS:
            base = _texture(rng)
            clip = f"d{deck}_{area.replace(' ', '')}"
            for f in range(FRAMES):
                dx, dy = int(rng.integers(0, 30)), int(rng.integers(0, 20))
                name = f"{clip}_frame_{f + 1:06d}.png"
                cv2.imwrite(str(root / name), base[dy:dy + 150, dx:dx + 200])
                rows.append({"image": name, "site": "A", "deck": deck, "area": area})
    return rows


@pytest.fixture(scope="module")
def decks(tmp_path_factory):
    root = tmp_path_factory.mktemp("decks")
    rows = make_decks(root)
    return root, rows


def _write(path: Path, rows: list[dict], cols: list[str]) -> Path:
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(cols)
        for r in rows:
            w.writerow([r.get(c, "") for c in cols])
    return path


def _cfg(**kw) -> BuildConfig:
    base = dict(clusters=2, branching=4, depth=2, max_features=150, max_side=200, embed_model=True, zstd_level=3,
                levels=("site", "deck", "area"), level_calibration_queries=6)
    base.update(kw)
    return BuildConfig.preset("compact", **base)


@pytest.fixture(scope="module")
def built_columns(tmp_path_factory, decks, vgg16_gem64):
    root, rows = decks
    csv_path = _write(root.parent / "levels_columns.csv", rows, ["image", "site", "deck", "area"])
    out = tmp_path_factory.mktemp("b") / "decks.vfb"
    report = build_bundle(root, out, metadata_csv=csv_path, model_path=vgg16_gem64[0], config=_cfg(), progress=False)
    return out, report


def test_three_level_columns_round_trip_through_bundle(built_columns, decks):
    out, report = built_columns
    _, rows = decks
    truth = {r["image"]: (r["site"], r["deck"], r["area"]) for r in rows}
    with open_bundle(out) as b:
        assert b.header.version >= (1, 1)
        b.verify()
        h = b.hierarchy
        assert h.level_names == ("site", "deck", "area")
        assert h.values == (("A",), ("4", "5"), tuple(sorted(AREAS)))
        for i, rec in enumerate(b.images()):
            got = tuple(h.values[lv][int(h.image_values[i, lv])] for lv in range(3))
            assert got == truth[rec.source]
            assert rec.place == "/".join(got)  # place derived from the level columns
            assert bool(h.image_flags[i] & FLAG_TRANSIT) == (got[2] == "stairs")  # default transit pattern
            walk = h.walk_names[int(h.image_walk[i, 0])]
            assert rec.source.startswith(walk + "_frame_")
            assert int(h.image_walk[i, 1]) == int(rec.source[-10:-4]) - 1  # frame order within the walk
        rel = h.reliabilities()
        assert len(rel) == 3 and all(0.0 <= r <= 1.0 for r in rel)
    assert report.level_calibration["queries"] == 6
    assert set(report.level_calibration["reliability"]) == {"site", "deck", "area"}


def test_path_form_gives_the_same_hierarchy(tmp_path, decks, vgg16_gem64, built_columns):
    root, rows = decks
    path_rows = [{"image": r["image"], "place": f"{r['site']}/{r['deck']}/{r['area']}",
                  "transit": "1" if r["area"] == "stairs" else "0"} for r in rows]
    csv_path = _write(tmp_path / "levels_path.csv", path_rows, ["image", "place", "transit"])
    out = tmp_path / "p.vfb"
    build_bundle(root, out, metadata_csv=csv_path, model_path=vgg16_gem64[0], config=_cfg(), progress=False)
    with open_bundle(out) as a, open_bundle(built_columns[0]) as b:
        ha, hb = a.hierarchy, b.hierarchy
        assert ha.values == hb.values and ha.walk_names == hb.walk_names
        assert np.array_equal(ha.image_values, hb.image_values)
        assert np.array_equal(ha.image_flags, hb.image_flags)


def test_query_result_gives_each_level(built_columns, decks):
    from vforest.sdk import Index
    from vforest.sdk.hierarchy import PlaceHierarchy, describe_levels

    out, _ = built_columns
    root, rows = decks
    with Index.open(out) as idx:
        ph = PlaceHierarchy.from_bundle(idx.bundle)
        res = idx.query(str(root / rows[0]["image"]), top_k=3)
        levels = res.levels
        assert len(levels) == 3  # a bundle built with levels answers at each level
        # the documented relation (Index._answer): the hierarchy's estimate from the result's votes, no filter
        assert tuple(levels) == tuple(ph.estimate(res.votes))
        assert [e.level for e in levels] == ["site", "deck", "area"]
        assert levels[0].value == "A" and levels[0].probability == pytest.approx(1.0)
        for e in levels:
            assert 0.0 <= e.probability <= 1.0
            assert sum(p for _, p in e.distribution) <= 1.0 + 1e-9
        text = describe_levels(levels, threshold=1.01)
        assert text == "area unknown, deck unknown, site unknown"


def test_level_parsing_errors_are_one_line():
    with pytest.raises(MetadataError, match="not a path of 3"):
        levels_of_row(("site", "deck", "area"), {"image": "a.png"}, "A/4", "x.csv line 2")
    with pytest.raises(MetadataError, match="empty place level"):
        levels_of_row(("deck", "area"), {"deck": "", "area": "mess"}, "", "x.csv line 3")
    with pytest.raises(MetadataError, match="distinct"):
        parse_level_names("deck,Deck")
    with pytest.raises(MetadataError, match="clash"):
        parse_level_names("split,area")
    assert parse_level_names("site/deck/area") == ("site", "deck", "area")


def test_bad_level_csv_rows_are_reported(tmp_path, decks, vgg16_gem64):
    root, rows = decks
    bad = [dict(r, place=f"{r['site']}/{r['deck']}/{r['area']}") for r in rows]
    bad[0]["place"] = "A/4"  # two levels where three are expected, and no level columns
    csv_path = _write(tmp_path / "bad.csv", bad, ["image", "place"])
    rep = build_bundle(root, tmp_path / "x.vfb", metadata_csv=csv_path, model_path=vgg16_gem64[0],
                       config=_cfg(level_calibration_queries=0), progress=False)
    assert any(i.kind == "bad_row" and "not a path of 3" in i.message for i in rep.skipped)


def test_reliability_fit_prefers_the_vote_when_it_is_right():
    share = np.array([0.5, 0.5])
    right = [np.array([1.0, 0.0])] * 20
    assert fit_reliability(right, [0] * 20, share) == pytest.approx(1.0)
    wrong_half = [np.array([1.0, 0.0])] * 10 + [np.array([0.0, 1.0])] * 10
    assert fit_reliability(wrong_half, [0] * 20, share) == pytest.approx(0.0)


def test_reader_bounds_hierarchy_fields(built_columns, tmp_path):
    out, _ = built_columns
    with open_bundle(out) as b:
        content = b.to_content()
    import dataclasses

    h = content.hierarchy
    bad = dataclasses.replace(h, image_values=np.full_like(np.asarray(h.image_values), 7))
    content.hierarchy = bad
    with pytest.raises(InvalidContentError, match="image value index"):
        write_bundle(tmp_path / "bad.vfb", content)
    # crafted: patch the stored values section so an index is out of range, fix the CRCs -> reader refuses
    content.hierarchy = h
    good = tmp_path / "good.vfb"
    write_bundle(good, content)
    with open_bundle(good) as b:
        sec = next(s for s in b.sections if s.name == "hierarchy.image_values")
    data = bytearray(good.read_bytes())
    assert sec.codec == "raw"
    if True:
        data[sec.offset:sec.offset + 4] = (999).to_bytes(4, "little")
        import zlib

        from vforest.format import layout as L

        crc = zlib.crc32(bytes(data[sec.offset:sec.offset + sec.length]))
        hdr = L.HEADER_STRUCT.unpack(bytes(data[:L.HEADER_SIZE]))
        table_off = hdr[9]
        entry = table_off + sec.index * L.SECTION_ENTRY_SIZE
        data[entry + 88:entry + 92] = crc.to_bytes(4, "little")
        meta_off, meta_len, tab_len = hdr[7], hdr[8], hdr[10]
        hcrc = zlib.crc32(bytes(data[table_off:table_off + tab_len]),
                          zlib.crc32(bytes(data[meta_off:meta_off + meta_len]), zlib.crc32(bytes(data[:124]))))
        data[124:128] = hcrc.to_bytes(4, "little")
        crafted = tmp_path / "crafted.vfb"
        crafted.write_bytes(bytes(data))
        with open_bundle(crafted) as b:
            with pytest.raises(CorruptBundleError, match="image_values"):
                b.hierarchy


# ------------------------------------------------------------------------------------------ where=
def _deck_of(idx, i: int) -> str:
    h = idx.bundle.hierarchy
    return h.values[1][int(h.image_values[i, 1])]


def test_where_never_returns_a_non_matching_image(built_columns, decks):
    from vforest.sdk import Index

    out, _ = built_columns
    root, rows = decks
    with Index.open(out) as idx:
        for r in rows[::2]:
            path = str(root / r["image"])
            for where, allowed in (({"deck": "4"}, {"4"}), ({"deck": ["5"]}, {"5"}),
                                   ({"deck": {"4": 0.0, "5": 1.0}}, {"5"}), ({"deck": ["4", "5"], "site": "A"}, {"4", "5"})):
                res = idx.query(path, top_k=10, where=where)
                assert res.hits, where
                assert {_deck_of(idx, h.image_index) for h in res.hits} <= allowed
                deck = res.level("deck")
                assert deck.value in allowed and {v for v, p in deck.distribution if p > 0} <= allowed
            res = idx.query(path, top_k=10, where={"area": "mess", "deck": "5"})
            assert all(h.place == "A/5/mess" for h in res.hits)


def test_where_honours_the_budget(built_columns, decks):
    from vforest.sdk import Index

    out, _ = built_columns
    root, rows = decks
    with Index.open(out) as idx:
        path = str(root / rows[1]["image"])
        res = idx.query(path, top_k=10, budget_ms=1e-3, where={"deck": "5"})  # spent before the search
        assert res.budget_exhausted and res.budget_ms == pytest.approx(1e-3)
        assert res.hits and all(_deck_of(idx, h.image_index) == "5" for h in res.hits)
        res = idx.query(path, top_k=10, budget_ms=10_000, where={"deck": "5"})
        assert not res.budget_exhausted
        assert all(_deck_of(idx, h.image_index) == "5" for h in res.hits)


def test_where_with_an_unknown_key_or_value_is_a_clear_error(built_columns, decks, tmp_path):
    from vforest.sdk import Index
    from vforest.sdk.index import QueryError

    out, _ = built_columns
    root, rows = decks
    path = str(root / rows[0]["image"])
    with Index.open(out) as idx:
        with pytest.raises(QueryError, match=r"unknown filter key 'floor'; this bundle's levels are: site, deck, area") as e:
            idx.query(path, where={"floor": "4"})
        assert "\n" not in str(e.value)
        with pytest.raises(QueryError, match=r"no database image has deck='7'"):
            idx.query(path, where={"deck": "7"})
        with pytest.raises(QueryError, match="mapping"):
            idx.query(path, where="deck=4")
        with pytest.raises(QueryError, match="prior weight"):
            idx.query(path, where={"deck": {"4": -1}})


def test_where_on_a_bundle_without_levels_is_a_clear_error(tmp_path, decks, vgg16_gem64):
    from vforest.sdk import Index
    from vforest.sdk.index import QueryError

    root, rows = decks
    csv_path = _write(tmp_path / "flat.csv", [dict(r, place=r["area"]) for r in rows], ["image", "place"])
    out = tmp_path / "flat.vfb"
    build_bundle(root, out, metadata_csv=csv_path, model_path=vgg16_gem64[0], config=_cfg(levels=()), progress=False)
    with Index.open(out) as idx:
        assert idx.hierarchy is None
        res = idx.query(str(root / rows[0]["image"]))
        assert res.levels == ()
        with pytest.raises(QueryError, match="--levels"):
            idx.query(str(root / rows[0]["image"]), where={"deck": "4"})


def test_cli_where(built_columns, decks, capsys):
    from vforest.sdk.query_cli import main as query_main

    out, _ = built_columns
    root, rows = decks
    img = str(root / rows[0]["image"])
    assert query_main([str(out), img, "--where", "deck=5", "--top-k", "4"]) == 0
    text = capsys.readouterr().out
    assert "levels:" in text
    hits = [ln for ln in text.splitlines() if ln.strip().startswith("#")]
    assert hits and all("A/5/" in ln for ln in hits)
    assert query_main([str(out), img, "--where", "decks=5"]) == 2
    err = capsys.readouterr().err
    assert "unknown filter key 'decks'" in err and len(err.strip().splitlines()) == 1


def test_walk_protocol_runs_through_the_sdk(built_columns, decks, tmp_path):
    from vforest.builder.datasets import load_dataset
    from vforest.builder.walk_eval import evaluate_walks, format_walk_table

    out, _ = built_columns
    root, rows = decks
    # every walk's last frame is a query frame; the gallery is what the bundle holds
    walk_rows = []
    for r in rows:
        clip = r["image"].rsplit("_frame_", 1)[0]
        last = r["image"].endswith(f"_frame_{FRAMES:06d}.png")
        walk_rows.append(dict(r, clip=clip, split="query" if last else "gallery"))
    csv_path = _write(root / "walks.csv", walk_rows, ["image", "site", "deck", "area", "clip", "split"])
    ds = load_dataset(str(csv_path), levels="site,deck,area")
    assert ds.level_names == ("site", "deck", "area") and ds.gallery[0].levels[0] == "A"
    res = evaluate_walks(ds, out, top_k=3)
    assert res["n_walks"] == len(DECKS) * len(AREAS) and res["n_frames"] == len(rows)
    assert res["filter_level"] == "deck"  # the coarsest level with several values
    for mode in ("none", "filter"):
        per = res["modes"][mode]["per_level"]
        for key in ("place", "site", "deck", "area"):
            for v in ("raw_r1", "smoothed_r1", "settled_fraction", "settled_wrong_fraction"):
                assert 0.0 <= per[key][v] <= 1.0
        assert per["site"]["raw_r1"] == 1.0
    # with the deck given, the deck answer is right on every frame
    assert res["modes"]["filter"]["per_level"]["deck"]["smoothed_r1"] == 1.0
    assert "filtered / unfiltered" in format_walk_table(res)


def test_walk_evidence_exponent_is_fitted_stored_and_bounded(built_columns, tmp_path, monkeypatch):
    import dataclasses

    from vforest.builder.hierarchy import EXPONENT_GRID
    from vforest.format import writer as W

    out, report = built_columns
    cal = report.level_calibration
    assert cal["walk_segments"] >= 1 and cal["walk_evidence_exponent"] in EXPONENT_GRID
    with open_bundle(out) as b:
        assert b.hierarchy.walk_evidence_exponent == pytest.approx(cal["walk_evidence_exponent"])
        content = b.to_content()
    h = content.hierarchy
    content.hierarchy = dataclasses.replace(h, walk_evidence_exponent=0.0)
    with pytest.raises(InvalidContentError, match="walk_evidence_exponent"):
        write_bundle(tmp_path / "bad.vfb", content)
    # crafted past the writer's check: the reader refuses it at first use of the hierarchy
    monkeypatch.setattr(W, "check_hierarchy", lambda h, n: None)
    for bad in (0.0, 1.5, float("nan")):
        content.hierarchy = dataclasses.replace(h, walk_evidence_exponent=bad)
        write_bundle(tmp_path / "crafted.vfb", content)
        with open_bundle(tmp_path / "crafted.vfb") as b:
            with pytest.raises(CorruptBundleError, match="walk_evidence_exponent"):
                b.hierarchy
