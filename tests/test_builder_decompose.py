"""Decomposition (k-means / k-means++ / mini-batch), balance, auto-k rule, whitening: no images needed."""

from __future__ import annotations

import numpy as np
import pytest

from vforest.builder.decompose import (
    ALGORITHMS,
    SweepPoint,
    assign,
    auto_range,
    balance_of,
    choose_k,
    decompose,
    run_decomposition,
)
from vforest.builder.errors import BuildError, DecompositionError
from vforest.builder.globaldesc import apply_global_config, learn_global_config
from vforest.format.model import ModelDescriptor


def blobs(k=5, per=40, dim=16, seed=0, spread=0.05):
    rng = np.random.default_rng(seed)
    centres = rng.normal(size=(k, dim)) * 3
    x = np.concatenate([c + spread * rng.normal(size=(per, dim)) for c in centres]).astype(np.float32)
    return x, np.repeat(np.arange(k), per)


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_each_algorithm_recovers_separated_blobs(algorithm):
    x, truth = blobs()
    res = run_decomposition(x, 5, algorithm=algorithm, seed=3)
    d = res.decomposition
    assert d.algorithm == algorithm and d.k == 5 and d.seed == 3
    assert d.centroids.dtype == np.float32 and d.centroids.shape == (5, 16)
    assert d.cluster_sizes.dtype == np.int64 and d.cluster_sizes.sum() == len(x)
    # every true blob maps to exactly one cluster
    for b in range(5):
        assert len(set(res.labels[truth == b].tolist())) == 1
    assert d.balance == pytest.approx(1.0)
    # distortion is the k-means inertia
    inertia = sum(((x[res.labels == j] - d.centroids[j]) ** 2).sum() for j in range(5))
    assert d.distortion == pytest.approx(inertia, rel=1e-3)


def test_deterministic_for_a_seed():
    x, _ = blobs(k=6, spread=1.0, seed=1)
    a = run_decomposition(x, 6, algorithm="kmeans", seed=7)
    b = run_decomposition(x, 6, algorithm="kmeans", seed=7)
    assert np.array_equal(a.labels, b.labels)
    assert a.decomposition.centroids.tobytes() == b.decomposition.centroids.tobytes()


def test_k1_is_the_mean():
    x, _ = blobs()
    d = decompose(x, 1)
    assert d.k == 1 and d.cluster_sizes.tolist() == [len(x)] and d.balance == 1.0
    np.testing.assert_allclose(d.centroids[0], x.mean(axis=0), rtol=1e-5, atol=1e-5)


def test_k_larger_than_images_is_a_clear_error():
    x, _ = blobs(k=2, per=3)
    with pytest.raises(DecompositionError, match="at most the number of images"):
        decompose(x, 7)
    assert issubclass(DecompositionError, ValueError) and issubclass(DecompositionError, BuildError)


def test_too_few_distinct_descriptors():
    x = np.zeros((10, 4), np.float32)
    x[5:] = 1.0
    with pytest.raises(DecompositionError, match="distinct"):
        decompose(x, 3)


def test_bad_arguments():
    x, _ = blobs()
    with pytest.raises(DecompositionError, match="unknown decomposition algorithm"):
        decompose(x, 3, algorithm="dbscan")
    with pytest.raises(DecompositionError):
        decompose(x, 0)
    with pytest.raises(DecompositionError, match="NaN"):
        decompose(np.full((4, 3), np.nan, np.float32), 2)


def test_balance_definition():
    assert balance_of(np.array([10, 10, 10])) == 1.0
    assert balance_of(np.array([30, 0, 0])) == pytest.approx(1 / 3)
    assert balance_of(np.array([5, 15])) == pytest.approx(20 / (2 * 15))


def test_auto_picks_the_elbow_of_separated_blobs():
    x, _ = blobs(k=5, per=40)
    res = run_decomposition(x, "auto", algorithm="kmeans++", k_min=2, k_max=10, min_cluster_images=10)
    assert res.decomposition.k == 5, res.rule
    assert [p.k for p in res.sweep] == list(range(2, 11))
    assert "elbow" in res.rule


def test_auto_falls_back_to_flat_for_tiny_databases():
    x, _ = blobs(k=2, per=5)
    res = run_decomposition(x, "auto", min_cluster_images=20)
    assert res.decomposition.k == 1 and "flat" in res.rule
    assert auto_range(100, k_min=2, k_max=50, min_cluster_images=20) == [2, 3, 4, 5]


def test_balance_floor_moves_the_choice():
    pts = [
        SweepPoint(2, "kmeans", 100.0, 0.9, 0, 2),
        SweepPoint(3, "kmeans", 40.0, 0.8, 0, 3),
        SweepPoint(4, "kmeans", 10.0, 0.1, 0, 4),  # the elbow, but badly balanced
        SweepPoint(5, "kmeans", 9.0, 0.6, 0, 5),
        SweepPoint(6, "kmeans", 8.0, 0.5, 0, 6),
    ]
    assert choose_k(pts, balance_floor=0.0)[0] == 4
    k, rule = choose_k(pts, balance_floor=0.3)
    assert k == 3 and "floor" in rule  # 3 and 5 are both 1 away: the smaller wins
    k, _ = choose_k(pts, balance_floor=0.95)
    assert k == 2  # nothing meets the floor: most balanced


