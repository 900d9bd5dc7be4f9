"""Routing: the distance between global descriptors and cluster centroids, and the "images" router, which ranks
clusters by their best database images (SPEC.md §3.5).  One implementation, used by the runtime and by the builder
(its decomposition and routing fit)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

__all__ = ["ROUTING_DISTANCES", "ImageRoute", "ImageRouter", "auto_visit_count", "kth_best", "cluster_best", "distances_to", "fuse_by_evidence", "image_similarities",
           "nearest_first", "standardised"]

ROUTING_DISTANCES = ("l1", "l2")


def distances_to(rows: np.ndarray, centres: np.ndarray, kind: str) -> np.ndarray:
    """(m, d) rows x (k, d) centres -> (m, k) float32 distances (L1, or Euclidean for "l2").

    Works in blocks of at most ~8M floats of differences, so memory stays bounded for any m.
    """
    if kind not in ROUTING_DISTANCES:
        raise ValueError(f"unknown routing distance {kind!r}; expected one of {ROUTING_DISTANCES}")
    x = np.asarray(rows, np.float32)
    c = np.asarray(centres, np.float32)
    if x.ndim != 2 or c.ndim != 2 or x.shape[1] != c.shape[1]:
        raise ValueError(f"descriptor dimension mismatch: rows {x.shape}, centres {c.shape}")
    out = np.empty((x.shape[0], c.shape[0]), np.float32)
    step = max(1, min(256, 8_000_000 // max(1, c.shape[0] * c.shape[1])))
    for s in range(0, x.shape[0], step):
        diff = x[s:s + step, None, :] - c[None]
        if kind == "l1":
            out[s:s + step] = np.abs(diff).sum(axis=2)
        else:
            out[s:s + step] = np.sqrt(np.einsum("mkd,mkd->mk", diff, diff))
    return out


def nearest_first(distances: np.ndarray) -> np.ndarray:
    """Indices ordered by ascending distance, ties to the lower index."""
    d = np.asarray(distances)
    return np.lexsort((np.arange(d.shape[0]), d)).astype(np.int64)


# ---------------------------------------------------------------------------------------- image routing
# The "images" router (format >= 1.2, SPEC.md §3.5): rank the database images by each routing signal (the CNN
# descriptor, the local aggregate), fuse the signals by their own evidence, and visit the clusters of the
# best-ranked images first.  More robust than the nearest centroid, at the cost of one matrix product per signal
# over the database images.

def image_similarities(query: np.ndarray, images: np.ndarray, kind: str, image_sq_norms: np.ndarray | None = None) -> np.ndarray:
    """(n,) float32 similarity (higher = nearer) of one query descriptor to every database image.

    "cos": dot product (rows are L2-normalised); "l2": negated squared Euclidean distance by the
    ||x||^2 - 2 x.c + ||c||^2 expansion (``image_sq_norms`` precomputed); "l1": negated L1 distance."""
    q = np.asarray(query, np.float32).reshape(-1)
    if images.shape[1] != q.shape[0]:
        raise ValueError(f"descriptor dimension mismatch: query ({q.shape[0]},), images {images.shape}")
    if kind == "cos":
        return images @ q
    if kind == "l2":
        norms = image_sq_norms if image_sq_norms is not None else np.einsum("nd,nd->n", images, images)
        return 2.0 * (images @ q) - norms - float(q @ q)
    return -distances_to(q[None], images, "l1")[0]


def standardised(similarity: np.ndarray) -> np.ndarray:
    """Robust per-query z-scores: (s - median) / (1.4826 MAD), so signals with different scales compare."""
    s = np.asarray(similarity, np.float32)
    med = np.median(s)
    mad = float(np.median(np.abs(s - med))) * 1.4826
    spread = mad if mad > 1e-12 else max(float(s.std()), 1e-12)
    return (s - med) / spread


def fuse_by_evidence(similarities: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Fuse several (n,) image similarities into one (n,) score; also returns each signal's weight.

    Each signal is standardised over this query's own scores, then weighted by its evidence: how far its best
    image stands out (its top z-score).  A signal that finds nothing distinctive (a flat score profile, as the
    CNN gives on an unfamiliar camera) is outweighed by one that does.  One signal: its z-scores."""
    zs = [standardised(s) for s in similarities]
    if len(zs) == 1:
        return zs[0], np.ones(1, np.float32)
    w = np.array([max(float(z.max()), 0.0) for z in zs], np.float32)
    if w.sum() <= 0:
        w[:] = 1.0
    w = w / w.sum()
    fused = np.zeros_like(zs[0])
    for wi, z in zip(w, zs):
        fused += wi * z
    return fused, w


