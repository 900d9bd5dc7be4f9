"""Small helpers shared by the query and build tracers (numpy + OpenCV + rerun)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Iterable, Optional

import numpy as np

# Default longest side of any image written to a trace.  Query images are logged
# JPEG-encoded at this size; thumbnails of database images at THUMB_SIDE.
MAX_SIDE = 320
THUMB_SIDE = 160
JPEG_QUALITY = 80


class TraceError(OSError):
    """A trace cannot be written or read (bad path, not a recording, ...)."""


def first_attr(obj: Any, names: Iterable[str], default: Any = None) -> Any:
    """The first attribute (or mapping key) of ``obj`` among ``names`` that is not None."""
    if obj is None:
        return default
    for name in names:
        if isinstance(obj, dict):
            value = obj.get(name)
        else:
            value = getattr(obj, name, None)
        if value is not None:
            return value
    return default


def to_bgr8(image: Any) -> Optional[np.ndarray]:
    """Best-effort conversion of an image (path or array) to 8-bit BGR; None when impossible."""
    if image is None:
        return None
    try:
        from vforest.sdk.features import load_image

        return load_image(image)
    except (ValueError, OSError, ImportError):
        return None


def load_reduced(path: Any, min_side: int) -> Optional[np.ndarray]:
    """Decode an image file for a thumbnail, letting libjpeg decode at 1/2, 1/4 or 1/8 scale
    when that still leaves a longer side >= ``min_side`` (several times faster than a full
    decode of a 1280x720 frame); falls back to :func:`to_bgr8`."""
    import cv2

    from vforest.sdk.features import MAX_IMAGE_FILE_BYTES, ImageError, decode_image

    try:
        if os.path.getsize(os.fspath(path)) > MAX_IMAGE_FILE_BYTES:
            return None
        data = np.fromfile(os.fspath(path), dtype=np.uint8)
    except OSError:
        return None
    for flag, factor in ((cv2.IMREAD_REDUCED_COLOR_4, 4), (cv2.IMREAD_REDUCED_COLOR_2, 2)):
        if data.size == 0:
            break
        try:  # the header's size is checked before OpenCV allocates (decode bombs)
            img = decode_image(data, flag, source=os.fspath(path))
        except ImageError:
            return None
        if max(img.shape[:2]) >= min_side:
            return img
        if max(img.shape[:2]) * factor < min_side:  # small original: decode it whole
            break
    return to_bgr8(path)


def downscale(bgr: np.ndarray, max_side: int) -> tuple[np.ndarray, float]:
    """Shrink so the longer side is at most ``max_side``; returns (image, scale)."""
    import cv2

    h, w = bgr.shape[:2]
    side = max(h, w)
    if max_side <= 0 or side <= max_side:
        return bgr, 1.0
    scale = max_side / float(side)
    out = bgr
    # Halve with INTER_LINEAR (exact 2x = a 2x2 box filter) while far too big, then INTER_AREA:
    # the same pixels as one INTER_AREA resize within ~0.1 grey levels, 4x faster for 1280x720.
    while max(out.shape[:2]) >= 2 * max_side:
        out = cv2.resize(out, (max(1, out.shape[1] // 2), max(1, out.shape[0] // 2)), interpolation=cv2.INTER_LINEAR)
    out = cv2.resize(out, (max(1, round(w * scale)), max(1, round(h * scale))), interpolation=cv2.INTER_AREA)
    return out, scale


def jpeg_bytes(bgr: np.ndarray, quality: int = JPEG_QUALITY) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".jpg", bgr, [int(cv2.IMWRITE_JPEG_QUALITY), int(quality)])
    if not ok:  # pragma: no cover - OpenCV always encodes a valid uint8 BGR image
        raise TraceError("could not JPEG-encode an image for the trace")
    return buf.tobytes()


def encoded_image(bgr: np.ndarray, max_side: int, quality: int = JPEG_QUALITY):
    """(rr.EncodedImage, scale): the image downscaled to ``max_side`` and JPEG-encoded."""
    import rerun as rr

    small, scale = downscale(bgr, max_side)
    return rr.EncodedImage(contents=jpeg_bytes(small, quality), media_type="image/jpeg"), scale


def palette(n: int) -> np.ndarray:
    """``n`` distinct RGB colours (uint8), stable for a given index (golden-ratio hues)."""
    import cv2

    n = max(int(n), 1)
    hues = ((np.arange(n) * 0.618033988749895) % 1.0 * 179).astype(np.uint8)
    hsv = np.stack([hues, np.full(n, 200, np.uint8), np.full(n, 230, np.uint8)], axis=1)[None]
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0]


def pca_basis(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """PCA of the rows of ``x``: (mean (d,), components (d, 2)), numpy only, deterministic signs.

    Memory stays at about one float32 copy of ``x`` plus a min(n, d)^2 matrix: the
    d x d covariance when n >= d, else the n x n Gram matrix (25,088-D "paper"
    descriptors of a few thousand images never need a 25,088^2 matrix or a full SVD).
    """
    x = np.asarray(x, dtype=np.float32)
    if x.ndim != 2:
        raise ValueError(f"descriptors must be a 2-D array (n, dim), got shape {x.shape}")
    n, d = x.shape
    comps = np.zeros((d, 2), np.float64)
    if n == 0:
        return np.zeros(d, np.float64), comps
    mean = x.mean(axis=0, dtype=np.float64)
    if n < 2 or d == 0:
        return mean, comps
    centred = x - mean.astype(np.float32)
    if n >= d:
        vals, vecs = np.linalg.eigh(np.asarray(centred.T @ centred, np.float64))
        top = vecs[:, ::-1][:, :2]
    else:
        vals, vecs = np.linalg.eigh(np.asarray(centred @ centred.T, np.float64))
        vals, vecs = vals[::-1][:2], vecs[:, ::-1][:, :2]
        keep = vals > vals.max(initial=0.0) * 1e-12
        top = np.zeros((d, vecs.shape[1]))
        if keep.any():
            top[:, keep] = (centred.T.astype(np.float64) @ vecs[:, keep]) / np.sqrt(vals[keep])
    comps[:, : top.shape[1]] = top
    proj = centred @ comps.astype(np.float32)
    for j in range(2):  # sign: the largest-magnitude coordinate of each axis is positive
        col = proj[:, j]
        if col.size and col[np.argmax(np.abs(col))] < 0:
            comps[:, j] = -comps[:, j]
    return mean, comps


def pca_2d(x: np.ndarray) -> np.ndarray:
    """Project rows of ``x`` to 2-D with PCA."""
    x = np.asarray(x, dtype=np.float64)
    mean, comps = pca_basis(x)
    return ((x - mean) @ comps).astype(np.float32) if x.shape[0] else np.zeros((0, 2), np.float32)


def prepare_output(path: Any) -> Path:
    """Validate the .rrd output path (parent exists, not a directory)."""
    if path is None:
        raise TraceError("no output path given for the trace")
    p = Path(os.fspath(path))
    if p.is_dir():
        raise TraceError(f"trace output is a directory, expected a .rrd file path: {p}")
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        raise TraceError(f"cannot write trace {p}: folder {parent} does not exist")
    if not os.access(parent, os.W_OK):
        raise TraceError(f"cannot write trace {p}: folder {parent} is not writable")
    return p


def open_stream(application_id: str, path: Path, blueprint: Any):
    """A fresh RecordingStream (not the global one) saving to ``path`` with ``blueprint``."""
    import rerun as rr

    from datetime import timedelta

    # Batch rows for up to 2 s / 8 MiB before a chunk is written: a query logs ~25 small
    # rows, and one chunk per row would carry its Arrow schema each time (~2 KB apiece).
    batcher = rr.ChunkBatcherConfig(flush_tick=timedelta(seconds=2), flush_num_bytes=8 << 20)
    rec = rr.RecordingStream(application_id, batcher_config=batcher)
    try:
        rec.save(str(path), default_blueprint=blueprint)
    except Exception as exc:  # rerun raises its own error types for I/O failures
        raise TraceError(f"cannot write trace {path}: {exc}") from exc
    return rec


def close_stream(rec: Any) -> None:
    try:
        rec.flush()
    finally:
        rec.disconnect()


class RecordingFile:
    """Lifecycle shared by the tracers: one open .rrd stream, closed once.

    Subclasses set ``self._rec`` (from :func:`open_stream`) and ``self._lock``, and
    implement :meth:`_final_log`, which logs their summary just before the file closes.
    """

    _closed = False

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def closed(self) -> bool:
        return self._closed

    def _final_log(self) -> None:  # pragma: no cover - overridden
        pass

    def close(self) -> None:
        """Write the summary, flush and close the file.  Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self._final_log()
            finally:
                close_stream(self._rec)

    def __del__(self) -> None:  # pragma: no cover - safety net only
        try:
            if not self._closed:
                self.close()
        except Exception:
            pass