def test_l1_routing_reports_agreement_and_assigns_with_l1():
    x, _ = blobs(k=4, spread=0.3)
    res = run_decomposition(x, 4, distance="l1", seed=0)
    assert res.decomposition.distance == "l1"
    assert 0.9 <= res.route_agreement <= 1.0
    lab = assign(res.decomposition, x)
    l1 = np.abs(x[:, None] - res.decomposition.centroids[None]).sum(2).argmin(1)
    assert np.array_equal(lab, l1)


def _md(dim):
    return ModelDescriptor("vgg16", "random-init:seed=0", 64, (0, 0, 0), (1, 1, 1), "gem", dim, "fp32", "")


def test_whitening_decorrelates_and_matches_the_sdk_formula():
    rng = np.random.default_rng(0)
    raw = (rng.normal(size=(200, 32)) @ rng.normal(size=(32, 32))).astype(np.float32) + 5
    cfg = learn_global_config(raw, _md(32), "compact", whiten=True, whiten_dim=32, shrink=0.0)
    assert cfg.distance == "l2" and cfg.l2_normalize and cfg.dim == 32
    assert cfg.whitening_matrix.shape == (32, 32) and cfg.whitening_mean.shape == (32,)
    w = (raw - cfg.whitening_mean) @ cfg.whitening_matrix.T
    cov = np.cov(w.T)
    np.testing.assert_allclose(cov, np.eye(32), atol=1e-3)
    out = apply_global_config(raw, cfg)
    np.testing.assert_allclose(np.linalg.norm(out, axis=1), 1.0, rtol=1e-5)
    # rank-limited: fewer images than dimensions
    cfg2 = learn_global_config(raw[:10], _md(32), "compact", whiten=True, whiten_dim=32)
    assert cfg2.dim == 9 and cfg2.whitening_matrix.shape == (9, 32)
    # default dimension: max(32, n // 8), never more than the data or the model output
    wide = (rng.normal(size=(400, 128))).astype(np.float32)
    assert learn_global_config(wide, _md(128), "compact").dim == 50
    assert learn_global_config(wide[:100], _md(128), "compact").dim == 32
    assert learn_global_config(raw[:10], _md(32), "compact").dim == 9


def test_paper_preset_is_raw_l1():
    raw = np.abs(np.random.default_rng(0).normal(size=(20, 12))).astype(np.float32)
    cfg = learn_global_config(raw, _md(12), "paper")
    assert (cfg.preset, cfg.distance, cfg.l2_normalize, cfg.dim, cfg.whitening_matrix) == ("paper", "l1", False, 12, None)
    np.testing.assert_array_equal(apply_global_config(raw, cfg), raw)


def test_auto_with_places_chooses_k_by_reach_and_images_searched():
    x, blob = blobs(k=5, per=40)
    places = [f"p{b}" for b in blob]
    held = np.arange(0, 200, 4)
    res = run_decomposition(x, "auto", algorithm="kmeans++", k_min=2, k_max=10, min_cluster_images=10,
                            places=places, held_out=held)
    assert "fewest images searched" in res.rule
    chosen = next(p for p in res.sweep if p.k == res.decomposition.k)
    least = min(p.reach["mean_images_auto"] for p in res.sweep)
    assert chosen.reach["mean_images_auto"] <= 1.05 * least and chosen.reach["reach_auto"] >= 0.97
    # merging blobs only makes a query search more images: never chosen
    assert res.decomposition.k >= 5
    assert all(p.labels is None and "reach_at_1" in p.to_dict()["reach"] for p in res.sweep)


def test_choose_k_by_reach_prefers_fewer_visits_among_near_ties():
    from vforest.builder.routing_fit import choose_k_by_reach

    def point(k, images, visits):
        p = SweepPoint(k=k, algorithm="kmeans++", distortion=1.0, balance=0.5, seconds=0.0, n_nonempty=k)
        p.reach = {"queries": 10, "reach_at_1": 0.9, "mean_visit_auto": visits, "mean_images_auto": images}
        return p

    k, rule = choose_k_by_reach([point(8, 300.0, 1.2), point(20, 290.0, 2.5), point(30, 400.0, 1.0)])
    assert k == 8 and "k=8" in rule  # within 5 % of the fewest images, and one cluster fewer per query
    assert choose_k_by_reach([point(8, 400.0, 1.9), point(20, 290.0, 1.5)])[0] == 20
    assert choose_k_by_reach([]) is None


def test_choose_k_by_reach_leaves_out_k_that_visit_more_than_two_clusters():
    """A k whose "auto" rule visits more than 2 clusters per query on average pays a tree descent per visit that
    images searched does not count: it is chosen only when every k visits more."""
    from vforest.builder.routing_fit import MAX_MEAN_VISIT, choose_k_by_reach

    def point(k, images, visits):
        p = SweepPoint(k=k, algorithm="kmeans++", distortion=1.0, balance=0.5, seconds=0.0, n_nonempty=k)
        p.reach = {"queries": 10, "reach_at_1": 0.9, "mean_visit_auto": visits, "mean_images_auto": images}
        return p

    assert MAX_MEAN_VISIT == 2.0
    k, rule = choose_k_by_reach([point(15, 342.0, 1.4), point(21, 341.0, 2.3), point(50, 302.0, 4.4)])
    assert k == 15 and "<= 2 clusters visited" in rule
    assert choose_k_by_reach([point(21, 341.0, 2.3), point(50, 302.0, 4.4)])[0] == 50  # none visits <= 2: all compete
