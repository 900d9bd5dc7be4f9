"""Making scores from different clusters comparable, and merging them.

Every cluster of a vforest has its own vocabulary tree and idf, so a raw BoW score of
0.08 in one cluster and 0.08 in another do not mean the same thing: small or very
homogeneous clusters give systematically higher scores to *every* image.  Merging raw
scores therefore gets worse as more clusters are visited.  This module provides

* :func:`calibrate_cluster` -- build-time estimate of the score distribution of
  non-matching (image, image) pairs inside a cluster (stored as ``score_mean``/``score_std``).
* :func:`normalize_scores` -- per-cluster normalisation of one query's raw scores.
* :func:`merge_candidates` -- merge the per-cluster candidate lists of one query into one
  ranked list (what ``vforest.sdk.Index`` calls).

numpy only.
"""

from __future__ import annotations

from typing import Any, Mapping, Optional, Sequence

import numpy as np

from vforest.format.model import ClusterIndex
from vforest.sdk.vocabulary import VocabularyError, score_cluster

__all__ = [
    "MERGE_MODES",
    "DEFAULT_MERGE_MODE",
    "DEFAULT_GLOBAL_WEIGHT",
    "calibrate_cluster",
    "cluster_bow_vectors",
    "normalize_scores",
    "merge_candidates",
]

MERGE_MODES = ("raw", "calibrated", "query_z", "global", "hybrid", "hybrid_raw", "hybrid_cal", "rrf")
DEFAULT_MERGE_MODE = "hybrid"
DEFAULT_GLOBAL_WEIGHT = 0.75


def cluster_bow_vectors(cluster: ClusterIndex) -> list[tuple[np.ndarray, np.ndarray]]:
    """Recover every image's (word_ids, weights) tf-idf vector from the inverted file."""
    inv = cluster.inverted
    offsets = np.asarray(inv.offsets, np.int64)
    imgs = np.asarray(inv.images, np.int64)
    wts = np.asarray(inv.weights, np.float32)
    words = np.repeat(np.arange(offsets.shape[0] - 1, dtype=np.int64), np.diff(offsets))
    order = np.argsort(imgs, kind="stable")  # stable: words stay sorted inside an image
    bounds = np.searchsorted(imgs[order], np.arange(int(cluster.image_count) + 1))
    w_sorted, v_sorted = words[order].astype(np.int32), wts[order]
    return [(w_sorted[bounds[i]:bounds[i + 1]], v_sorted[bounds[i]:bounds[i + 1]]) for i in range(int(cluster.image_count))]


def calibrate_cluster(
    cluster: ClusterIndex,
    *,
    metric: str = "l1",
    max_queries: int = 200,
    exclude_top: int = 3,
    seed: int = 0,
    null_queries: Optional[Sequence[np.ndarray]] = None,
) -> tuple[float, float]:
    """(score_mean, score_std) of non-matching pair scores inside a cluster.

    With ``null_queries`` (local descriptor arrays (n_i, dim) of images from *other*
    clusters), the distribution is that of those queries' scores over all images of this
    cluster (0 for images sharing no word): the "query routed to the wrong cluster" null.
    Otherwise (below) it is estimated from the cluster's own images.

    Up to ``max_queries`` database images of the cluster (a seeded sample) are used as
    queries against the cluster.  For each, the scores of all *other* images (0 for
    images sharing no word) are pooled, after dropping that query's ``exclude_top``
    best-scoring other images (likely the same place: neighbouring frames), which
    approximates the distribution of non-matching scores.  ``score_std`` is floored at
    1e-6.  A cluster with a single image gives (0.0, 1.0).
    """
    n = int(cluster.image_count)
    if null_queries is not None:
        from vforest.sdk.vocabulary import bow_vector, quantize

        total = total_sq = 0.0
        count = 0
        for d in null_queries:
            d = np.asarray(d)  # float rows, or packed uint8 bits for a binary tree: quantize checks
            dense = np.zeros(n, np.float64)
            if d.shape[0]:
                wid, wts = bow_vector(quantize(cluster.tree, d), cluster.idf)
                local, sc = score_cluster(cluster, wid, wts, metric=metric)
                dense[local] = sc
            total += float(dense.sum())
            total_sq += float(np.square(dense).sum())
            count += n
        if count == 0:
            return 0.0, 1.0
        mean = total / count
        return float(mean), max(float(np.sqrt(max(total_sq / count - mean * mean, 0.0))), 1e-6)
    if n < 2:
        return 0.0, 1.0
    bows = cluster_bow_vectors(cluster)
    rng = np.random.default_rng(seed)
    qs = np.arange(n) if n <= max_queries else np.sort(rng.choice(n, size=max_queries, replace=False))
    total = 0.0
    total_sq = 0.0
    count = 0
    for q in qs:
        wid, wts = bows[q]
        dense = np.zeros(n, np.float64)
        if wid.size:
            local, sc = score_cluster(cluster, wid, wts, metric=metric)
            dense[local] = sc
        others = np.delete(dense, q)
        drop = min(exclude_top, max(others.size - 1, 0))
        if drop:
            others = np.sort(others)[: others.size - drop]
        total += float(others.sum())
        total_sq += float(np.square(others).sum())
        count += others.size
    if count == 0:
        return 0.0, 1.0
    mean = total / count
    std = float(np.sqrt(max(total_sq / count - mean * mean, 0.0)))
    return float(mean), max(std, 1e-6)


