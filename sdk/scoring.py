"""Merging the BoW candidates of several clusters into one ranking (the ``hybrid`` merge).

Every cluster of a vforest has its own vocabulary tree and idf, so raw BoW scores from two
clusters are not on one scale.  The merge z-scores each visited cluster's scores over that
cluster's images (an image that is exceptional within its cluster stands out, whatever the
cluster's score level), then adds ``global_weight`` times the z-score of the candidates'
global-descriptor cosine to the query: the one space every cluster shares.
``global_weight = 0`` ranks by BoW alone.  Measured in ``benchmarks/results/method_merge.md``.

numpy only.
"""

from __future__ import annotations

from typing import Optional, Sequence

import numpy as np

from vforest.sdk.query import ClusterHits
from vforest.sdk.vocabulary import VocabularyError

__all__ = ["DEFAULT_GLOBAL_WEIGHT", "cluster_z_scores", "global_similarity", "hybrid_merge"]

DEFAULT_GLOBAL_WEIGHT = 0.75


def cluster_z_scores(scores: np.ndarray, image_count: int) -> np.ndarray:
    """One cluster's raw scores as z-scores over all ``image_count`` images (absent images score 0)."""
    s = np.asarray(scores, np.float64)
    n = max(int(image_count), 1)
    mean = s.sum() / n
    std = np.sqrt(max(np.square(s).sum() / n - mean * mean, 0.0))
    if std <= 1e-12:
        return np.zeros_like(s)
    return (s - mean) / std


def global_similarity(query: np.ndarray, image_descriptors: np.ndarray, idx: np.ndarray,
                      image_norms: Optional[np.ndarray] = None) -> np.ndarray:
    """(m,) float64 cosine similarity of the query's global descriptor to database images ``idx``.

    ``image_descriptors``: the (n_images, dim) table, any float dtype (only ``idx``'s rows are read);
    ``image_norms``: its (n_images,) row norms when precomputed (float32 rows and norms skip the per-query
    float16 conversion, the merge's largest cost on a flat bundle)."""
    q = np.asarray(query, np.float32).ravel()
    idx = np.asarray(idx, np.int64)
    if image_descriptors.ndim != 2 or image_descriptors.shape[1] != q.shape[0]:
        raise VocabularyError(f"global descriptor dimension mismatch: query {q.shape[0]}, "
                              f"database {image_descriptors.shape}")
    if idx.size == 0:
        return np.zeros(0, np.float64)
    cand = np.asarray(image_descriptors[idx], np.float32)
    qn = float(np.linalg.norm(q)) or 1.0
    cn = np.linalg.norm(cand, axis=1) if image_norms is None else np.asarray(image_norms, np.float32)[idx]
    cn = np.where(cn == 0, np.float32(1.0), cn)
    # einsum's own loop sums each row in one fixed order; BLAS's matrix-vector product can differ by an ulp with the
    # number of rows, and so reorder near-tied candidates when top_k changes how many are fused
    return (np.einsum("ij,j->i", cand, q) / (cn * qn)).astype(np.float64)


def _z(x: np.ndarray) -> np.ndarray:
    sd = float(x.std()) if x.size else 0.0
    return (x - x.mean()) / sd if sd > 1e-12 else np.zeros_like(x)


def hybrid_merge(
    visited: Sequence[ClusterHits],
    query_global: np.ndarray,
    image_descriptors: np.ndarray,
    global_weight: float = DEFAULT_GLOBAL_WEIGHT,
    image_norms: Optional[np.ndarray] = None,
) -> tuple[np.ndarray, np.ndarray]:
    """(image indices int64, merged scores float64), best first, ties by lower image index.

    ``image_descriptors`` is the bundle's (n_images, dim) table (float16 is fine; ``image_norms``: see
    :func:`global_similarity`); only the candidates' rows are read.  An image indexed in several visited clusters (a guest, format 1.5) appears
    once: scored by its own cluster when that was visited, else by the first visited cluster hosting it (taking
    the best of several scores would favour guests).
    """
    parts = [(h, cluster_z_scores(h.scores, h.image_count)) for h in visited if h.image_indices.size]
    if not parts:
        return np.zeros(0, np.int64), np.zeros(0, np.float64)
    idx = np.concatenate([h.image_indices for h, _ in parts]).astype(np.int64)
    merged = np.concatenate([z for _, z in parts])
    if len(parts) > 1 and any(h.member_hits is not None for h, _ in parts):
        guest = np.concatenate([np.arange(h.image_indices.size) >= (h.image_indices.size if h.member_hits is None else h.member_hits)
                                for h, _ in parts])
        visit = np.concatenate([np.full(h.image_indices.size, j) for j, (h, _) in enumerate(parts)])
        order = np.lexsort((visit, guest, idx))
        _, first = np.unique(idx[order], return_index=True)
        keep = np.sort(order[first])
        idx, merged = idx[keep], merged[keep]
    if global_weight:
        sim = global_similarity(query_global, image_descriptors, idx, image_norms)
        merged = _z(merged) + float(global_weight) * _z(sim)
    merged = merged.astype(np.float32).astype(np.float64)  # float32 scores: near-ties fall to the lower index
    order = np.lexsort((idx, -merged))
    return idx[order], merged[order]
