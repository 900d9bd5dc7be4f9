"""Evidence-aware fusion and calibrated confidence: fitted from self-test queries, applied by the SDK."""

from __future__ import annotations

import numpy as np
import pytest

from vforest.builder.evaluation import precision_coverage
from vforest.builder.fit_verification import SelfTestQuery, expected_calibration_error, fit_verification, sample_held_out
from vforest.sdk.fusion import CONFIDENCE_FEATURES, FUSION_FEATURES, FusionModel, evidence_of, fuse


def synthetic_queries(n: int, seed: int = 0, top_n: int = 10):
    """Queries whose right candidates have many inliers when the query has many keypoints, and whose global
    similarity is what tells them apart when it has few (the two regimes the fusion must weigh)."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        place = f"p{i % 25}"
        rich = rng.random() < 0.6
        ev = evidence_of(int(rng.integers(500, 1000)) if rich else int(rng.integers(3, 30)), 1000)
        right = rng.random(top_n) < 0.3
        places = [place if r else f"q{rng.integers(1000)}" for r in right]
        merged = rng.normal(0, 1, top_n) + 0.3 * right
        glob = rng.normal(0.5, 0.1, top_n) + (0.25 if not rich else 0.02) * right
        inl_h = np.where(right & rich, rng.integers(20, 120, top_n), rng.integers(0, 9, top_n)).astype(float)
        inl_f = inl_h + rng.integers(5, 25, top_n)
        order = np.argsort(-merged)
        out.append(SelfTestQuery(place, [places[j] for j in order], merged[order], glob[order],
                                 {"homography": inl_h[order], "fundamental": inl_f[order]}, top_n, ev))
    return out


def test_fit_learns_evidence_dependent_weights_and_beats_the_merged_order():
    qs = synthetic_queries(400)
    vm, rep = fit_verification(qs, top_n=10, threshold_px=4.0)
    assert vm is not None and rep["fitted"]
    assert vm.fusion_features == FUSION_FEATURES and len(vm.fusion_coefficients) == len(FUSION_FEATURES) + 1
    assert vm.confidence_features == CONFIDENCE_FEATURES
    c = dict(zip(("intercept",) + FUSION_FEATURES, vm.fusion_coefficients))
    assert c["log_inliers_x_evidence"] > 0  # inliers count for more when the query has many keypoints
    assert c["global_x_evidence"] < 0  # and the global descriptor for more when it has few
    assert rep["models"][vm.geometric_model]["r1_fused_oof"] > rep["r1_merged"] + 0.15
    assert 0 <= rep["confidence_ece_oof"] < 0.1
    # applied at query time on fresh queries: better R@1 than the merged order, calibrated confidence
    fm, why = FusionModel.from_verification(vm)
    assert why is None
    fresh = synthetic_queries(400, seed=1)
    conf, right, merged_right = [], [], []
    for q in fresh:
        a = fuse(q.candidate_places, q.merged, q.global_sim, q.inliers[vm.geometric_model], q.n_verified, q.evidence, fm)
        conf.append(a.confidence)
        right.append(a.place == q.place)
        merged_right.append(q.candidate_places[0] == q.place)
        assert sorted(a.order.tolist()) == list(range(len(q.candidate_places)))
    assert np.mean(right) > np.mean(merged_right) + 0.15
    assert expected_calibration_error(np.array(conf), np.array(right)) < 0.1


def test_the_costlier_fundamental_model_is_kept_only_when_it_wins_beyond_chance():
    import dataclasses

    qs = synthetic_queries(400)
    # the same inliers under both models: a tie keeps the homography (several times cheaper per candidate)
    same = [dataclasses.replace(q, inliers={"homography": q.inliers["homography"], "fundamental": q.inliers["homography"]})
            for q in qs]
    vm, rep = fit_verification(same, top_n=10, threshold_px=4.0)
    assert vm.geometric_model == "homography" and rep["geometric_model_rule"].startswith("homography: ")
    # homography inliers that carry no signal: the fundamental matrix's answers are right far more often
    rng = np.random.default_rng(5)
    blind = [dataclasses.replace(q, inliers={"homography": rng.integers(0, 9, q.n_verified).astype(float),
                                             "fundamental": q.inliers["fundamental"]}) for q in qs]
    vm, rep = fit_verification(blind, top_n=10, threshold_px=4.0)
    assert vm.geometric_model == "fundamental" and rep["geometric_model_rule"].startswith("fundamental: ")
    assert rep["models"]["fundamental"]["r1_fused_oof"] > rep["models"]["homography"]["r1_fused_oof"]


def test_too_few_positives_is_not_fitted():
    qs = synthetic_queries(30)
    for q in qs:
        q.candidate_places = ["elsewhere"] * len(q.candidate_places)
    vm, rep = fit_verification(qs, top_n=10, threshold_px=4.0)
    assert vm is None and not rep["fitted"] and "too few" in rep["reason"]


def test_unknown_feature_names_are_not_applied():
    from vforest.format.model import VerificationModel

    vm = VerificationModel("homography", 4.0, 10, ("merged", "mystery"), (0.0, 1.0, 2.0))
    fm, why = FusionModel.from_verification(vm)
    assert fm is None and "mystery" in why
    assert FusionModel.from_verification(None)[0] is None


def test_confidence_models_use_their_own_subset_of_the_answer_features():
    from vforest.format.model import VerificationModel

    fusion = (0.0,) * (len(FUSION_FEATURES) + 1)
    # a bundle written before log_rival_inliers: four features, still calibrated, the rival's inliers ignored
    older = VerificationModel("homography", 4.0, 10, FUSION_FEATURES, fusion,
                              ("evidence", "log_inliers", "margin_logit", "place_logit"), (-1.0, 0.5, 1.0, 0.0, 0.0))
    fm, why = FusionModel.from_verification(older)
    assert why is None and fm.confidence_coefficients is not None
    from vforest.sdk.fusion import answer_features

    a = answer_features(0.9, 0.1, 30, 0.8, rival_inliers=0)
    b = answer_features(0.9, 0.1, 30, 0.8, rival_inliers=200)
    expect = 1.0 / (1.0 + np.exp(-(-1.0 + 0.5 * 0.8 + np.log1p(30))))
    assert fm.confidence(a) == pytest.approx(expect) and fm.confidence(b) == pytest.approx(expect)
    # the current five: a rival place with as much geometry lowers the confidence when its weight is negative
    names = CONFIDENCE_FEATURES
    coef = (0.0,) + tuple(-1.0 if n == "log_rival_inliers" else 0.0 for n in names)
    fm5, _ = FusionModel.from_verification(VerificationModel("homography", 4.0, 10, FUSION_FEATURES, fusion, names, coef))
    assert fm5.confidence(b) < fm5.confidence(a) == pytest.approx(0.5)
    # a name this SDK does not know: the answer is not calibrated
    odd = VerificationModel("homography", 4.0, 10, FUSION_FEATURES, fusion, ("place_logit", "mystery"), (0.0, 1.0, 1.0))
    fm_odd, why = FusionModel.from_verification(odd)
    assert why is None and fm_odd.confidence_coefficients is None and fm_odd.confidence(a) is None


def test_held_out_sample_only_has_places_with_a_second_image():
    places = ["a", "a", "b", "c", "c", "c"]
    held = sample_held_out(places, 10, 0)
    assert held.tolist() == [0, 1, 3, 4, 5]
    assert len(sample_held_out(places * 100, 50, 0)) == 50


def test_precision_coverage_curve():
    conf = [0.95, 0.9, 0.9, 0.6, 0.2, None]
    ok = [True, True, False, True, False, False]
    r = precision_coverage(conf, ok)
    assert r["n"] == 6 and r["accuracy"] == pytest.approx(0.5)
    assert r["coverage_at_precision"]["0.95"] == pytest.approx(1 / 6)
    assert r["coverage_at_precision"]["0.9"] == pytest.approx(1 / 6)
    cov = [p["coverage"] for p in r["curve"]]
    assert cov == sorted(cov) and cov[-1] == 1.0
    assert r["curve"][1] == {"threshold": 0.9, "coverage": pytest.approx(0.5), "precision": pytest.approx(2 / 3)}
    assert sum(b["n"] for b in r["reliability"]) == 6


def test_the_build_fits_the_confidence_on_new_walk_searches_too(tmp_path, vgg16_gem64):
    """The sample's file names carry their walk (``*_frame_N``): every held-out frame whose walk has other gallery
    images is searched once more with that whole walk left out, and the fit sees both kinds."""
    import csv
    import shutil
    from pathlib import Path

    from vforest.builder.build import BuildConfig, build_bundle

    data = Path(__file__).resolve().parents[1] / "examples" / "data"
    rows = list(csv.DictReader(open(data / "gallery.csv", newline="")))
    cfg = BuildConfig(features="orb", clusters=1, depth=3, max_side=240, max_features=200, zstd_level=3, embed_model=False)
    rep = build_bundle(data / "gallery", tmp_path / "walks.vfb", metadata_csv=data / "gallery.csv",
                       model_path=vgg16_gem64[0], config=cfg, progress=False).verification
    assert rep["self_test_walk_excluded"] > 0
    held = sample_held_out([r["place"] for r in rows], cfg.self_test_queries, cfg.seed)
    assert rep["self_test_queries"] == rep["self_test_walk_excluded"] + len(held)
    assert rep["r1_walk_excluded"] < rep["r1_self_excluded"]  # a new walk is harder: its neighbours are gone
    # the same images under names that say nothing about their walk: only the frame itself is left out
    plain = tmp_path / "plain"
    plain.mkdir()
    with open(plain / "places.csv", "w") as f:
        f.write("image,place\n")
        for i, r in enumerate(rows):
            shutil.copy(data / "gallery" / r["image"], plain / f"img{i:03d}.jpg")
            f.write(f"img{i:03d}.jpg,{r['place']}\n")
    rep = build_bundle(plain, tmp_path / "plain.vfb", metadata_csv=plain / "places.csv", model_path=vgg16_gem64[0],
                       config=cfg, progress=False).verification
    assert rep["self_test_walk_excluded"] == 0 and "r1_walk_excluded" not in rep


def test_precision_coverage_interval_holds_the_figure_and_narrows_with_more_queries():
    rng = np.random.default_rng(3)

    def sample(n):
        conf = rng.uniform(0, 1, n)
        return conf, rng.uniform(0, 1, n) < conf  # calibrated: right with probability = confidence

    small, large = precision_coverage(*sample(100)), precision_coverage(*sample(2000))
    for r in (small, large):
        lo, hi = r["coverage_at_precision_ci"]["0.9"]
        assert 0.0 <= lo <= r["coverage_at_precision"]["0.9"] <= hi <= 1.0
    width = {name: r["coverage_at_precision_ci"]["0.9"][1] - r["coverage_at_precision_ci"]["0.9"][0]
             for name, r in (("small", small), ("large", large))}
    assert width["large"] < width["small"] / 2
    # seeded: the same answers give the same interval
    conf, ok = sample(200)
    assert precision_coverage(conf, ok)["coverage_at_precision_ci"] == precision_coverage(conf, ok)["coverage_at_precision_ci"]
