"""Training the local aggregate (VLAD) at build time: codebook, PCA-whitening, the gallery's descriptors.

The vectors themselves come from :mod:`vforest.sdk.aggregate` (``raw_vlad`` and ``project``), the code the
runtime runs on a query, so a gallery image described here and the same image described by the SDK agree.

* codebook: k-means (scikit-learn ``MiniBatchKMeans``, k-means++, one init, seeded) on a seeded sample of
  at most ``max_train_descriptors`` rows drawn from every image; ``bits-u8`` rows are unpacked to 0/1 first,
  so the codebook lives in bit space.  Mini-batch rather than full ``KMeans``: at the default sample size it
  is faster for a similar distortion (measured in the report of issue 12).
* projection: the raw VLAD vectors of the gallery are PCA-whitened with :func:`globaldesc.pca_whitening`,
  the recipe the CNN descriptor uses: ``projection @ (v - mean)`` is the whitened vector, of dimension
  ``min(dim, rank)`` (so at most the gallery's size minus one).  Each eigenvalue is shrunk by ``shrink``
  times the mean of the kept ones; the default is much larger than the CNN's, a gentle whitening close to
  plain PCA.  Fitted on a small gallery, full whitening maps it to a near-regular simplex and loses the
  neighbours; a shrink near plain PCA keeps them (benchmarks/aggregate_knn.py, and the sweep in the
  report of issue 12: vprbench_corridor and ukbench_subset, RootSIFT and ORB).
* galleries too small to whiten (fewer than ``MIN_IMAGES_FOR_PCA`` images, or no variance): no PCA; the
  projection is a seeded random orthonormal one to ``min(dim, n_words * input_dim)`` dimensions with a zero
  mean, which keeps cosines approximately (an identity would store n_words * input_dim squared floats).
"""

from __future__ import annotations

from typing import Optional, Sequence

import numpy as np

from vforest.format.model import LocalAggregate
from vforest.sdk.aggregate import AggregateError, as_rows, input_dim_of, project, raw_vlad

from .errors import BuildError
from .globaldesc import pca_whitening

MIN_IMAGES_FOR_PCA = 3
MINIBATCH = 4096  # rows per k-means mini-batch
DEFAULT_SHRINK = 10.0  # eigenvalue shrinkage, in units of the mean kept eigenvalue (module docstring)


def _checked_rows(descriptors: Sequence[np.ndarray], layout: str) -> tuple[list[np.ndarray], int]:
    """The images' descriptor arrays checked against one width; returns them and the codebook's width."""
    widths = {int(d.shape[1]) for d in descriptors if isinstance(d, np.ndarray) and d.ndim == 2 and d.shape[0] > 0}
    if len(widths) > 1:
        raise BuildError(f"local descriptors of different widths {sorted(widths)}; one layout per build")
    default = 32 if layout == "bits-u8" else 128
    try:
        input_dim = input_dim_of(layout, widths.pop() if widths else default)
        for d in descriptors:
            if isinstance(d, np.ndarray) and d.ndim == 2 and d.shape[0] == 0:
                continue
            as_rows(d, layout, input_dim)
    except AggregateError as exc:
        raise BuildError(f"local aggregate: {exc}") from None
    return list(descriptors), input_dim


def _sample(descriptors: list[np.ndarray], layout: str, input_dim: int, cap: int, rng) -> np.ndarray:
    """A seeded sample of at most ``cap`` rows from all images, as float32 rows of the codebook's width."""
    counts = np.array([d.shape[0] for d in descriptors], np.int64)
    total = int(counts.sum())
    if total <= cap:
        pick = np.arange(total)
    else:
        pick = np.sort(rng.choice(total, size=cap, replace=False))
    starts = np.concatenate([[0], np.cumsum(counts)])
    parts = []
    for i in np.flatnonzero(counts):
        lo, hi = np.searchsorted(pick, [starts[i], starts[i + 1]])
        if hi > lo:
            parts.append(as_rows(descriptors[i][pick[lo:hi] - starts[i]], layout, input_dim))
    return np.concatenate(parts) if parts else np.zeros((0, input_dim), np.float32)


def _codebook(sample: np.ndarray, n_words: int, seed: int) -> np.ndarray:
    from sklearn.cluster import MiniBatchKMeans

    km = MiniBatchKMeans(n_clusters=n_words, init="k-means++", n_init=1, batch_size=MINIBATCH, random_state=seed)
    km.fit(sample)
    return np.ascontiguousarray(km.cluster_centers_, np.float32)


def _random_projection(full: int, dim: int, seed: int) -> np.ndarray:
    """(dim, full) float32 with orthonormal rows, seeded."""
    g = np.random.default_rng(seed).standard_normal((full, dim))
    q, r = np.linalg.qr(g)
    q *= np.sign(np.diag(r))[None, :]  # a unique factorisation: deterministic signs
    return np.ascontiguousarray(q.T, np.float32)


def train_local_aggregate(
    descriptors: list[np.ndarray],
    layout: str,
    *,
    n_words: int = 64,
    dim: int = 128,
    seed: int,
    max_train_descriptors: int = 100_000,
    shrink: float = DEFAULT_SHRINK,
    notes: Optional[list] = None,
) -> LocalAggregate:
    """The fitted :class:`LocalAggregate` of a gallery (one descriptor array per image, bundle order)."""
    if n_words < 1 or dim < 1 or max_train_descriptors < 1:
        raise BuildError(f"local aggregate: n_words, dim and max_train_descriptors must be >= 1, "
                         f"got {n_words}, {dim}, {max_train_descriptors}")
    if not descriptors:
        raise BuildError("local aggregate: no images")
    descriptors, input_dim = _checked_rows(descriptors, layout)
    rng = np.random.default_rng(seed)
    sample = _sample(descriptors, layout, input_dim, int(max_train_descriptors), rng)
    distinct = len(np.unique(sample, axis=0)) if sample.shape[0] <= 4 * n_words else sample.shape[0]
    if distinct == 0:
        raise BuildError("local aggregate: no image has local descriptors to learn a codebook from")
    k = min(int(n_words), distinct)
    if k < n_words and notes is not None:
        notes.append(f"local aggregate: {k} words (only {distinct} distinct training descriptors)")
    codebook = _codebook(sample, k, seed)
    raw = np.stack([raw_vlad(codebook, d, layout) for d in descriptors])
    full = raw.shape[1]
    w = np.zeros((0, full), np.float32)
    if len(descriptors) >= MIN_IMAGES_FOR_PCA:
        mean, w, _ = pca_whitening(raw, min(int(dim), len(descriptors) - 1, full), shrink)
    if w.shape[0] == 0:
        if notes is not None:
            notes.append(f"local aggregate: no PCA ({len(descriptors)} images); random orthonormal projection")
        mean, w = np.zeros(full, np.float32), _random_projection(full, min(int(dim), full), seed)
    agg = LocalAggregate(kind="vlad", codebook=codebook, projection_mean=mean, projection=w,
                         image_descriptors=np.zeros((0, w.shape[0]), np.float16))
    agg.image_descriptors = np.stack([project(agg, v) for v in raw]).astype(np.float16)
    return agg
