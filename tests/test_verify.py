"""Geometric verification (sdk/verify.py) on synthetic planar scenes and on real ukbench views."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from vforest.builder.vocabulary import build_cluster_index, train_vocabulary_tree
from vforest.format import open_bundle, write_bundle
from vforest.format.testing import make_synthetic_content
from vforest.sdk.features import SiftExtractor, load_image
from vforest.sdk.verify import (BundleGeometry, VerifyConfig, VerifyConfigError, VerifyQuery, fit_model, tentative_matches,
                                verify)
from vforest.sdk.vocabulary import quantize
from vforest.format.model import LocalFeatureConfig

UKBENCH = Path(os.environ.get("VFOREST_DATA", Path(__file__).resolve().parents[2] / "shared" / "datasets")) / "ukbench_subset"
if not UKBENCH.is_dir():
    UKBENCH = Path("/work/shared/datasets/ukbench_subset")


def scene(seed: int, h: int = 480, w: int = 640) -> np.ndarray:
    """A textured planar scene: random shapes of random grey levels, lightly blurred."""
    rng = np.random.default_rng(seed)
    img = np.full((h, w), 128, np.uint8)
    for _ in range(260):
        c = int(rng.integers(0, 256))
        x, y = int(rng.integers(0, w)), int(rng.integers(0, h))
        if rng.random() < 0.5:
            cv2.circle(img, (x, y), int(rng.integers(3, 25)), c, -1)
        else:
            cv2.rectangle(img, (x, y), (x + int(rng.integers(4, 40)), y + int(rng.integers(4, 40))), c, -1)
    return cv2.cvtColor(cv2.GaussianBlur(img, (3, 3), 0), cv2.COLOR_GRAY2BGR)


H_TRUE = np.array([[0.9, 0.08, 30.0], [-0.05, 0.95, 20.0], [1e-4, -5e-5, 1.0]])


def sift_small(ex: SiftExtractor, bgr: np.ndarray):
    f = ex.extract(bgr)
    pts = f.keypoints[:, :2] * f.scale
    return pts.astype(np.float32), f.descriptors


@pytest.fixture(scope="module")
def planar(tmp_path_factory):
    """A one-cluster bundle of two database images (a planar scene and a look-alike of the same kind)."""
    ex = SiftExtractor(LocalFeatureConfig())
    ref, other = scene(1), scene(2)
    (p0, d0), (p1, d1) = sift_small(ex, ref), sift_small(ex, other)
    tree = train_vocabulary_tree(np.concatenate([d0, d1]), 8, 3, seed=0)
    cl = build_cluster_index(tree, [d0, d1], 0, keypoints=[p0, p1])
    content = make_synthetic_content(n_images=2, n_clusters=1, dim=16)
    content.clusters = [cl]
    path = tmp_path_factory.mktemp("planar") / "p.vfb"
    write_bundle(path, content)
    query = cv2.warpPerspective(ref, H_TRUE, (640, 480), borderValue=(128, 128, 128))
    qp, qd = sift_small(ex, query)
    return path, tree, qp, qd


def test_planar_scene_verifies_and_look_alike_does_not(planar):
    path, tree, qp, qd = planar
    with open_bundle(path) as b:
        assert b.has_geometry
        q = VerifyQuery(qp, {0: quantize(b.cluster(0).tree, qd)})
        v = verify(q, [1, 0], BundleGeometry(b), VerifyConfig())
    assert [h.image_index for h in v.hits] == [1, 0] and not v.budget_exhausted
    look_alike, true = v.hits
    assert true.model_found and true.inliers >= 60, true
    assert look_alike.inliers < 15, look_alike
    assert true.inliers >= 5 * max(look_alike.inliers, 1)
    # the inliers are correspondences of the known homography (database -> query), to within a few pixels
    proj = cv2.perspectiveTransform(true.db_inliers.reshape(-1, 1, 2).astype(np.float64), H_TRUE).reshape(-1, 2)
    err = np.linalg.norm(proj - true.query_inliers, axis=1)
    assert np.median(err) < 1.5 and np.mean(err < 5.0) > 0.9


def test_fundamental_model_also_verifies(planar):
    path, tree, qp, qd = planar
    with open_bundle(path) as b:
        q = VerifyQuery(qp, {0: quantize(b.cluster(0).tree, qd)})
        v = verify(q, [0, 1], BundleGeometry(b), VerifyConfig(model="fundamental"))
    assert v.hits[0].inliers >= 60 and v.hits[0].inliers > 2 * v.hits[1].inliers


def test_deadline_stops_before_the_first_candidate(planar):
    path, tree, qp, qd = planar
    with open_bundle(path) as b:
        q = VerifyQuery(qp, {0: quantize(b.cluster(0).tree, qd)})
        v = verify(q, [0, 1], BundleGeometry(b), VerifyConfig(), deadline=0.0)
    assert v.budget_exhausted and v.checked == 0 and v.requested == 2


def test_top_n_limits_the_work(planar):
    path, tree, qp, qd = planar
    with open_bundle(path) as b:
        q = VerifyQuery(qp, {0: quantize(b.cluster(0).tree, qd)})
        v = verify(q, [1, 0], BundleGeometry(b), VerifyConfig(top_n=1))
    assert v.checked == 1 and v.hits[0].image_index == 1


def test_tentative_matches_are_one_to_one():
    rng = np.random.default_rng(0)
    qw = rng.integers(0, 300, 200)
    dw = np.sort(rng.integers(0, 300, 150))
    for cfg in (VerifyConfig(max_pairs_per_word=9), VerifyConfig(max_pairs_per_word=9, coarse=True)):
        parents = np.arange(300) // 3
        qi, di = tentative_matches(qw, dw, parents, cfg)
        assert qi.size > 0 and len(set(qi.tolist())) == qi.size and len(set(di.tolist())) == di.size
        leaf = qw[qi] == dw[di]
        assert np.all(leaf | (parents[qw[qi]] == parents[dw[di]]))
        if not cfg.coarse:
            assert leaf.all()


def test_bursty_words_are_skipped():
    qw = np.array([5] * 10 + [7])
    dw = np.array([5] * 10 + [7])
    qi, di = tentative_matches(qw, dw, None, VerifyConfig(max_pairs_per_word=4))
    assert qi.tolist() == [10] and di.tolist() == [10]


def test_degenerate_point_sets_give_no_model():
    """Collinear / repeated points (where USAC may raise cv2.error) count as no model, never an exception."""
    line = np.stack([np.arange(40, dtype=np.float32), np.zeros(40, np.float32)], 1)
    same = np.zeros((40, 2), np.float32)
    for cfg in (VerifyConfig(model="fundamental"), VerifyConfig(model="homography")):
        for a, b in ((line, line), (same, same), (line, same)):
            assert fit_model(a, b, cfg) is None
    assert fit_model(line[:3], line[:3], VerifyConfig()) is None


@pytest.mark.parametrize("bad, message", [
    (dict(model="affine"), "unknown geometric model 'affine'"),
    (dict(method="lmeds"), "unknown USAC method 'lmeds'"),
    (dict(threshold_px=0.0), "threshold_px must be a positive number"),
    (dict(threshold_px="4"), "threshold_px must be a positive number"),
    (dict(top_n=-1), "top_n must be an integer >= 0"),
    (dict(top_n=True), "top_n must be an integer >= 0"),
    (dict(min_tentative=3), "min_tentative must be an integer >= 4"),
    (dict(max_iters=2.5), "min_tentative must be an integer >= 4"),
    (dict(min_inliers=0), "min_inliers integers >= 1"),
    (dict(confidence=1.0), "confidence must be a number in \\(0, 1\\)"),
])
def test_bad_config_is_refused(bad, message):
    with pytest.raises(VerifyConfigError, match=message):
        VerifyConfig(**bad).validate()
    VerifyConfig().validate()  # the defaults pass


@pytest.mark.skipif(not UKBENCH.is_dir(), reason="ukbench_subset not found (../shared/datasets/ukbench_subset)")
def test_ukbench_views_of_one_object_outverify_other_objects(tmp_path):
    """Real photos: views of the same object get more inliers than any view of other objects (most of them)."""
    ex = SiftExtractor(LocalFeatureConfig())
    files = [UKBENCH / f"ukbench{n:05d}.jpg" for n in range(12)]  # objects 0, 1, 2
    feats = [sift_small(ex, load_image(f)) for f in files]
    tree = train_vocabulary_tree(np.concatenate([d for _, d in feats]), 10, 3, seed=0)
    cl = build_cluster_index(tree, [d for _, d in feats], 0, keypoints=[p for p, _ in feats])
    content = make_synthetic_content(n_images=12, n_clusters=1, dim=16)
    content.clusters = [cl]
    write_bundle(tmp_path / "uk.vfb", content)
    wins = 0
    with open_bundle(tmp_path / "uk.vfb") as b:
        g = BundleGeometry(b)
        for qi in range(12):
            q = VerifyQuery(feats[qi][0], {0: quantize(b.cluster(0).tree, feats[qi][1])})
            v = verify(q, [j for j in range(12) if j != qi], g, VerifyConfig(top_n=11)).inliers_of()
            same = max(v[j] for j in v if j // 4 == qi // 4)
            other = max(v[j] for j in v if j // 4 != qi // 4)
            wins += same > other
    assert wins >= 9, wins