def _info(clusters_info: Any, cid: int, name: str, default=None):
    item = clusters_info[cid]
    if isinstance(item, Mapping):
        value = item.get(name, default)
    else:
        value = getattr(item, name, default)
    if value is None:
        raise VocabularyError(f"clusters_info[{cid}] lacks {name!r}")
    return value


def normalize_scores(scores: np.ndarray, *, mode: str, image_count: int, score_mean: float = 0.0, score_std: float = 1.0) -> np.ndarray:
    """Per-cluster normalisation of one query's raw scores (float64).

    * "raw": unchanged.
    * "calibrated": ``(s - score_mean) / score_std`` with the build-time calibration.
    * "query_z" (and the BoW part of "hybrid"): z-score against *this query's* score
      distribution over all ``image_count`` images of the cluster (images not in
      ``scores`` count as 0), i.e. how exceptional an image is within its cluster.
    """
    s = np.asarray(scores, np.float64)
    if mode == "raw" or mode == "global":
        return s
    if mode == "calibrated":
        return (s - float(score_mean)) / max(float(score_std), 1e-12)
    if mode in ("query_z", "hybrid"):
        n = max(int(image_count), 1)
        mean = s.sum() / n
        var = max(np.square(s).sum() / n - mean * mean, 0.0)
        std = np.sqrt(var)
        if std <= 1e-12:
            return np.zeros_like(s)
        return (s - mean) / std
    raise VocabularyError(f"unknown merge mode {mode!r}; expected one of {MERGE_MODES}")


def _z(x: np.ndarray) -> np.ndarray:
    sd = float(x.std()) if x.size else 0.0
    return (x - x.mean()) / sd if sd > 1e-12 else np.zeros_like(x)


def _ranks(x: np.ndarray) -> np.ndarray:
    """1-based rank of each entry by descending value (ties: lower position first)."""
    order = np.argsort(-x, kind="stable")
    r = np.empty(x.size, np.float64)
    r[order] = np.arange(1, x.size + 1)
    return r


RRF_K = 60.0


