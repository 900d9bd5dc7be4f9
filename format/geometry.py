"""Geometric records: per database image, its local features' quantised positions and visual words.

One implementation of the record's invariants, used by the builder (:func:`make_cluster_geometry`),
the writer (:func:`encode_words`) and the reader (:func:`decode_words`, :func:`check_geometry`).
Layout 1 (SPEC.md section 3.2):

* positions: ``uint16`` x, y in units of ``1 / units_per_pixel`` pixels of the feature image (longer
  side at most ``LocalFeatureConfig.max_side``), rounded to nearest: at most ``0.5 / units_per_pixel`` px
  off (1/16 px at the default 8 units per pixel);
* words: the leaf word of each feature in its cluster's vocabulary tree.  Inside an image the features are
  sorted by (word, y, x) and words are stored delta-coded (first value absolute), which zstd packs to
  under a byte per feature.  A coarser word (the leaf's parent node) is derived from the tree at query
  time and costs no bytes;
* images are grouped into blocks of ``block_images`` consecutive cluster-local images, each block its own
  pair of zstd sections, so verifying a few candidates decodes a few small blocks, not the whole cluster.

numpy only.
"""

from __future__ import annotations

from typing import Optional, Sequence

import numpy as np

from .model import ClusterGeometry

GEOMETRY_LAYOUT = 1
DEFAULT_BLOCK_IMAGES = 32
MAX_UNITS_PER_PIXEL = 8


def units_per_pixel_for(max_side: int) -> int:
    """The finest power-of-two units per pixel, at most 8, for which ``max_side`` px fits a uint16."""
    u = MAX_UNITS_PER_PIXEL
    while u > 1 and (int(max_side) + 1) * u > 65535:
        u //= 2
    return u


def make_cluster_geometry(
    keypoints: Sequence[Optional[np.ndarray]],
    words: Sequence[np.ndarray],
    *,
    units_per_pixel: int,
    block_images: int = DEFAULT_BLOCK_IMAGES,
) -> ClusterGeometry:
    """Quantise one cluster's images: ``keypoints[i]`` (n_i, >=2) x, y in the feature image's pixels, ``words[i]``
    (n_i,) their leaf words.  Features are sorted per image by (word, y, x)."""
    if len(keypoints) != len(words):
        raise ValueError(f"{len(keypoints)} keypoint arrays but {len(words)} word arrays")
    counts = np.zeros(len(words), np.uint32)
    pts_parts, word_parts = [], []
    hi = 65535.0 / units_per_pixel
    for i, (kp, w) in enumerate(zip(keypoints, words)):
        w = np.asarray(w, np.int64).reshape(-1)
        kp = np.zeros((0, 2), np.float32) if kp is None else np.asarray(kp, np.float32)
        if kp.shape[0] != w.shape[0]:
            raise ValueError(f"image {i}: {kp.shape[0]} keypoints but {w.shape[0]} words")
        q = np.rint(np.clip(kp[:, :2], 0.0, hi) * units_per_pixel).astype(np.uint16).reshape(-1, 2)
        order = np.lexsort((q[:, 0], q[:, 1], w))
        counts[i] = w.shape[0]
        pts_parts.append(q[order])
        word_parts.append(w[order])
    points = np.concatenate(pts_parts) if pts_parts else np.zeros((0, 2), np.uint16)
    allw = np.concatenate(word_parts) if word_parts else np.zeros(0, np.int64)
    return ClusterGeometry(units_per_pixel=int(units_per_pixel), counts=counts, points=points,
                           words=allw.astype(np.int32), block_images=int(block_images))


def image_offsets(counts: np.ndarray) -> np.ndarray:
    off = np.zeros(counts.shape[0] + 1, np.int64)
    np.cumsum(counts, out=off[1:])
    return off


def encode_words(words: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Absolute words (sorted inside each image) -> per-image delta code (first value of an image absolute)."""
    w = np.asarray(words, np.int64)
    d = np.empty_like(w)
    if w.size:
        d[0] = w[0]
        d[1:] = w[1:] - w[:-1]
        starts = image_offsets(np.asarray(counts, np.int64))[:-1]
        starts = starts[np.asarray(counts) > 0]
        d[starts] = w[starts]
    return d


def decode_words(deltas: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Inverse of :func:`encode_words` (int64; the caller bounds the result)."""
    d = np.asarray(deltas, np.int64)
    if d.size == 0:
        return np.zeros(0, np.int64)
    cs = np.cumsum(d)
    starts = image_offsets(np.asarray(counts, np.int64))[:-1]
    nz = np.asarray(counts) > 0
    starts = starts[nz]
    # subtract, for every feature, the running sum just before its image's first feature
    base = np.where(starts > 0, cs[np.maximum(starts - 1, 0)], 0)
    per = np.repeat(base, np.asarray(counts, np.int64)[nz])
    return cs - per


def check_geometry(counts: np.ndarray, points: np.ndarray, words: np.ndarray, n_words: int) -> Optional[str]:
    """None when a decoded block is consistent, else the first problem."""
    n = int(np.asarray(counts, np.int64).sum())
    if points.ndim != 2 or points.shape != (n, 2):
        return f"geometry points have shape {points.shape}, expected ({n}, 2)"
    if words.shape != (n,):
        return f"geometry words have shape {words.shape}, expected ({n},)"
    if n and (int(words.min()) < 0 or int(words.max()) >= n_words):
        return f"geometry words outside 0..{n_words - 1}"
    if n:
        off = image_offsets(np.asarray(counts, np.int64))
        d = np.diff(words)
        inside = np.ones(max(n - 1, 0), bool)
        inside[off[1:-1][(off[1:-1] > 0) & (off[1:-1] < n)] - 1] = False
        if (d[inside] < 0).any():
            return "geometry words not ascending inside an image"
    return None
