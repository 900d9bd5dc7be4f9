"""The local-feature aggregate (VLAD): a second global descriptor made from an image's own local features.

One implementation for the builder (which fits the codebook and projection) and the runtime (which
describes a query).  Steps, in order: rows to float32 (``bits-u8`` rows unpacked to 0/1 bits); the nearest
codeword by squared L2 (ties to the lower index); per word the sum of residuals ``x - c``; per-word L2
intra-normalisation (empty words stay zero); signed square root; flatten word-major (:func:`raw_vlad`);
subtract ``projection_mean``; ``projection @ v``; L2-normalise (:func:`aggregate`).  No descriptors give
the zero vector.  Numpy only.
"""

from __future__ import annotations

import numpy as np

from vforest.format.model import LocalAggregate

LAYOUTS = ("float32", "bits-u8")


class AggregateError(ValueError):
    """Descriptors or an aggregate model the local aggregate cannot use (wrong layout, dtype or width)."""


def input_dim_of(layout: str, descriptor_dim: int) -> int:
    """Width of the codebook's rows for descriptors of ``descriptor_dim`` columns in ``layout``."""
    if layout == "float32":
        return int(descriptor_dim)
    if layout == "bits-u8":
        return 8 * int(descriptor_dim)
    raise AggregateError(f"unknown descriptor layout {layout!r} (known: {', '.join(LAYOUTS)})")


def as_rows(descriptors: np.ndarray, layout: str, input_dim: int) -> np.ndarray:
    """Checked descriptor rows as float32 (n, input_dim); bit rows unpacked to 0/1."""
    d = descriptors
    if not isinstance(d, np.ndarray) or d.ndim != 2:
        shape = getattr(d, "shape", None)
        raise AggregateError(f"descriptors must be a 2-D numpy array, got {type(d).__name__} of shape {shape}")
    if layout == "bits-u8":
        if d.dtype != np.uint8:
            raise AggregateError(f"'bits-u8' descriptors must be uint8, got {d.dtype}")
        if 8 * d.shape[1] != input_dim:
            raise AggregateError(f"'bits-u8' descriptors have {d.shape[1]} bytes per row; the codebook needs {input_dim // 8}")
        return np.unpackbits(d, axis=1).astype(np.float32)
    if layout == "float32":
        if d.dtype != np.float32:
            raise AggregateError(f"'float32' descriptors must be float32, got {d.dtype}")
        if d.shape[1] != input_dim:
            raise AggregateError(f"descriptors have {d.shape[1]} columns; the codebook needs {input_dim}")
        if not np.isfinite(d).all():
            raise AggregateError("descriptors contain NaN or inf")
        return d
    raise AggregateError(f"unknown descriptor layout {layout!r} (known: {', '.join(LAYOUTS)})")


def _check_codebook(codebook: np.ndarray) -> np.ndarray:
    c = np.asarray(codebook)
    if c.ndim != 2 or c.shape[0] < 1 or c.shape[1] < 1 or c.dtype != np.float32:
        raise AggregateError(f"codebook must be a non-empty (n_words, input_dim) float32 array, got {c.dtype} {c.shape}")
    return c


def assign(rows: np.ndarray, codebook: np.ndarray) -> np.ndarray:
    """(n,) int64: the nearest codeword of every row by squared L2 (ties to the lower index)."""
    c2 = np.einsum("ij,ij->i", codebook, codebook)
    # ||x||^2 is the same for every word of a row, so it does not change the argmin
    d = c2[None, :] - 2.0 * (rows @ codebook.T)
    return d.argmin(axis=1)


def raw_vlad(codebook: np.ndarray, descriptors: np.ndarray, layout: str) -> np.ndarray:
    """(n_words * input_dim,) float32: the intra-normalised, signed-square-rooted VLAD vector, word-major."""
    c = _check_codebook(codebook)
    k, dim = c.shape
    x = as_rows(descriptors, layout, dim)
    if x.shape[0] == 0:
        return np.zeros(k * dim, np.float32)
    words = assign(x, c)
    counts = np.bincount(words, minlength=k).astype(np.float32)
    onehot = np.zeros((k, x.shape[0]), np.float32)
    onehot[words, np.arange(x.shape[0])] = 1.0
    v = onehot @ x - counts[:, None] * c  # per word: sum of (x - c)
    norms = np.sqrt(np.einsum("ij,ij->i", v, v))
    v /= np.where(norms > 0, norms, 1.0)[:, None]  # empty (or zero-residual) words stay zero
    v = np.sign(v) * np.sqrt(np.abs(v))
    return np.ascontiguousarray(v.reshape(-1), np.float32)


def check_aggregate(agg: LocalAggregate) -> None:
    """Raise :class:`AggregateError` when the model's arrays do not fit together."""
    if agg.kind != "vlad":
        raise AggregateError(f"unsupported local aggregate kind {agg.kind!r} (known: vlad)")
    c = _check_codebook(agg.codebook)
    full = c.shape[0] * c.shape[1]
    p, m = np.asarray(agg.projection), np.asarray(agg.projection_mean)
    if p.dtype != np.float32 or p.ndim != 2 or p.shape[1] != full or p.shape[0] < 1:
        raise AggregateError(f"projection must be (dim, {full}) float32, got {p.dtype} {p.shape}")
    if m.dtype != np.float32 or m.shape != (full,):
        raise AggregateError(f"projection_mean must be ({full},) float32, got {m.dtype} {m.shape}")


def project(agg: LocalAggregate, vlad: np.ndarray) -> np.ndarray:
    """(dim,) float32 L2-normalised: ``projection @ (vlad - projection_mean)``; zero stays zero."""
    if not vlad.any():
        return np.zeros(agg.dim, np.float32)
    y = agg.projection @ (vlad - agg.projection_mean)
    n = float(np.sqrt(y @ y))
    return (y / n if n > 0 else y).astype(np.float32, copy=False)


def aggregate(agg: LocalAggregate, descriptors: np.ndarray, layout: str) -> np.ndarray:
    """(dim,) float32 L2-normalised aggregate of one image's local descriptors; none -> zeros(dim)."""
    check_aggregate(agg)
    return project(agg, raw_vlad(agg.codebook, descriptors, layout))
