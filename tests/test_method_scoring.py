"""Method: the hybrid merge of candidates from several clusters."""

from __future__ import annotations

import numpy as np
import pytest

from vforest.sdk.query import ClusterHits
from vforest.sdk.scoring import DEFAULT_GLOBAL_WEIGHT, cluster_z_scores, global_similarity, hybrid_merge
from vforest.sdk.vocabulary import VocabularyError


def _hits(cluster: int, idx, scores) -> ClusterHits:
    idx = np.asarray(idx, np.int64)
    return ClusterHits(cluster=cluster, image_indices=idx, scores=np.asarray(scores, np.float64),
                       image_count=len(idx), query_words=np.zeros(0, np.int32), postings=len(idx))


def two_scale_case():
    """Cluster 0: everything scores high (homogeneous cluster); cluster 1: low scores,
    but its image 103 stands out from its cluster far more than cluster 0's best does."""
    rng = np.random.default_rng(0)
    s0 = 0.30 + 0.01 * rng.standard_normal(50)  # 50 images, all ~0.30, best ~0.33
    s0[7] = 0.33
    s1 = 0.02 + 0.005 * rng.standard_normal(50)  # 50 images, all ~0.02, one at 0.20
    s1[3] = 0.20
    return [_hits(0, np.arange(50), s0), _hits(1, np.arange(100, 150), s1)]


def test_per_cluster_z_scores_put_clusters_on_one_scale():
    visited = two_scale_case()
    assert int(np.argmax(np.concatenate([h.scores for h in visited]))) == 7  # raw: cluster 0's level wins
    idx, sc = hybrid_merge(visited, np.zeros(8, np.float32), np.zeros((150, 8), np.float16), global_weight=0.0)
    assert idx[0] == 103
    assert np.all(np.diff(sc) <= 0)
    assert sorted(idx.tolist()) == sorted(list(range(50)) + list(range(100, 150)))


def test_global_term_decides_when_weighted_heavily():
    visited = two_scale_case()
    rng = np.random.default_rng(1)
    db = rng.standard_normal((150, 8)).astype(np.float32)
    q = db[7] / np.linalg.norm(db[7])
    assert hybrid_merge(visited, q, db, global_weight=0.0)[0][0] == 103
    assert hybrid_merge(visited, q, db, global_weight=100.0)[0][0] == 7
    idx, sc = hybrid_merge(visited, q, db, DEFAULT_GLOBAL_WEIGHT)
    assert sorted(idx.tolist()) == sorted(list(range(50)) + list(range(100, 150)))
    assert np.all(np.diff(sc) <= 0)


def test_z_scores_count_absent_images_as_zero():
    z = cluster_z_scores(np.array([1.0]), image_count=4)  # scores 1, 0, 0, 0
    assert z[0] == pytest.approx((1 - 0.25) / np.sqrt(0.25 - 0.0625))
    assert cluster_z_scores(np.array([0.5, 0.5]), image_count=2).tolist() == [0.0, 0.0]


def test_empty_and_mismatched_inputs():
    idx, sc = hybrid_merge([], np.zeros(4, np.float32), np.zeros((3, 4), np.float32))
    assert idx.size == 0 and sc.size == 0
    idx, _ = hybrid_merge([_hits(0, [], [])], np.zeros(4, np.float32), np.zeros((3, 4), np.float32))
    assert idx.size == 0
    with pytest.raises(VocabularyError, match="dimension"):
        hybrid_merge([_hits(0, [0, 1], [0.1, 0.2])], np.zeros(5, np.float32), np.zeros((3, 4), np.float32))


def test_ties_fall_to_the_lower_image_index():
    idx, _ = hybrid_merge([_hits(0, [5, 2, 9], [0.3, 0.3, 0.1])], np.ones(2, np.float32), np.ones((10, 2), np.float32))
    assert idx.tolist()[:2] == [2, 5]


def test_float32_rows_with_precomputed_norms_merge_exactly_as_the_float16_table():
    visited = two_scale_case()
    rng = np.random.default_rng(2)
    table = rng.standard_normal((150, 8)).astype(np.float16)
    table[103] = 0  # a zero row: cosine 0 either way, no division by zero
    rows = table.astype(np.float32)
    q = rng.standard_normal(8).astype(np.float32)
    slow = hybrid_merge(visited, q, table, DEFAULT_GLOBAL_WEIGHT)
    fast = hybrid_merge(visited, q, rows, DEFAULT_GLOBAL_WEIGHT, np.linalg.norm(rows, axis=1))
    assert np.array_equal(slow[0], fast[0]) and np.array_equal(slow[1], fast[1])
    idx = np.array([103, 7, 120])
    assert np.array_equal(global_similarity(q, table, idx), global_similarity(q, rows, idx, np.linalg.norm(rows, axis=1)))
    assert global_similarity(q, rows, idx)[0] == 0.0
