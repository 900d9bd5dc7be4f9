"""Build traces: what the decomposition and the vocabulary forest look like.

The builder creates one tracer and calls whichever methods apply, in any order;
every method is optional, tolerates missing pieces (``None`` arguments are
skipped) and never raises for bad *data* (it logs a warning line into the
recording instead), so tracing cannot break a build.  Only a bad output path
raises (:class:`~vforest.viewer._util.TraceError`, an ``OSError``)::

    from vforest.viewer import BuildTracer
    with BuildTracer("build.rrd", image_root=images_dir) as tr:   # or tr = BuildTracer(...); tr.close()
        tr.log_descriptors(descriptors, labels, centroids=None)
        tr.log_clusters(sizes, balance, distortion, algorithm=None, k=None)
        tr.log_thumbnails(cluster, images, max_images=6)
        tr.log_words_per_tree(words)
        tr.log_stage_timings({"describe": 1234.5, "kmeans": 56.7, ...})
        tr.log_text("skipped 2 unreadable images", level="WARN")
        tr.log_report(report)                              # dict / dataclass / JSON string

Methods
-------
``log_descriptors(descriptors, labels, centroids=None)``
    ``descriptors`` (n, dim) global descriptors, ``labels`` (n,) cluster of each row.
    Logs a 2-D PCA projection (numpy SVD) as Points2D coloured by cluster
    (``class_ids`` = cluster), plus the centroids projected into the same plane.
    At most 20,000 points are logged (a deterministic subsample beyond that).
``log_clusters(sizes, balance=None, distortion=None, *, algorithm=None, k=None)``
    Cluster sizes as a BarChart; balance / distortion as scalars and in the summary.
``log_thumbnails(cluster, images, *, max_images=6)``
    ``images``: paths (absolute, or relative to ``image_root``) or BGR arrays; the
    first ``max_images`` are tiled into one mosaic per cluster, stacked by cluster id.
``log_words_per_tree(words)``
    ``words``: a sequence (one entry per cluster), a dict cluster -> n_words, or a
    list of ``VocabularyTree`` / ``ClusterIndex`` objects (``n_words`` is read).
``log_stage_timings(timings)``
    dict stage -> milliseconds: a BarChart (stages in dict order) and scalars.
``log_text(message, level="INFO")`` and ``log_report(report)``: free text / the build report.
``close()``: writes the summary, closes the file and renames it over the target (idempotent);
    ``close(success=False)`` / ``discard()`` (or a ``with`` block left by an exception) writes nothing.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import threading
from pathlib import Path
from typing import Any, Optional

import numpy as np

from . import blueprints as bp
from ._util import (
    JPEG_QUALITY,
    THUMB_SIDE,
    RecordingFile,
    downscale,
    first_attr,
    jpeg_bytes,
    load_reduced,
    palette,
    pca_basis,
    prepare_output,
    to_bgr8,
)

MAX_POINTS = 20_000


class BuildTracer(RecordingFile):
    """Writes one Rerun recording (.rrd) of a bundle build."""

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        image_root: str | os.PathLike | None = None,
        thumb_side: int = THUMB_SIDE,
        jpeg_quality: int = JPEG_QUALITY,
        application_id: str = "vforest-build",
    ):
        self.path = prepare_output(path)
        self.image_root = Path(os.fspath(image_root)) if image_root is not None else None
        self.thumb_side = int(thumb_side)
        self.jpeg_quality = int(jpeg_quality)
        self._lock = threading.Lock()
        self._open_recording(application_id, self.path, bp.build_blueprint())
        self._step = 0
        self._closed = False
        self._summary: dict[str, Any] = {}
        self._n_clusters: Optional[int] = None
        self.warnings: list[str] = []

    def _final_log(self) -> None:
        import rerun as rr

        self._rec.log(bp.B_SUMMARY, rr.TextDocument(self._summary_md(), media_type=rr.MediaType.MARKDOWN), static=True)

    def _begin(self) -> bool:
        """Advance the build_step timeline; False when closed (the call is then ignored)."""
        if self._closed:
            return False
        self._rec.set_time(bp.BUILD_TIMELINE, sequence=self._step)
        self._step += 1
        return True

    def _warn(self, msg: str) -> None:
        import rerun as rr

        self.warnings.append(msg)
        if not self._closed:
            self._rec.log(bp.B_LOG, rr.TextLog(msg, level=rr.TextLogLevel.WARN))

    # ---- methods the builder calls ------------------------------------------
    def log_descriptors(self, descriptors: Any, labels: Any = None, centroids: Any = None) -> None:
        import rerun as rr

        with self._lock:
            if descriptors is None or not self._begin():
                return
            try:
                x = np.asarray(descriptors, dtype=np.float32)
                if x.ndim != 2 or x.shape[0] == 0:
                    raise ValueError(f"descriptors must be a non-empty (n, dim) array, got shape {x.shape}")
                if not np.isfinite(x).all():
                    raise ValueError("descriptors contain NaN or inf")
                n = x.shape[0]
                lab = None
                if labels is not None:
                    lab = np.asarray(labels).reshape(-1).astype(np.int64)
                    if lab.shape[0] != n:
                        raise ValueError(f"{lab.shape[0]} labels for {n} descriptors")
                # Fit the projection on all rows (so centroids share the plane), then subsample.
                mean, comps = pca_basis(x)
                proj_all = (x - mean.astype(np.float32)) @ comps.astype(np.float32)
                keep = np.arange(n)
                if n > MAX_POINTS:
                    keep = np.linspace(0, n - 1, MAX_POINTS).astype(np.int64)
                pts = proj_all[keep]
                kwargs: dict[str, Any] = {"radii": 0.0}
                if lab is not None:
                    k = max(int(lab.max()) + 1, 1) if lab.size else 1
                    self._n_clusters = max(self._n_clusters or 0, k)
                    lk = lab[keep]
                    colors = palette(k)[np.clip(lk, 0, k - 1)]
                    colors[lk < 0] = (128, 128, 128)  # unassigned / noise
                    kwargs["colors"] = colors
                    kwargs["class_ids"] = np.clip(lk, 0, 65535).astype(np.uint16)
                span = float(np.ptp(pts, axis=0).max()) if pts.size else 1.0
                kwargs["radii"] = max(span / 150.0, 1e-6)
                rec = self._rec
                rec.log(bp.B_DESCRIPTORS, rr.Points2D(pts, **kwargs))
                self._summary["descriptors"] = f"{n} x {x.shape[1]}"
                if centroids is not None:
                    c = np.asarray(centroids, dtype=np.float32)
                    if c.ndim == 2 and c.shape[1] == x.shape[1] and np.isfinite(c).all():
                        cp = (c - mean.astype(np.float32)) @ comps.astype(np.float32)
                        pal = palette(max(c.shape[0], self._n_clusters or 0))
                        rec.log(bp.B_CENTROIDS, rr.Points2D(cp, radii=kwargs["radii"] * 4, colors=pal[: c.shape[0]],
                                                            labels=[f"c{i}" for i in range(c.shape[0])]))
                    else:
                        self._warn(f"centroids of shape {c.shape} do not match descriptors {x.shape}; not shown")
            except (ValueError, TypeError) as exc:
                self._warn(f"log_descriptors: {exc}")

    def log_clusters(self, sizes: Any, balance: Any = None, distortion: Any = None, *,
                     algorithm: Optional[str] = None, k: Optional[int] = None) -> None:
        import rerun as rr

        with self._lock:
            if not self._begin():
                return
            rec = self._rec
            if sizes is not None:
                try:
                    s = np.asarray(sizes, dtype=np.float64).reshape(-1)
                    rec.log(bp.B_SIZES, rr.BarChart(s, color=(90, 140, 230)))
                    self._n_clusters = max(self._n_clusters or 0, int(s.shape[0]))
                    self._summary["clusters"] = int(s.shape[0])
                    if s.size:
                        self._summary["cluster sizes"] = f"min {int(s.min())}, max {int(s.max())}, total {int(s.sum())}"
                except (ValueError, TypeError) as exc:
                    self._warn(f"log_clusters: sizes: {exc}")
            for name, value in (("balance", balance), ("distortion", distortion)):
                v = _finite(value)
                if v is not None:
                    rec.log(f"{bp.B_METRICS}/{name}", rr.Scalars(v))
                    self._summary[name] = v
                elif value is not None:
                    self._warn(f"log_clusters: {name} is not a finite number: {value!r}")
            if algorithm is not None:
                self._summary["algorithm"] = str(algorithm)
            if k is not None:
                self._summary["k"] = k

    def log_thumbnails(self, cluster: Any, images: Any, *, max_images: int = 6) -> None:
        import rerun as rr

        with self._lock:
            if images is None or not self._begin():
                return
            try:
                c = int(cluster)
            except (TypeError, ValueError):
                self._warn(f"log_thumbnails: cluster must be an integer, got {cluster!r}")
                return
            side = self.thumb_side
            tiles = []
            missing = 0
            for item in list(images)[: max(0, int(max_images))]:
                src = item
                if isinstance(item, (str, os.PathLike)) and self.image_root is not None and not os.path.isabs(item):
                    src = self.image_root / item
                # upright by EXIF, as this builder describes them (format >= 1.7)
                bgr = load_reduced(src, side, True) if isinstance(src, (str, os.PathLike)) else to_bgr8(src)
                if bgr is None:
                    missing += 1
                    continue
                small, _ = downscale(bgr, side)
                tile = np.full((side, side, 3), 32, np.uint8)
                h, w = small.shape[:2]
                y0, x0 = (side - h) // 2, (side - w) // 2
                tile[y0:y0 + h, x0:x0 + w] = small
                tiles.append(tile)
            if missing:
                self._warn(f"cluster {c}: {missing} thumbnail image(s) could not be read")
            if not tiles:
                return
            gap = 4
            mosaic = np.full((side, len(tiles) * (side + gap) - gap, 3), 0, np.uint8)
            for j, t in enumerate(tiles):
                mosaic[:, j * (side + gap): j * (side + gap) + side] = t
            path = f"{bp.B_THUMBS}/cluster_{c:03d}"
            rec = self._rec
            # Stack clusters vertically in one 2-D view; a labelled box names the row.
            rec.log(path, rr.Transform3D(translation=[0.0, float(c * (side + 3 * gap)), 0.0]))
            rec.log(f"{path}/mosaic", rr.EncodedImage(contents=jpeg_bytes(mosaic, self.jpeg_quality),
                                                     media_type="image/jpeg"))
            col = palette(max(c + 1, self._n_clusters or 0))[c]
            rec.log(f"{path}/label", rr.Boxes2D(mins=[0, 0], sizes=[mosaic.shape[1], side], labels=[f"cluster {c}"],
                                               colors=[col], show_labels=True))

    def log_words_per_tree(self, words: Any) -> None:
        import rerun as rr

        with self._lock:
            if words is None or not self._begin():
                return
            try:
                if isinstance(words, dict):
                    n = max((int(k) for k in words), default=-1) + 1
                    vals = np.zeros(n, np.float64)
                    for k, v in words.items():
                        vals[int(k)] = float(_n_words(v))
                else:
                    vals = np.asarray([float(_n_words(w)) for w in words], np.float64)
                self._rec.log(bp.B_WORDS, rr.BarChart(vals, color=(120, 200, 120)))
                if vals.size:
                    self._summary["words per tree"] = f"min {int(vals.min())}, max {int(vals.max())}, total {int(vals.sum())}"
            except (ValueError, TypeError) as exc:
                self._warn(f"log_words_per_tree: {exc}")

    def log_stage_timings(self, timings: Any) -> None:
        import rerun as rr

        with self._lock:
            if not isinstance(timings, dict) or not self._begin():
                if timings is not None and not isinstance(timings, dict):
                    self._warn(f"log_stage_timings expects a dict stage -> ms, got {type(timings).__name__}")
                return
            stages, vals = [], []
            for stage, ms in timings.items():
                v = _finite(ms)
                if v is None:
                    continue
                stages.append(str(stage))
                vals.append(v)
                self._rec.log(f"{bp.B_TIMINGS}/{stage}", rr.Scalars(v))
            if vals:
                self._rec.log(bp.B_STAGE_TIMINGS, rr.BarChart(np.asarray(vals, np.float64), color=(230, 150, 60)))
            self._summary["stage timings (ms)"] = ", ".join(f"{s} {v:.1f}" for s, v in zip(stages, vals))

    def log_text(self, message: str, level: str = "INFO") -> None:
        import rerun as rr

        with self._lock:
            if not self._begin():
                return
            self._rec.log(bp.B_LOG, rr.TextLog(str(message), level=str(level).upper()))

    def log_report(self, report: Any) -> None:
        import rerun as rr

        with self._lock:
            if report is None or not self._begin():
                return
            if dataclasses.is_dataclass(report) and not isinstance(report, type):
                try:
                    report = dataclasses.asdict(report)
                except Exception:
                    report = repr(report)
            if isinstance(report, str):
                text = report
            else:
                try:
                    text = json.dumps(report, indent=2, default=str, sort_keys=False)
                except (TypeError, ValueError):
                    text = repr(report)
            self._rec.log(f"{bp.B_SUMMARY}/report", rr.TextDocument(text))

    # ---- summary ---------------------------------------------------------------
    def _summary_md(self) -> str:
        lines = ["# vforest build trace", ""]
        for k, v in self._summary.items():
            lines.append(f"- **{k}**: {v}")
        if self.warnings:
            lines += ["", f"**{len(self.warnings)} warning(s)**, see the log"]
        return "\n".join(lines)


def _finite(x: Any) -> Optional[float]:
    try:
        v = float(x)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def _n_words(w: Any) -> int:
    tree = getattr(w, "tree", w)
    n = getattr(tree, "n_words", None)
    if n is not None:
        return int(n)
    n = first_attr(w, ("n_words",))
    if n is not None:
        return int(n)
    return int(w)