def merge_candidates(
    per_cluster: Sequence[tuple[int, np.ndarray, np.ndarray]],
    *,
    clusters_info: Any,
    query_global_desc: Optional[np.ndarray] = None,
    image_descriptors: Optional[np.ndarray] = None,
    mode: str = DEFAULT_MERGE_MODE,
    global_weight: float = DEFAULT_GLOBAL_WEIGHT,
    top_k: Optional[int] = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Merge one query's candidates from several clusters into one ranked list.

    Parameters
    ----------
    per_cluster : list of ``(cluster_id, global_image_idx, raw_scores)``
        One entry per visited cluster: the output of
        :func:`vforest.sdk.vocabulary.score_cluster` with local indices turned global
        (``image_start + local``).  Empty arrays are fine.  Each image must come from
        exactly one cluster (true for a vforest).
    clusters_info : indexable by cluster_id
        ``Bundle.cluster_info(i)`` results, ``ClusterIndex`` objects or dicts; fields read:
        ``image_count`` (mode "query_z", "hybrid") and ``score_mean``, ``score_std``
        (modes "calibrated", "hybrid_cal").  A list over all clusters or a dict
        ``{cluster_id: info}`` both work.
    query_global_desc : (dim,) float, optional
        The query's final global descriptor.  Needed by the modes that use global
        similarity ("global", "hybrid*", "rrf").
    image_descriptors : (n_images, dim) array, optional
        ``Bundle.image_descriptors`` (bundle order; float16 fine).  Only candidate rows
        are read.  Needed with ``query_global_desc``.
    mode : str
        Per-cluster BoW normalisations:

        * "raw" -- raw scores.  Fine for one cluster; gets worse as more are visited.
        * "calibrated" -- build-time ``(s - score_mean) / score_std``.
        * "query_z" -- z-score over this query's scores on all images of the cluster.

        Re-scoring in a common space (the global descriptor is the one space shared by
        all clusters); ``z()`` is a z-score over the union of candidates of this call:

        * "global" -- candidates re-ranked by global cosine similarity alone.
        * "hybrid" (default, best measured on ie_tower) --
          ``z(query_z(bow)) + global_weight * z(cos)``: each cluster's BoW scores are
          z-scored over that cluster (so a cluster where every image scores high, e.g. few
          distinct words, cannot flood the list), then BoW and global appearance are put
          on one scale over the union of candidates.  The only family of modes whose
          accuracy holds as l grows.  ie_tower, k=25, 10k words/tree, R@1 at
          l=1/3/5/10/25: w=0.75 59.7/66.9/68.7/70.8/70.8, w=0.5 59.1/67.1/69.4/71.6/72.0,
          raw 55.4/62.7/62.9/64.7/6.9, flat 10k words + hybrid 70.4.  k=10: w=0.75
          65.3/68.5/68.1/67.9 (l=1/3/5/10), w=0.5 64.5/66.7/65.5/64.3.
        * "hybrid_raw" -- ``z(raw bow) + global_weight * z(cos)``; as good as "hybrid" up
          to l=10 but collapses when a degenerate cluster is visited.
        * "hybrid_cal" -- ``z(calibrated bow) + global_weight * z(cos)``.
        * "rrf" -- reciprocal-rank fusion ``1/(60 + rank_bow) + 1/(60 + rank_cos)``, ranks
          over the union (raw BoW scores).

        A global-similarity mode asked for without descriptors falls back to the same
        BoW normalisation without the global term ("hybrid" -> "query_z",
        "hybrid_raw"/"rrf" -> "raw", "hybrid_cal" -> "calibrated", "global" -> "raw").
    global_weight : float
        Weight of the global term in the "hybrid*" modes.  Default 0.75: within ~1 point
        of the best weight at k=25 and k=10 and the most stable in l (0.25..2 measured).
    top_k : int, optional
        Keep only the best ``top_k`` (all when None).

    Returns
    -------
    (global_image_idx int64, merged_scores float32), sorted by descending score, ties by
    ascending image index.  Scores are only comparable within one call.
    """
    if mode not in MERGE_MODES:
        raise VocabularyError(f"unknown merge mode {mode!r}; expected one of {MERGE_MODES}")
    bow_mode = {"raw": "raw", "calibrated": "calibrated", "query_z": "query_z", "global": "raw",
                "hybrid": "query_z", "hybrid_raw": "raw", "hybrid_cal": "calibrated", "rrf": "raw"}[mode]
    use_global = mode in ("global", "hybrid", "hybrid_raw", "hybrid_cal", "rrf")
    if use_global and (query_global_desc is None or image_descriptors is None):
        use_global = False
    idx_parts, score_parts = [], []
    for cid, gidx, scores in per_cluster:
        gidx = np.asarray(gidx, np.int64)
        scores = np.asarray(scores)
        if gidx.shape != scores.shape or gidx.ndim != 1:
            raise VocabularyError(f"cluster {cid}: image indices and scores must be 1-D of equal length")
        if gidx.size == 0:
            continue
        cid = int(cid)
        if bow_mode == "calibrated":
            s = normalize_scores(scores, mode="calibrated", image_count=0,
                                 score_mean=float(_info(clusters_info, cid, "score_mean")),
                                 score_std=float(_info(clusters_info, cid, "score_std")))
        elif bow_mode == "query_z":
            s = normalize_scores(scores, mode="query_z", image_count=int(_info(clusters_info, cid, "image_count")))
        else:
            s = np.asarray(scores, np.float64)
        idx_parts.append(gidx)
        score_parts.append(s)
    if not idx_parts:
        return np.zeros(0, np.int64), np.zeros(0, np.float32)
    idx = np.concatenate(idx_parts)
    merged = np.concatenate(score_parts)
    if use_global:
        q = np.asarray(query_global_desc, np.float32).ravel()
        db = np.asarray(image_descriptors)
        if db.ndim != 2 or db.shape[1] != q.shape[0]:
            raise VocabularyError(f"global descriptor dimension mismatch: query {q.shape[0]}, database {db.shape}")
        if idx.max() >= db.shape[0]:
            raise VocabularyError("candidate image index beyond image_descriptors")
        cand = db[idx].astype(np.float32)
        qn = float(np.linalg.norm(q)) or 1.0
        cn = np.linalg.norm(cand, axis=1)
        cn[cn == 0] = 1.0
        sim = ((cand @ q) / (cn * qn)).astype(np.float64)
        if mode == "global":
            merged = sim
        elif mode == "rrf":
            merged = 1.0 / (RRF_K + _ranks(merged)) + 1.0 / (RRF_K + _ranks(sim))
        else:
            merged = _z(merged) + float(global_weight) * _z(sim)
    order = np.lexsort((idx, -merged))
    if top_k is not None:
        order = order[: max(int(top_k), 0)]
    return idx[order], merged[order].astype(np.float32)
