"""The fitted router in a real built bundle (format 1.2): "auto" visiting, exclusion, budget, inspect, CLI; and
"not sure" for answers the bundle's fitted confidence cannot cover."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from vforest.sdk import Index, QueryError
from vforest.sdk.query import DEFAULT_STOP_CONFIDENCE

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "examples" / "data"


@pytest.fixture(scope="module")
def routed(tmp_path_factory, vgg16_gem64):
    from vforest.builder.build import BuildConfig, build_bundle

    model, _ = vgg16_gem64
    out = tmp_path_factory.mktemp("routing") / "site.vfb"
    cfg = BuildConfig.preset("compact", clusters=3, depth=3, zstd_level=3, self_test_queries=60)
    report = build_bundle(DATA / "gallery", out, metadata_csv=DATA / "gallery.csv", model_path=model, config=cfg, progress=False)
    return out, report


@pytest.fixture(scope="module")
def index(routed):
    with Index.open(routed[0], threads=2) as idx:
        yield idx


def _queries():
    return [(DATA / "queries" / r["image"], r["place"]) for r in csv.DictReader(open(DATA / "queries.csv", newline=""))]


def test_the_build_fits_and_stores_the_router(routed, index):
    _, report = routed
    r = index.routing
    assert r is not None and r.router == "images" and r.aggregate is not None
    assert r.aggregate.image_descriptors.shape == (index.n_images, r.aggregate.dim)
    assert 1 <= r.auto_max_visit <= index.n_clusters and r.auto_images >= 1
    check = json.loads(r.self_check_json)
    assert check == report.routing["self_check"]
    assert 0.0 <= check["reach_at_1"] <= check["reach_auto"] <= 1.0 and check["queries"] > 0
    assert "r_at_1" in check  # from the verification self-test, through the shipped search
    assert "routing     images (CNN + vlad" in report.summary()
    # the sample's names carry their walks: the same frames routed with their whole walk left out
    assert check["new_walk_queries"] > 0 and 0.0 <= check["new_walk_reach_at_1"] <= 1.0
    assert 0.0 <= check["new_walk_r_at_1"] <= 1.0
    assert "with their walk left out (new walks): reach@1" in report.summary()


def test_auto_is_the_default_and_says_why_it_stopped(index):
    for path, _ in _queries()[:6]:
        res = index.query(path)
        auto = index.query(path, visit="auto")
        assert res.clusters_visited == auto.clusters_visited and res.router == "images"
        assert res.visit_reason.startswith("auto: the ") and "best-ranked images" in res.visit_reason
        assert 1 <= len(res.clusters_visited) <= index.routing.auto_max_visit
        fixed = index.query(path, visit=2)
        assert fixed.visit_reason == "visit=2" and len(fixed.clusters_visited) == 2
        assert fixed.clusters_visited[0] == res.clusters_visited[0]  # the same route order


def test_auto_respects_the_budget(index):
    path, _ = _queries()[0]
    spent = index.query(path, visit="auto", budget_ms=0.01)
    assert spent.budget_exhausted and len(spent.clusters_visited) <= 1 and "budget" in spent.visit_reason
    roomy = index.query(path, budget_ms=120_000)
    assert not roomy.budget_exhausted and roomy.visit_reason.startswith("auto")
    assert roomy.clusters_visited == index.query(path).clusters_visited


def test_excluded_images_do_not_route(index):
    path, _ = _queries()[3]
    first = index.query(path, visit=1).clusters_visited[0]
    own = [i for i in range(index.n_images) if index.image(i).cluster == first]
    res = index.query(path, visit=99, exclude=own)
    assert first not in res.clusters_visited  # a cluster with nothing left to return is not routed to
    assert all(h.cluster != first for h in res.hits)


def test_a_wrong_visit_is_a_query_error(index):
    path, _ = _queries()[0]
    for bad in ("all", 0, -1, 1.5, True):
        with pytest.raises(QueryError, match="visit"):
            index.query(path, visit=bad)


def test_the_router_beats_chance_on_the_sample(index):
    # six look-alike places: the first cluster visited holds the right place far more often than chance
    reached = 0
    qs = _queries()
    for path, place in qs:
        res = index.query(path, visit=1)
        reached += any(index.image(i).place == place for i in range(index.n_images)
                       if index.image(i).cluster == res.clusters_visited[0])
    assert reached >= 0.8 * len(qs)


def test_cli_visit_auto_and_inspect_show_the_router(routed, capsys):
    from vforest.format.inspect import main as inspect_main
    from vforest.sdk.query_cli import main as query_main

    path, _ = routed
    q, _ = _queries()[0]
    assert query_main([str(path), str(q), "--visit", "auto", "--json"]) == 0
    first = json.loads(capsys.readouterr().out)["results"][0]
    assert first["router"] == "images" and first["visit_reason"].startswith("auto")
    assert query_main([str(path), str(q), "--visit", "0"]) == 2
    assert "visit must be a positive integer" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        query_main([str(path), str(q), "--visit", "all"])
    assert "positive integer or 'auto'" in capsys.readouterr().err
    assert query_main([str(path), str(q)]) == 0
    assert "(auto: the " in capsys.readouterr().out
    assert inspect_main([str(path)]) == 0
    out = capsys.readouterr().out
    assert "router=images" in out and "new_walk_reach_at_1=" in out
    assert " reach_auto=" in out and " mean_visit_auto=" in out  # "auto"'s reach and clusters, as README says


def test_threads_sharing_the_routed_index_answer_as_serial(routed):
    from concurrent.futures import ThreadPoolExecutor

    paths = [p for p, _ in _queries()] * 2
    with Index.open(routed[0], threads=1) as fresh:  # the router is built by whichever thread queries first
        with ThreadPoolExecutor(max_workers=4) as pool:
            parallel = list(pool.map(lambda p: fresh.query(p), paths))
        serial = [fresh.query(p) for p in paths]
    key = [(r.place, r.clusters_visited, tuple(h.image_index for h in r.hits)) for r in serial]
    assert [(r.place, r.clusters_visited, tuple(h.image_index for h in r.hits)) for r in parallel] == key


def _twin(routed, tmp_path_factory, name: str, auto_images):
    """The same bundle with its fitted "auto" rule replaced (the sample's visits one cluster)."""
    import dataclasses

    from vforest.format import open_bundle, write_bundle

    with open_bundle(routed[0]) as b:
        content = b.to_content()
    k = len(content.clusters)
    n_images = sum(c.image_count for c in content.clusters)
    content.routing = dataclasses.replace(content.routing, auto_images=auto_images or n_images, auto_max_visit=k)
    out = tmp_path_factory.mktemp(name) / f"{name}.vfb"
    write_bundle(out, content, zstd_level=3)
    return out


@pytest.fixture(scope="module")
def wide(routed, tmp_path_factory):
    """"auto" takes every cluster, so that the verified stop has clusters to save."""
    with Index.open(_twin(routed, tmp_path_factory, "wide", None), threads=2) as idx:
        yield idx


@pytest.fixture(scope="module")
def deep(routed, tmp_path_factory):
    """"auto" takes the best image's cluster but may visit every cluster: room to go on while unverified."""
    with Index.open(_twin(routed, tmp_path_factory, "deep", 1), threads=2) as idx:
        yield idx


def test_auto_stops_once_the_answer_is_verified_and_confident(wide):
    index = wide
    assert index.routing.auto_max_visit == index.n_clusters > 1
    stopped = default_stopped = 0
    for path, _ in _queries():
        full = index.query(path, stop_confidence=1.0)  # 1.0: every "auto" cluster
        assert "stopped" not in full.visit_reason
        early = index.query(path, stop_confidence=0.05)
        assert early.clusters_visited == full.clusters_visited[:len(early.clusters_visited)]
        default = index.query(path)  # stop_confidence=DEFAULT_STOP_CONFIDENCE
        if len(default.clusters_visited) < len(full.clusters_visited):
            assert "stopped" in default.visit_reason and default.confidence >= DEFAULT_STOP_CONFIDENCE
            default_stopped += 1
        if len(early.clusters_visited) == len(full.clusters_visited):
            assert "stopped" not in early.visit_reason
            continue
        stopped += 1
        n = len(early.clusters_visited)
        assert f"stopped: the answer was verified at confidence {early.confidence:.2f} >= stop_confidence 0.05 " \
               f"after {n} of {len(full.clusters_visited)}" in early.visit_reason
        assert early.verified and early.calibrated and early.confidence >= 0.05
        # stopping gives exactly the answer of visiting those clusters
        fixed = index.query(path, visit=n)
        assert [h.image_index for h in early.hits] == [h.image_index for h in fixed.hits]
        assert early.place == fixed.place and early.confidence == pytest.approx(fixed.confidence)
    assert stopped, "no sample query visits more than one cluster and verifies: the stop is untested"
    assert default_stopped, "no sample query stops early at the default stop_confidence: that stop is untested"


def test_a_wrong_stop_confidence_is_a_query_error(index):
    path, _ = _queries()[0]
    for bad in (0, -0.1, 1.5, True, "high"):
        with pytest.raises(QueryError, match="stop_confidence must be a number in"):
            index.query(path, stop_confidence=bad)


def test_auto_goes_on_while_no_answer_is_verified(deep):
    index = deep
    went_on = 0
    for path, _ in _queries():
        route_only = index.query(path, stop_confidence=1.0)  # the route's own count, no verification
        res = index.query(path)
        n, base = len(res.clusters_visited), len(route_only.clusters_visited)
        assert res.clusters_visited[:base] == route_only.clusters_visited and n <= index.routing.auto_max_visit
        for j in range(base, n):  # each cluster past the route's own count: nothing verified before it
            assert not index.query(path, visit=j).verified
        if n > base:
            went_on += 1
            assert f"no answer was verified in the first {base}" in res.visit_reason or \
                f"stopped: the answer was verified after {n} of" in res.visit_reason
        if "stopped: the answer was verified after" in res.visit_reason:
            assert res.verified
    assert went_on, "no sample query went past its route's count: the extension is untested"


def test_auto_without_fitting_evidence_visits_the_default_nearest_clusters(tmp_path, vgg16_gem64):
    # one image per place: no held-out frame can find another image of its place, so the margin is not fitted
    # and "auto" visits the default nearest clusters instead of shrinking to one
    from vforest.builder.build import BuildConfig, build_bundle
    from vforest.format.validate import MAX_AUTO_IMAGES
    from vforest.sdk.query import DEFAULT_VISIT

    rows = list(csv.DictReader(open(DATA / "gallery.csv", newline="")))[:40]
    meta = tmp_path / "lonely.csv"
    with open(meta, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["image", "place"])
        w.writerows([r["image"], f"place{i}"] for i, r in enumerate(rows))
    out = tmp_path / "lonely.vfb"
    cfg = BuildConfig.preset("compact", clusters=4, depth=2, zstd_level=1)
    report = build_bundle(DATA / "gallery", out, metadata_csv=meta, model_path=vgg16_gem64[0], config=cfg, progress=False)
    assert report.routing["self_check"]["queries"] == 0
    with Index.open(out, threads=2) as idx:
        assert (idx.routing.auto_images, idx.routing.auto_max_visit) == (MAX_AUTO_IMAGES, min(DEFAULT_VISIT, idx.n_clusters))
        res = idx.query(DATA / "gallery" / rows[0]["image"], stop_confidence=1.0)
        assert len(res.clusters_visited) == min(DEFAULT_VISIT, idx.n_clusters) > 1
        assert "no fitted auto rule" in res.visit_reason


@pytest.mark.parametrize("name", ["index", "deep"])
def test_top_k_only_cuts_the_hit_list(name, request):
    """The answer, its confidence, whether it is verified and the clusters visited do not depend on top_k: a
    verified candidate of the answer's place may rank below the hits returned (the fused vote is over the top-N
    verified), and "auto" stopped on whether the answer was verified."""
    index = request.getfixturevalue(name)
    for path, _ in _queries():
        full = index.query(path, top_k=10)
        for k in (1, 2, 5):
            cut = index.query(path, top_k=k)
            assert (cut.place, cut.confidence, cut.verified, cut.clusters_visited) == \
                (full.place, full.confidence, full.verified, full.clusters_visited), (path.name, k)
            assert [h.image_index for h in cut.hits] == [h.image_index for h in full.hits[:k]]


def test_an_answer_is_verified_by_any_checked_candidate_of_its_place():
    """The rule behind top_k's invariance: the first candidate of place A failed, a later one of A verified."""
    from vforest.sdk.index import answer_verified
    from vforest.sdk.verify import HitVerification, Verification

    checked = (HitVerification(7, tentative=30, inliers=0, model_found=False),
               HitVerification(3, tentative=20, inliers=5, model_found=True),
               HitVerification(9, tentative=60, inliers=40, model_found=True))
    v = Verification(hits=checked, requested=3, budget_exhausted=False, ms=1.0, model="homography")
    place_of = {7: "A", 3: "B", 9: "A"}.get
    assert answer_verified(v, place_of, "A", 12) and not answer_verified(v, place_of, "B", 12)
    assert not answer_verified(v, place_of, "C", 12) and answer_verified(v, place_of, "B", 5)


def test_a_budget_that_cuts_verification_is_reported(index, monkeypatch):
    """budget_exhausted covers verification too: a deadline that stops it early changes the answer's evidence."""
    import vforest.sdk.index as sdk_index

    path, _ = _queries()[0]
    assert not index.query(path, budget_ms=60_000).budget_exhausted
    real = sdk_index.verify

    def past_deadline(*args, **kw):  # the real verification, with its deadline already passed
        return real(*args, **{**kw, "deadline": 0.0})

    monkeypatch.setattr(sdk_index, "verify", past_deadline)
    res = index.query(path, budget_ms=60_000)
    assert res.verification is not None and res.verification.budget_exhausted
    assert res.budget_exhausted and res.to_dict()["budget_exhausted"] is True


def test_a_calibrated_answer_carries_the_features_its_confidence_came_from(index):
    from vforest.sdk.fusion import CONFIDENCE_FEATURES, FusionModel

    path, _ = _queries()[0]
    res = index.query(path)
    assert res.calibrated and list(res.confidence_features) == list(CONFIDENCE_FEATURES)
    model, _ = FusionModel.from_verification(index.bundle.verification)
    again = model.confidence(np.array([res.confidence_features[n] for n in CONFIDENCE_FEATURES]))
    assert again == pytest.approx(res.confidence, abs=1e-12)
    assert res.to_dict()["confidence_features"] == res.confidence_features
    blank = index.query(np.full((300, 400, 3), 100, np.uint8))  # nothing verified: no fused answer
    assert not blank.calibrated and blank.confidence_features == {}


def test_a_fused_answer_without_a_confidence_model_shows_no_confidence_inputs(routed, tmp_path):
    """Its confidence is the vote share, not computed from the answer features: none are shown as its inputs."""
    import dataclasses

    from vforest.format import open_bundle, write_bundle

    with open_bundle(routed[0]) as b:
        content = b.to_content()
    content.verification = dataclasses.replace(content.verification, confidence_features=(), confidence_coefficients=())
    out = tmp_path / "unconfident.vfb"
    write_bundle(out, content, zstd_level=1)
    with Index.open(out) as idx:
        res = idx.query(_queries()[0][0])
    assert res.verified is not None and any(h.probability is not None for h in res.hits)  # fused
    assert not res.calibrated and res.confidence == res.votes[res.place] and res.confidence_features == {}


@pytest.mark.parametrize("blank", [np.full((300, 400, 3), 100, np.uint8), np.full((1, 640, 3), 30, np.uint8)])
def test_min_confidence_withholds_an_answer_the_global_descriptor_alone_gave(index, blank):
    """A photo without keypoints (lens cap, pocket, a 1-pixel strip): the vote share of its global-only ranking
    is not the bundle's calibrated probability, so "not sure" whatever its value; without min_confidence the
    SDK still answers and says how."""
    path, _ = _queries()[0]
    assert index.query(path).calibrated  # the bundle has a fitted confidence
    plain = index.query(blank, top_k=5)
    assert plain.n_keypoints == 0 and plain.used_global_only and plain.place is not None and not plain.calibrated
    res = index.query(blank, top_k=5, min_confidence=0.05)
    assert res.place is None and res.not_sure_reason.startswith("not sure: no keypoints")
    assert "uncalibrated vote share" in res.not_sure_reason and res.hits == plain.hits
    assert index.query(blank, top_k=5, min_confidence=0.0).place == plain.place  # 0: answer everything
    # what min_confidence (and vforest eval's precision against coverage) compares: 0, not the vote share
    assert index.answer_confidence(plain) == 0.0 < plain.confidence
    sure = index.query(path)
    assert index.answer_confidence(sure) == sure.confidence


def test_an_unverified_answer_under_min_confidence_says_why_it_is_uncalibrated(index):
    path, _ = _queries()[0]
    res = index.query(path, verify=0, min_confidence=1.0)
    assert res.place is None and not res.calibrated
    assert res.not_sure_reason.endswith("(an uncalibrated vote share: the answer was not verified)")
