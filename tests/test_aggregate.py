"""The local aggregate (VLAD): sdk/aggregate.py (runtime) and builder/aggregate.py (training)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from vforest.builder.aggregate import train_local_aggregate
from vforest.builder.errors import BuildError
from vforest.format.model import LocalAggregate, LocalFeatureConfig
from vforest.sdk.aggregate import AggregateError, aggregate, assign, raw_vlad
from vforest.sdk.features import make_extractor
from test_verify import scene  # the textured planar scene the verification tests use

ORB = LocalFeatureConfig(kind="orb", rootsift=False, descriptor_dim=32, descriptor_layout="bits-u8")


def view(img: np.ndarray) -> np.ndarray:
    """The same scene rotated by 20 degrees, scaled by 0.8 and cropped to its central part."""
    h, w = img.shape[:2]
    m = cv2.getRotationMatrix2D((w / 2, h / 2), 20, 0.8)
    out = cv2.warpAffine(img, m, (w, h), borderValue=(128, 128, 128))
    return out[40:h - 40, 60:w - 60]


def _random_descs(rng, n_images: int, layout: str) -> list[np.ndarray]:
    out = []
    for i in range(n_images):
        n = int(rng.integers(40, 120))
        if layout == "bits-u8":
            out.append(rng.integers(0, 256, (n, 32), dtype=np.uint8))
        else:
            d = rng.random((n, 128), dtype=np.float32) + (i % 3) * 0.3 * (np.arange(128) % 3 == 0)
            out.append(np.ascontiguousarray(d, np.float32))
    return out


@pytest.fixture(scope="module")
def sift_scenes():
    ex = make_extractor(LocalFeatureConfig(max_features=500))
    gallery = [ex.extract(scene(s)).descriptors for s in range(1, 13)]
    return ex, gallery


def _cos(a: np.ndarray, b: np.ndarray) -> float:
    return float(a @ b / max(np.linalg.norm(a) * np.linalg.norm(b), 1e-12))


def test_same_seed_same_model_and_a_different_seed_differs():
    descs = _random_descs(np.random.default_rng(0), 12, "float32")
    a = train_local_aggregate(descs, "float32", n_words=8, dim=16, seed=3)
    b = train_local_aggregate(descs, "float32", n_words=8, dim=16, seed=3)
    for f in ("codebook", "projection_mean", "projection", "image_descriptors"):
        assert np.array_equal(getattr(a, f), getattr(b, f)), f
    c = train_local_aggregate(descs, "float32", n_words=8, dim=16, seed=4, max_train_descriptors=300)
    assert not np.array_equal(a.codebook, c.codebook)
    assert a.kind == "vlad" and a.codebook.dtype == np.float32 and a.image_descriptors.dtype == np.float16
    assert a.dim == 11 and a.image_descriptors.shape == (12, 11)  # min(dim, n_images - 1, ...)


@pytest.mark.parametrize("layout", ["float32", "bits-u8"])
def test_runtime_aggregate_of_a_gallery_image_is_its_stored_row(layout):
    descs = _random_descs(np.random.default_rng(1), 10, layout)
    descs[4] = descs[4][:0]  # an image without features
    agg = train_local_aggregate(descs, layout, n_words=8, dim=6, seed=0)
    for i, d in enumerate(descs):
        v = aggregate(agg, d, layout)
        assert v.dtype == np.float32 and v.shape == (agg.dim,)
        np.testing.assert_allclose(v, agg.image_descriptors[i].astype(np.float32), atol=2e-3)
    assert not agg.image_descriptors[4].any()
    norms = np.linalg.norm(agg.image_descriptors.astype(np.float32), axis=1)
    np.testing.assert_allclose(np.delete(norms, 4), 1.0, atol=2e-3)


def test_projection_is_sklearn_pca_whitening_when_not_shrunk():
    from sklearn.decomposition import PCA

    descs = _random_descs(np.random.default_rng(2), 20, "float32")
    agg = train_local_aggregate(descs, "float32", n_words=4, dim=8, seed=0, shrink=0.0)
    raw = np.stack([raw_vlad(agg.codebook, d, "float32") for d in descs]).astype(np.float64)
    ref = PCA(n_components=8, whiten=True, svd_solver="full").fit(raw).transform(raw)
    ours = (raw - agg.projection_mean) @ agg.projection.T.astype(np.float64)
    np.testing.assert_allclose(np.abs(ours), np.abs(ref), atol=1e-3)  # equal up to each axis's sign


def test_raw_vlad_by_hand():
    cb = np.array([[0, 0], [10, 0]], np.float32)
    x = np.array([[1, 1], [1, -3], [9, 0], [5, 0]], np.float32)  # the last is a tie: the lower index wins
    assert assign(x, cb).tolist() == [0, 0, 1, 0]
    v = raw_vlad(cb, x, "float32")
    w0 = np.array([7.0, -2.0]) / np.hypot(7.0, 2.0)  # residuals (1,1) + (1,-3) + (5,0)
    w1 = np.array([-1.0, 0.0])
    np.testing.assert_allclose(v, np.sign(np.r_[w0, w1]) * np.sqrt(np.abs(np.r_[w0, w1])), atol=1e-6)


def test_a_new_view_of_a_scene_is_nearer_its_scene_than_other_scenes(sift_scenes):
    ex, gallery = sift_scenes
    agg = train_local_aggregate(gallery, "float32", n_words=16, dim=32, seed=0)
    db = agg.image_descriptors.astype(np.float32)
    for s in (1, 5, 9):
        q = aggregate(agg, ex.extract(view(scene(s))).descriptors, "float32")
        sims = db @ q
        assert int(np.argmax(sims)) == s - 1, sims
        assert sims[s - 1] > np.delete(sims, s - 1).max() + 0.05


def test_no_descriptors_give_the_zero_vector():
    descs = _random_descs(np.random.default_rng(3), 6, "float32")
    agg = train_local_aggregate(descs, "float32", n_words=4, dim=4, seed=0)
    v = aggregate(agg, np.zeros((0, 128), np.float32), "float32")
    assert v.shape == (agg.dim,) and v.dtype == np.float32 and not v.any()
    raw = raw_vlad(agg.codebook, np.zeros((0, 128), np.float32), "float32")
    assert raw.shape == (4 * 128,) and not raw.any()


@pytest.mark.parametrize(
    "desc, layout, text",
    [
        (np.zeros((5, 64), np.float32), "float32", "64 columns"),
        (np.zeros((5, 128), np.float64), "float32", "must be float32"),
        (np.zeros((5, 128), np.uint8), "bits-u8", "bytes per row"),
        (np.zeros((5, 32), np.float32), "bits-u8", "must be uint8"),
        (np.zeros(128, np.float32), "float32", "2-D"),
        (np.full((2, 128), np.nan, np.float32), "float32", "NaN"),
        (np.zeros((5, 128), np.float32), "half", "unknown descriptor layout"),
    ],
)
def test_bad_descriptors_are_refused_clearly(desc, layout, text):
    descs = _random_descs(np.random.default_rng(4), 5, "float32")
    agg = train_local_aggregate(descs, "float32", n_words=4, dim=4, seed=0)
    with pytest.raises(AggregateError, match=text):
        aggregate(agg, desc, layout)
    assert issubclass(AggregateError, ValueError)


def test_a_model_whose_arrays_disagree_is_refused():
    descs = _random_descs(np.random.default_rng(5), 5, "float32")
    agg = train_local_aggregate(descs, "float32", n_words=4, dim=4, seed=0)
    bad = LocalAggregate("vlad", agg.codebook, agg.projection_mean[:-1], agg.projection, agg.image_descriptors)
    with pytest.raises(AggregateError, match="projection_mean"):
        aggregate(bad, descs[0], "float32")
    with pytest.raises(AggregateError, match="kind"):
        aggregate(LocalAggregate("fisher", agg.codebook, agg.projection_mean, agg.projection, agg.image_descriptors),
                  descs[0], "float32")


def test_builder_refuses_what_it_cannot_train_on():
    with pytest.raises(BuildError, match="no image has local descriptors"):
        train_local_aggregate([np.zeros((0, 128), np.float32)] * 4, "float32", seed=0)
    with pytest.raises(BuildError, match="different widths"):
        train_local_aggregate([np.zeros((3, 128), np.float32), np.zeros((3, 64), np.float32)], "float32", seed=0)
    with pytest.raises(BuildError, match="must be uint8"):
        train_local_aggregate([np.zeros((3, 32), np.float32)], "bits-u8", seed=0)


def test_tiny_gallery_gets_a_random_orthonormal_projection():
    descs = _random_descs(np.random.default_rng(6), 2, "float32")
    notes: list = []
    agg = train_local_aggregate(descs, "float32", n_words=4, dim=16, seed=0, notes=notes)
    assert agg.dim == 16 and not agg.projection_mean.any() and any("no PCA" in n for n in notes)
    np.testing.assert_allclose(agg.projection @ agg.projection.T, np.eye(16), atol=1e-5)
    for i, d in enumerate(descs):
        np.testing.assert_allclose(aggregate(agg, d, "float32"), agg.image_descriptors[i].astype(np.float32), atol=2e-3)


def test_orb_end_to_end():
    ex = make_extractor(ORB)
    gallery = [ex.extract(scene(s)).descriptors for s in range(1, 9)]
    assert all(d.dtype == np.uint8 and d.shape[1] == 32 for d in gallery)
    agg = train_local_aggregate(gallery, "bits-u8", n_words=16, dim=32, seed=0)
    assert agg.codebook.shape == (16, 256)  # bit space
    assert agg.codebook.min() >= -1e-5 and agg.codebook.max() <= 1.0 + 1e-5  # means of 0/1 bits
    q = aggregate(agg, ex.extract(view(scene(3))).descriptors, "bits-u8")
    assert q.shape == (agg.dim,) and abs(float(np.linalg.norm(q)) - 1.0) < 1e-5
    sims = agg.image_descriptors.astype(np.float32) @ q
    assert int(np.argmax(sims)) == 2, sims
