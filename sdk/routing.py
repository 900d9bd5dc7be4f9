"""The routing distance between global descriptors and cluster centroids: one implementation,
used by the runtime's router and by the builder's decomposition."""

from __future__ import annotations

import numpy as np

__all__ = ["ROUTING_DISTANCES", "distances_to", "nearest_first"]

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
