"""Scale-space views (format 1.4, ``view_scales``): extraction, the SDK's query path, the builder and its CLI.

Real OpenCV SIFT on small synthetic textured images; the builder tests use the session's random-init
VGG16 export (conftest's ``vgg16_gem64``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from test_builder_build import _texture, fast_config, make_dataset, write_csv
from vforest.builder.build import BuildConfig, build_bundle
from vforest.builder.errors import BuildError
from vforest.builder.extract import FeatureCache
from vforest.format import open_bundle, write_bundle
from vforest.format.model import LocalFeatureConfig
from vforest.format.testing import make_queryable_content, query_image
from vforest.sdk import Index
from vforest.sdk.features import FeatureConfigError, make_extractor, rootsift

SSMV = (1.0, 0.7071, 0.5)


@pytest.fixture(scope="module")
def textured() -> np.ndarray:
    """A 300 x 400 textured image: larger than max_side below, so the first view is a downscaled one."""
    return _texture(np.random.default_rng(3), 300, 400)


def _opencv_sift(grey: np.ndarray, cap: int):
    kps, desc = cv2.SIFT_create(nfeatures=cap).detectAndCompute(grey, None)
    if len(kps) > cap:
        order = np.argsort([-k.response for k in kps], kind="stable")[:cap]
        kps, desc = [kps[i] for i in order], desc[order]
    return kps, desc


def test_one_view_is_exactly_the_single_view_extraction(textured):
    """No view_scales, or the lone view 1.0, is OpenCV SIFT on the image resized to max_side, as before 1.4."""
    lc = LocalFeatureConfig(max_features=300, max_side=256)
    small_side = 256 / 400
    small = cv2.resize(textured, (256, round(300 * small_side)), interpolation=cv2.INTER_AREA)
    kps, desc = _opencv_sift(cv2.cvtColor(small, cv2.COLOR_BGR2GRAY), 300)
    want_kp = np.array([(k.pt[0] / small_side, k.pt[1] / small_side, k.size / small_side, k.angle) for k in kps], np.float32)
    for views in ((), (1.0,)):
        got = make_extractor(dataclasses.replace(lc, view_scales=views)).extract(textured)
        assert got.scale == small_side
        np.testing.assert_allclose(got.keypoints, want_kp, rtol=1e-6)
        np.testing.assert_array_equal(got.descriptors, rootsift(desc.astype(np.float32)))
    a = make_extractor(lc).extract(textured)
    b = make_extractor(dataclasses.replace(lc, view_scales=(1.0,))).extract(textured)
    assert np.array_equal(a.keypoints, b.keypoints) and np.array_equal(a.descriptors, b.descriptors)


def test_views_add_features_in_the_first_views_frame(textured):
    cap = 150
    lc = LocalFeatureConfig(max_features=cap, max_side=256)
    one = make_extractor(lc).extract(textured)
    multi = make_extractor(dataclasses.replace(lc, view_scales=SSMV)).extract(textured)
    assert one.descriptors.shape[0] == cap  # the texture has more keypoints than the cap
    assert cap < multi.descriptors.shape[0] <= len(SSMV) * cap  # each view keeps at most max_features
    assert multi.keypoints.shape == (multi.descriptors.shape[0], 4) and multi.scale == one.scale
    # the first view's rows are the single-view extraction
    n = one.descriptors.shape[0]
    assert np.array_equal(multi.keypoints[:n], one.keypoints) and np.array_equal(multi.descriptors[:n], one.descriptors)
    # every keypoint lies in the first view's frame (the image resized to max_side)
    h, w = (round(s * one.scale) for s in textured.shape[:2])
    xy = multi.keypoints[:, :2] * multi.scale
    assert (xy >= 0).all() and (xy[:, 0] < w).all() and (xy[:, 1] < h).all()
    # view 2 (0.7071): OpenCV SIFT on the resized view, positions and sizes divided by its scale
    grey = cv2.cvtColor(cv2.resize(textured, (w, h), interpolation=cv2.INTER_AREA), cv2.COLOR_BGR2GRAY)
    view = cv2.resize(grey, (round(w * SSMV[1]), round(h * SSMV[1])), interpolation=cv2.INTER_AREA)
    kps, _ = _opencv_sift(view, cap)
    want = np.array([(k.pt[0] / SSMV[1], k.pt[1] / SSMV[1], k.size / SSMV[1]) for k in kps], np.float32)
    np.testing.assert_allclose(multi.keypoints[n : n + len(kps), :3] * multi.scale, want, rtol=1e-5)


def test_orb_refuses_views():
    orb = LocalFeatureConfig(kind="orb", rootsift=False, descriptor_dim=32, descriptor_layout="bits-u8", view_scales=SSMV)
    with pytest.raises(FeatureConfigError, match="view_scales is a SIFT setting"):
        make_extractor(orb)
    with pytest.raises(BuildError, match="view_scales / --views is a SIFT setting"):
        BuildConfig(features="orb", view_scales=SSMV).validate()


def test_the_sdk_describes_a_multi_view_bundle_with_every_view(tmp_path):
    """Index.describe (the runtime's one extraction) follows the bundle's views; the query answers."""
    paths = {}
    for name, views in (("one", ()), ("ssmv", SSMV)):
        c = make_queryable_content(n_images=24, n_clusters=3, dim=16, seed=2)
        c.local_config = dataclasses.replace(c.local_config, view_scales=views)
        paths[name] = tmp_path / f"{name}.vfb"
        write_bundle(paths[name], c, zstd_level=3)
    img = query_image(5, side=192)
    with Index.open(paths["one"]) as one, Index.open(paths["ssmv"]) as multi:
        f1, fm = one.describe(img), multi.describe(img)
        assert fm.n_keypoints > f1.n_keypoints > 0
        side = multi.bundle.local_config.max_side
        assert (fm.keypoints[:, :2] >= 0).all() and (fm.keypoints[:, :2] < side).all()
        res = multi.query(img, top_k=3)
        assert len(res.hits) == 3


def test_build_config_and_cli_views(tmp_path):
    sift = BuildConfig(features="rootsift").local_config()
    assert sift.kind == "sift"
    assert BuildConfig(features="rootsift", view_scales=SSMV).local_config().view_scales == SSMV
    assert BuildConfig(features="rootsift", view_scales=(1,)).local_config().view_scales == ()  # one view: written as none
    assert BuildConfig(features="rootsift", view_scales=["1", "0.5"]).local_config().view_scales == (1.0, 0.5)
    for bad, msg in (((1.0, 0.5, 0.7), "strictly decreasing"), ((1.0, 0.9, 0.8, 0.7, 0.6), "at most 4"),
                     ((0.7,), "first view must be 1.0"), ((1.0, 0.0), r"in \(0, 1\]"), (("x",), "must be numbers")):
        with pytest.raises(BuildError, match=msg) as ei:
            BuildConfig(features="rootsift", view_scales=bad).validate()
        assert "\n" not in str(ei.value)


@pytest.mark.parametrize("views,msg", [("1,x", "--views must be comma-separated numbers"),
                                       ("1,0.5,0.7", "strictly decreasing"), ("1,nan", "in (0, 1]"),
                                       ("1,0.7071", "")])
def test_cli_views_errors_are_one_line(tmp_path, capsys, views, msg):
    from vforest.sdk.cli import main as vforest

    (tmp_path / "img").mkdir()
    model = tmp_path / "missing.onnx"  # a valid --views gets as far as the model
    args = ["build", str(tmp_path / "img"), "--model", str(model), "-o", str(tmp_path / "x.vfb"), "--views", views]
    rc = vforest(args + ["--features", "rootsift"])
    err = capsys.readouterr().err
    assert rc == 2 and len(err.strip().splitlines()) == 1, err
    assert (msg or "missing.onnx") in err
    if not msg:  # valid views with the default features (ORB): refused, and the line says what to add
        assert vforest(args) == 2
        err = capsys.readouterr().err
        assert len(err.strip().splitlines()) == 1 and "use --features rootsift" in err, err


def test_feature_cache_key_includes_the_views(tmp_path, vgg16_gem64):
    _, model = vgg16_gem64
    one, multi = LocalFeatureConfig(), LocalFeatureConfig(view_scales=SSMV)
    key = lambda lc, cnn_input="feature_image": FeatureCache(tmp_path, model, lc, True, cnn_input)._salt  # noqa: E731
    assert key(one) != key(multi) != key(LocalFeatureConfig(view_scales=(1.0, 0.5)))
    # a single-view config with the CNN input of format <= 1.5 keeps the key it had before format 1.4 (its cached
    # features stay valid); the feature-image CNN input (format 1.6) describes the images differently: a new key
    before = {k: v for k, v in dataclasses.asdict(one).items() if k != "view_scales"}
    want = hashlib.sha256(json.dumps([model.onnx_sha256, before, True], sort_keys=True, default=str).encode()).hexdigest()
    assert key(one, "frame") == want != key(one)


def test_build_with_views_end_to_end(tmp_path, vgg16_gem64):
    """`build_bundle` with views: the bundle records them, holds more features, keeps one coordinate frame."""
    model_path = vgg16_gem64[0]
    root = tmp_path / "images"
    rows = make_dataset(root, seed=1)
    csv_path = tmp_path / "meta.csv"
    write_csv(csv_path, rows)
    cache = tmp_path / "features"
    reports = {}
    for name, views in (("one", ()), ("ssmv", SSMV)):
        reports[name] = build_bundle(root, tmp_path / f"{name}.vfb", metadata_csv=csv_path, model_path=model_path,
                                     config=fast_config(clusters=1, features="rootsift", view_scales=views), progress=False, feature_cache=cache)
    assert sum(reports["ssmv"].descriptors_per_cluster) > sum(reports["one"].descriptors_per_cluster)
    assert reports["ssmv"].config["view_scales"] == list(SSMV) and reports["one"].config["view_scales"] == []
    with open_bundle(tmp_path / "ssmv.vfb") as b:
        assert b.local_config.view_scales == SSMV
        b.verify()
        geo = b.cluster_geometry(0).materialize()  # positions in the frame of the image resized to max_side
        pts = np.asarray(geo.points, np.float32) / geo.units_per_pixel
        assert pts.size and (pts[:, 0] < 200).all() and (pts[:, 1] < 150).all()
    with Index.open(tmp_path / "ssmv.vfb", model_path=model_path) as index:
        res = index.query(str(root / rows[0][0]), top_k=3)
        assert res.place == rows[0][1]
