"""From the ONNX output to the final global descriptor (what goes into the bundle).

* ``paper``   -- the raw model output (the paper: VGG16 pool5 flattened, 25,088-D),
  compared with the L1 distance; no whitening, no normalisation.
* ``compact`` -- the raw pooled output (GeM: 512-D for VGG16, 1280-D for
  EfficientNet-Lite0), optionally PCA-whitened with a matrix learned here from
  the database itself, then L2-normalised; compared with L2.

Whitening (numpy only): with the centred database matrix ``Xc = X - mean`` and
its thin SVD ``Xc = U S V^T``, the eigenvalues of the covariance are
``lam = S^2 / (n - 1)``.  The kept dimension is ``d = min(whiten_dim, D, rank)``
where rank counts ``lam > 1e-6 * lam_max`` (at most n - 1) and, when
``whiten_dim`` is not given, ``whiten_dim = max(32, n // 8)``: whitening a
database to about n dimensions maps it to a regular simplex (every image
equidistant from every other), which destroys both retrieval and the k-means
structure.  Measured on the ie_tower gallery (2,373 images, EfficientNet GeM
1280-D): full 1280-D whitening -> ``--clusters auto`` picks k=5; 256-D -> k=23.
Then

    W = diag(1 / sqrt(lam_i + shrink * mean(lam_1..d))) V[:, :d]^T

(the shrinkage keeps near-zero-variance directions from amplifying noise when
the database is small).  Each eigenvector's sign is fixed so that its largest
component is positive (deterministic).  The SDK applies ``(x - mean) @ W.T``
and then L2-normalises, exactly as :func:`apply_global_config` does here.
"""

from __future__ import annotations

from typing import Optional

import numpy as np

from vforest.format.model import GlobalDescriptorConfig, ModelDescriptor

from .errors import BuildError

MIN_IMAGES_FOR_WHITENING = 8


def learn_global_config(
    raw: np.ndarray,
    model: ModelDescriptor,
    preset: str,
    *,
    whiten: bool = True,
    whiten_dim: Optional[int] = None,
    shrink: float = 0.1,
    notes: Optional[list] = None,
) -> GlobalDescriptorConfig:
    raw = np.asarray(raw, np.float32)
    n, dim = raw.shape
    if preset == "paper":
        return GlobalDescriptorConfig(preset="paper", distance="l1", l2_normalize=False, dim=int(dim))
    if preset != "compact":
        raise BuildError(f"unknown preset {preset!r}; use 'paper' or 'compact'")
    if not whiten:
        return GlobalDescriptorConfig(preset="compact", distance="l2", l2_normalize=True, dim=int(dim))
    if n < MIN_IMAGES_FOR_WHITENING:
        if notes is not None:
            notes.append(f"PCA-whitening skipped: {n} images < {MIN_IMAGES_FOR_WHITENING}")
        return GlobalDescriptorConfig(preset="compact", distance="l2", l2_normalize=True, dim=int(dim))
    want = int(whiten_dim) if whiten_dim else max(32, n // 8)
    if want < 1:
        raise BuildError(f"whitening dimension must be >= 1, got {whiten_dim}")
    mean, w, rank = pca_whitening(raw, want, shrink)
    d = int(w.shape[0])
    if d < 1:
        if notes is not None:
            notes.append("PCA-whitening skipped: the global descriptors have no variance")
        return GlobalDescriptorConfig(preset="compact", distance="l2", l2_normalize=True, dim=int(dim))
    if notes is not None:
        why = "" if d == want else f" (limited by the rank of {n} database descriptors)" if d == rank else ""
        notes.append(f"PCA-whitening: {dim}-D -> {d}-D{why}")
    return GlobalDescriptorConfig(
        preset="compact",
        distance="l2",
        l2_normalize=True,
        dim=int(d),
        whitening_mean=mean,
        whitening_matrix=w,
    )


def pca_whitening(x: np.ndarray, want: int, shrink: float) -> tuple[np.ndarray, np.ndarray, int]:
    """PCA-whitening of the rows of ``x`` to at most ``want`` dimensions (the module docstring's recipe).

    Returns ``(mean, w, rank)``: float32 ``mean`` (D,) and ``w`` (d, D) with ``d = min(want, rank, D)``
    (``d`` may be 0 when the rows have no variance), so that ``(row - mean) @ w.T`` is the whitened row.
    """
    x = np.asarray(x, np.float64)
    n, dim = x.shape
    mean = x.mean(axis=0)
    xc = x - mean
    lam, vt = _principal_axes(xc)
    rank = int((lam > 1e-6 * max(float(lam[0]), 1e-30)).sum()) if lam.size else 0
    rank = min(rank, n - 1)
    d = max(0, min(int(want), rank, dim))
    v = vt[:d].copy()
    flip = np.sign(v[np.arange(d), np.abs(v).argmax(axis=1)]) if d else np.ones(0)
    flip[flip == 0] = 1.0
    v *= flip[:, None]
    eps = shrink * float(lam[:d].mean()) if d else 0.0
    w = v / np.sqrt(lam[:d] + eps)[:, None]
    return mean.astype(np.float32), np.ascontiguousarray(w, np.float32), rank


def _principal_axes(xc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Covariance eigenvalues (descending) and the matching unit axes (rows) of centred rows ``xc``.

    Rows fewer than columns (e.g. a gallery's VLAD vectors): from the eigenvectors of the small Gram matrix
    ``xc xc^T``, many times faster than the thin SVD at the same result; otherwise the thin SVD.
    """
    n, dim = xc.shape
    if n >= dim:
        _, s, vt = np.linalg.svd(xc, full_matrices=False)
        return s**2 / max(1, n - 1), vt
    ev, u = np.linalg.eigh(xc @ xc.T)
    ev, u = np.clip(ev[::-1], 0.0, None), u[:, ::-1]
    keep = ev > 1e-12 * max(float(ev[0]), 1e-300) if ev.size else np.zeros(0, bool)
    ev, u = ev[keep], u[:, keep]
    vt = (xc.T @ u / np.sqrt(ev)).T
    return ev / max(1, n - 1), vt


def apply_global_config(raw: np.ndarray, config: GlobalDescriptorConfig) -> np.ndarray:
    """(n, output_dim) raw model outputs -> (n, config.dim) final descriptors (float32), as the SDK computes them."""
    from vforest.sdk.cnn import finalize_descriptors

    mat = config.whitening_matrix
    return finalize_descriptors(
        raw,
        mean=None if mat is None else np.asarray(config.whitening_mean, np.float32),
        matrix_t=None if mat is None else np.ascontiguousarray(np.asarray(mat, np.float32).T),
        l2_normalize=bool(config.l2_normalize),
    )
