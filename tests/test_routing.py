"""The "images" router (sdk/routing.py) and its build-time fit (builder/routing_fit.py), on constructed data."""

from __future__ import annotations

import numpy as np
import pytest

from vforest.builder.routing_fit import (RouteSample, fit_auto, new_walk_check, route_samples, self_check,
                                         weak_routing_warning)
from vforest.format.validate import MAX_AUTO_IMAGES
from vforest.sdk.query import DEFAULT_VISIT
from vforest.sdk.routing import (
    ImageRouter,
    auto_visit_count,
    cluster_best,
    fuse_by_evidence,
    image_similarities,
    kth_best,
    nearest_first,
    standardised,
)


def _unit(x):
    return (x / np.linalg.norm(x, axis=-1, keepdims=True)).astype(np.float32)


def _new_camera_case(seed=0):
    """4 clusters of 50 images.  The query shows image 170 (cluster 3).  Its CNN descriptor is off, as on an
    unfamiliar camera: a blend of cluster 0's images (near many, distinctive for none); its local aggregate
    still matches image 170."""
    rng = np.random.default_rng(seed)
    n, k = 200, 4
    starts = np.arange(0, n + 1, n // k)
    cnn = _unit(rng.normal(size=(n, 32)))
    agg = _unit(rng.normal(size=(n, 64)))
    q_cnn = _unit(cnn[:50].mean(axis=0) + 0.02 * rng.normal(size=32))
    q_agg = _unit(agg[170] + 0.3 * rng.normal(size=64) / 8)
    return starts, cnn, agg, q_cnn, q_agg, 170


def test_fused_router_finds_the_cluster_the_cnn_alone_misses():
    starts, cnn, agg, q_cnn, q_agg, right = _new_camera_case()
    cnn_only = ImageRouter(starts, [(cnn, "l2")])
    fused = ImageRouter(starts, [(cnn, "l2"), (agg, "cos")])
    s1, _ = cnn_only.image_scores([q_cnn])
    s2, w = fused.image_scores([q_cnn, q_agg])
    right_cluster = int(np.searchsorted(starts, right, side="right") - 1)
    assert int(nearest_first(-cnn_only.cluster_scores(s1))[0]) != right_cluster
    assert int(nearest_first(-fused.cluster_scores(s2))[0]) == right_cluster
    assert w[1] > w[0]  # the aggregate stood out more, so it weighs more
    assert int(np.argmax(s2)) == right


def test_a_missing_signal_leaves_the_other_alone():
    starts, cnn, agg, q_cnn, _, _ = _new_camera_case()
    fused = ImageRouter(starts, [(cnn, "l2"), (agg, "cos")])
    s, w = fused.image_scores([q_cnn, None])  # a query with no keypoints has no aggregate
    np.testing.assert_allclose(s, standardised(image_similarities(q_cnn, cnn, "l2")), rtol=1e-5, atol=1e-5)
    assert w.tolist() == [1.0, 0.0]


def test_standardised_scores_do_not_depend_on_the_scale_of_a_signal():
    rng = np.random.default_rng(1)
    s = rng.normal(size=500).astype(np.float32)
    np.testing.assert_allclose(standardised(s), standardised(7.0 * s + 3.0), rtol=1e-4, atol=1e-4)
    a, b = rng.normal(size=300), rng.normal(size=300)
    f1, _ = fuse_by_evidence([a, b])
    f2, _ = fuse_by_evidence([100.0 * a, b])
    np.testing.assert_allclose(f1, f2, rtol=1e-4, atol=1e-4)


def test_l2_similarity_ranks_as_the_euclidean_distance():
    rng = np.random.default_rng(2)
    x = rng.normal(size=(50, 8)).astype(np.float32)
    q = rng.normal(size=8).astype(np.float32)
    d = np.linalg.norm(x - q, axis=1)
    np.testing.assert_allclose(-image_similarities(q, x, "l2"), d ** 2, rtol=1e-4, atol=1e-4)
    assert np.array_equal(np.argsort(-image_similarities(q, x, "l1")), np.argsort(np.abs(x - q).sum(1)))
    with pytest.raises(ValueError, match="dimension"):
        image_similarities(q[:4], x, "l2")


def test_cluster_best_handles_empty_clusters_and_masks():
    s = np.array([1.0, 5.0, 2.0, 9.0, 3.0], np.float32)
    starts = np.array([0, 2, 2, 5])  # cluster 1 is empty
    assert cluster_best(s, starts).tolist() == [5.0, -np.inf, 9.0]
    r = ImageRouter(starts, [(np.eye(5, dtype=np.float32), "cos")])
    mask = np.array([True, True, True, False, True])
    assert r.cluster_scores(s, mask).tolist() == [5.0, -np.inf, 3.0]


def test_auto_visits_the_clusters_of_the_best_images_within_the_cap():
    s = np.array([10.0, 9.5, 8.0, 2.0])  # clusters' best image scores, route order
    images = np.array([10.0, 9.9, 9.5, 9.0, 8.0, 2.0])  # image scores: 10 and 9.9 in cluster 0, ...
    assert auto_visit_count(s, kth_best(images, 1), 4) == 1
    assert auto_visit_count(s, kth_best(images, 2), 4) == 1  # both best images are in the first cluster
    assert auto_visit_count(s, kth_best(images, 3), 4) == 2
    assert auto_visit_count(s, kth_best(images, 5), 4) == 3
    assert auto_visit_count(s, kth_best(images, 100), 4) == 4
    assert auto_visit_count(s, kth_best(images, 100), 2) == 2
    assert kth_best(np.array([-np.inf, 3.0, 1.0]), 5) == 1.0 and kth_best(np.array([-np.inf]), 1) == -np.inf


def _sample(n_images_before_right: int, right_rank: int = 1):
    """A frame whose right cluster (route rank ``right_rank``) has its best image after that many better ones."""
    top = np.linspace(10.0, 0.0, 50).astype(np.float32)
    ordered = np.array([top[0]] + [top[n_images_before_right]] * right_rank + [top[-1]], np.float32)
    return RouteSample(ordered if right_rank else ordered[:1], right_rank, top)


def test_fit_auto_without_reachable_frames_visits_the_default_nearest_clusters():
    # no held-out frame has another image of its place (e.g. one image per place): nothing to fit, so "auto" must
    # not shrink to one cluster; it visits as many as a bundle without fitted routing
    lonely = [RouteSample(np.array([10.0, 1.0], np.float32), None, np.linspace(10, 0, 50).astype(np.float32))] * 5
    for samples in (lonely, []):
        assert fit_auto(samples, 2) == (MAX_AUTO_IMAGES, 2)
        assert fit_auto(samples, 25) == (MAX_AUTO_IMAGES, DEFAULT_VISIT)
    assert fit_auto(lonely, 1) == (1, 1)


def test_fit_auto_takes_the_fewest_images_that_reach_the_target():
    samples = [RouteSample(np.array([10.0, 1.0], np.float32), 0, np.linspace(10, 0, 50).astype(np.float32))] * 95 \
        + [_sample(3)] * 4 + [_sample(30)]
    auto_images, max_visit = fit_auto(samples, 3, target=0.99)
    assert auto_images == 4  # the 4th best image opens the right cluster of 4 of the 5 harder frames
    assert max_visit == 2
    check = self_check(samples, auto_images, max_visit)
    assert check["reach_at_1"] == pytest.approx(0.95)
    assert check["reach_auto"] == pytest.approx(0.99)
    assert weak_routing_warning(check, 3) is None
    weak = weak_routing_warning({"reach_at_1": 0.34}, 25)
    assert "34 %" in weak and "fewer clusters" in weak


def test_route_samples_exclude_the_frame_itself():
    # two clusters; each place has one image in each: with the frame itself excluded, its twin in the other
    # cluster is the nearest image, so that cluster comes first (unexcluded, its own cluster would)
    starts = np.array([0, 2, 4])
    rows = _unit(np.array([[1, 0], [0, 1], [1, 0.05], [0.05, 1]], np.float32))
    places = ["a", "b", "a", "b"]
    r = ImageRouter(starts, [(rows, "l2")])
    out = route_samples(r, places, [0, 1])
    assert [s.right_rank for s in out] == [0, 0]


def test_new_walk_check_leaves_the_whole_walk_out_and_warns_when_routing_is_weak():
    # place "a" frames 0, 1 come from walk w1, in cluster 0.  Left out alone, each finds its walk mate there.  With
    # walk w1 left out, the nearest image is frame 2 (place b, cluster 0); place a's other image, frame 3, is in
    # cluster 1, which the route ranks second
    starts = np.array([0, 3, 5])
    rows = _unit(np.array([[1, 0, 0], [1, 0.05, 0], [0.9, 0.4, 0], [0, 1, 0], [0, 0, 1]], np.float32))
    places, walks = ["a", "a", "b", "a", "b"], ["w1", "w1", "w2", "w2", "w1"]
    r = ImageRouter(starts, [(rows, "l2")])
    held = [0, 1]
    plain = self_check(route_samples(r, places, held), 1, 2)
    assert plain["reach_at_1"] == 1.0
    check = new_walk_check(r, places, held, walks, 1, 2, starts)
    assert check == {"new_walk_queries": 2, "new_walk_reach_at_1": 0.0, "new_walk_reach_auto": 0.0,
                     "new_walk_mean_visit_auto": 1.0}
    assert new_walk_check(r, places, held, walks, 5, 2, starts)["new_walk_reach_auto"] == 1.0  # visiting two reaches it
    assert weak_routing_warning(plain, 2) is None
    warn = weak_routing_warning({**plain, **check}, 2)
    assert "walks not in the gallery" in warn and "0 %" in warn
    assert new_walk_check(r, places, held, [None] * 5, 1, 2, starts) == {}  # walks unknown: nothing to add
