"""Verified answers through Index.query on a real builder bundle: inliers, calibration, "not sure",
old bundles without geometry, and the inlier correspondences in the query trace."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import cv2
import numpy as np
import pytest

import test_sdk_helpers as H
from conftest import data_root
from vforest.format import open_bundle, write_bundle
from vforest.sdk import Index, QueryError

from test_format_roundtrip import reseal  # noqa: E402


@pytest.fixture(scope="module")
def built(tmp_path_factory, vgg16_gem64):
    root = data_root() / "ukbench_subset"
    return H.builder_bundle(tmp_path_factory.mktemp("sdkv"), root if root.is_dir() else None, vgg16_gem64[0], clusters=3)


@pytest.fixture(scope="module")
def index(built):
    with Index.open(built[0], threads=2) as idx:
        yield idx


@pytest.fixture(scope="module")
def images(built):
    path, images_dir, rows = built
    return [str(Path(images_dir) / name) for name, _ in rows], [p for _, p in rows]


def no_match_image() -> np.ndarray:
    """A scene that is in no database: random shapes (SIFT finds plenty, nothing matches geometrically)."""
    rng = np.random.default_rng(123)
    img = np.full((300, 400), 100, np.uint8)
    for _ in range(150):
        x, y = int(rng.integers(0, 400)), int(rng.integers(0, 300))
        cv2.circle(img, (x, y), int(rng.integers(3, 20)), int(rng.integers(0, 256)), -1)
    return cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)


def test_bundle_carries_geometry_and_a_fitted_model(index):
    b = index.bundle
    assert b.has_geometry and b.header.version >= (1, 1)
    vm = b.verification
    assert vm is not None and vm.geometric_model in ("homography", "fundamental") and vm.top_n > 0


def test_a_database_photo_verifies_with_many_inliers(index, images):
    paths, places = images
    res = index.query(paths[5], top_k=5, exclude=[])
    assert res.verified is True and res.verification_reason is None
    assert res.hits[0].inliers is not None and res.hits[0].inliers >= 20
    assert res.hits[0].place == places[5]
    others = [h.inliers for h in res.hits if h.place != places[5] and h.inliers is not None]
    assert all(n < res.hits[0].inliers / 2 for n in others)
    assert res.timings["verify"] > 0.0
    assert res.verification is not None and res.verification.checked >= 1
    assert res.to_dict()["verified"] is True and res.to_dict()["hits"][0]["inliers"] == res.hits[0].inliers


def test_verification_off_and_bad_arguments(index, images):
    paths, _ = images
    res = index.query(paths[0], verify=0)
    assert res.verified is None and "off" in res.verification_reason
    assert all(h.inliers is None for h in res.hits)
    for bad in (dict(verify=-1), dict(verify=1.5), dict(min_confidence=1.5), dict(min_confidence="high")):
        with pytest.raises(QueryError):
            index.query(paths[0], **bad)


def test_verify_counts_against_the_budget(index, images):
    paths, _ = images
    f = index.describe(paths[3])
    res = index.search(f, budget_ms=1e-3)  # spent before the search even starts
    assert res.budget_exhausted and res.verified is None and "budget" in res.verification_reason


def test_min_confidence_says_not_sure_on_a_query_with_no_true_match(index, images):
    paths, _ = images
    f = index.describe(no_match_image())
    sure = index.search(f, top_k=5)
    assert sure.place is not None and sure.not_sure_reason is None
    assert not sure.verified  # nothing in the database matches it geometrically
    res = index.search(f, top_k=5, min_confidence=0.9)
    assert res.place is None and res.not_sure_reason.startswith("not sure")
    assert res.hits == sure.hits  # the hits are still there to look at
    match = index.search(index.describe(paths[5]), top_k=5)
    # what tells the two apart is geometry: this small bundle has no fitted confidence (too few wrong self-test
    # answers to fit one), and two uncalibrated vote shares need not order a true match above no match
    assert match.verified is True and match.hits[0].inliers > 4 * max(h.inliers or 0 for h in sure.hits)
    # (the branch "both calibrated => match.confidence > sure.confidence" never ran here: say so, so that a bundle
    # that starts fitting a confidence makes this test ask for that comparison instead of passing silently)
    assert not match.calibrated and not sure.calibrated


def test_old_bundle_opens_and_says_it_is_not_verified(tmp_path, built, images):
    paths, places = images
    with open_bundle(built[0]) as b:
        content = b.to_content()
    for cl in content.clusters:
        cl.geometry = None
    content.verification = None
    old = tmp_path / "old.vfb"
    write_bundle(old, content, zstd_level=3)
    data = bytearray(old.read_bytes())
    data[14:16] = (0).to_bytes(2, "little")  # a format 1.0 header
    old.write_bytes(bytes(reseal(data)))
    with Index.open(old, threads=1) as idx:
        assert idx.bundle.header.version == (1, 0)
        res = idx.query(paths[5], top_k=5)
    assert res.verified is None and "rebuild" in res.verification_reason and "1.1" in res.verification_reason
    assert all(h.inliers is None for h in res.hits) and not res.calibrated
    assert res.place == places[5]


def test_trace_draws_inlier_correspondences(tmp_path, index, images):
    pytest.importorskip("rerun")
    from test_viewer_trace import Recording
    from vforest.viewer import QueryTracer

    paths, _ = images
    out = tmp_path / "v.rrd"
    with QueryTracer(out, image_root=Path(paths[0]).parent, top_k=3) as tracer:
        res = index.query(paths[5], top_k=3, tracer=tracer)
    rec = Recording(out)
    strips = rec.values("query/matches/0/inliers", "LineStrips2D:strips")
    assert strips, sorted(e for e in rec.entities if "matches" in e)
    (lines,) = strips.values()
    assert len(lines) == min(res.hits[0].inliers, 1000)
    assert "/query/matches/0" in rec.entities