def cluster_best(image_scores: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """(k,) the best image score of each cluster; images are contiguous per cluster, ``starts`` (k + 1,)
    the cluster boundaries; an empty cluster scores -inf."""
    s = np.asarray(image_scores, np.float32)
    st = np.asarray(starts, np.int64)
    k = st.shape[0] - 1
    out = np.full(k, -np.inf, np.float32)
    nonempty = st[1:] > st[:-1]
    if nonempty.any() and s.size:
        out[nonempty] = np.maximum.reduceat(s, st[:-1][nonempty])
    return out


def kth_best(image_scores: np.ndarray, k: int) -> float:
    """The ``k``-th best finite score (-inf when fewer are finite): O(n), by partition."""
    s = np.asarray(image_scores)
    s = s[np.isfinite(s)]
    if s.size == 0:
        return -np.inf
    k = min(max(1, int(k)), s.size)
    return float(np.partition(s, s.size - k)[s.size - k])


def auto_visit_count(ordered_scores: np.ndarray, kth_image_score: float, max_visit: int) -> int:
    """Clusters "auto" visiting takes: those (route order, best first) whose best image is among the best
    ``auto_images`` images, i.e. scores at least the ``auto_images``-th best image score; at least one, at most
    ``max_visit``."""
    s = np.asarray(ordered_scores, np.float64)
    if s.size == 0:
        return 0
    n = int(np.count_nonzero(s >= float(kth_image_score)))
    return max(1, min(n, int(max_visit)))


@dataclass(frozen=True)
class ImageRoute:
    """One query's route under the "images" router."""

    image_scores: np.ndarray  # (n,) float32 fused scores, -inf for images the mask leaves out
    cluster_scores: np.ndarray  # (k,) float32, each cluster's best image score
    order: np.ndarray  # (m,) int64 clusters best first, those with no allowed image dropped


class ImageRouter:
    """The "images" router over one bundle: each signal is (database rows (n, d), similarity kind), images
    contiguous per cluster at ``starts`` (k + 1,).  Rows are held as float32, converted once on the index's first
    query: n x (CNN dim + aggregate dim) x 4 bytes."""

    def __init__(self, starts: np.ndarray, signals: list[tuple[np.ndarray, str]]):
        self.starts = np.asarray(starts, np.int64)
        self._signals = []
        for rows, kind in signals:
            x = np.ascontiguousarray(np.asarray(rows, np.float32))
            sq = np.einsum("nd,nd->n", x, x) if kind == "l2" else None
            self._signals.append((x, kind, sq))

    @property
    def n_signals(self) -> int:
        return len(self._signals)

    def rows_of(self, i: int) -> list[np.ndarray]:
        """Database image ``i``'s stored row of every signal (the builder's self-test queries with them)."""
        return [rows[i] for rows, _, _ in self._signals]

    def route(self, queries: list[Optional[np.ndarray]], image_mask: Optional[np.ndarray] = None) -> ImageRoute:
        """Score the images, rank the clusters by their best allowed image (ties to the lower index)."""
        scores, _ = self.image_scores(queries)
        if image_mask is not None:
            scores = np.where(image_mask, scores, -np.inf).astype(np.float32)
        cs = cluster_best(scores, self.starts)
        order = nearest_first(-cs)
        return ImageRoute(scores, cs, order[np.isfinite(cs[order])])

    def image_scores(self, queries: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """(n,) fused image scores for one query (one vector per signal, ``None`` = signal unavailable) and the
        (n_signals,) evidence weights (0 for an unavailable signal)."""
        sims, used = [], []
        for j, ((rows, kind, sq), q) in enumerate(zip(self._signals, queries)):
            if q is not None:
                sims.append(image_similarities(q, rows, kind, sq))
                used.append(j)
        w = np.zeros(len(self._signals), np.float32)
        if not sims:
            return np.zeros(self._signals[0][0].shape[0], np.float32), w
        fused, wu = fuse_by_evidence(sims)
        w[used] = wu
        return fused, w

    def cluster_scores(self, image_scores: np.ndarray, image_mask: np.ndarray | None = None) -> np.ndarray:
        """(k,) each cluster's best image score, over the images ``image_mask`` allows (-inf: none)."""
        s = image_scores if image_mask is None else np.where(image_mask, image_scores, -np.inf).astype(np.float32)
        return cluster_best(s, self.starts)
