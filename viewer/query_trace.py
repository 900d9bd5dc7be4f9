"""Query traces: "why did it say deck 3?" as a Rerun recording.

Usage (the SDK calls ``log_query``; nothing here is imported by the SDK)::

    from vforest.viewer import QueryTracer
    with QueryTracer("q.rrd", image_root="/data/gallery") as tracer:
        result = index.query(image, top_k=5, tracer=tracer)

API the runtime calls (duck-typed; every argument but the first two is optional)::

    tracer.log_query(image_bgr, result, *, keypoints=None, centroid_similarity=None,
                     index=None, ground_truth_place=None, label=None) -> int   # query number

* ``image_bgr``: the query image as given to the index (BGR uint8 array, or a path).
* ``result``: a QueryResult-like object.  Attributes read (first that exists):
  ``hits`` (each hit: ``image_index``/``index``, ``image_id``/``id``, ``place``, ``position``,
  ``score``, ``cluster``, optional ``source``), ``place``/``predicted_place``,
  ``confidence``, ``clusters_visited``/``visited_clusters``, ``budget_exhausted``,
  ``timings_ms``/``timings`` (dict stage -> milliseconds).
* ``keypoints``: (n, >=2) array of x, y[, size, angle] in the original image's pixels,
  or an object with a ``.keypoints`` array (``vforest.sdk.features.LocalFeatures``).
* ``centroid_similarity``: (k,) similarity of the global descriptor to every centroid.
* ``index``: the Index (or a Bundle); used to find each hit's source file
  (``index.bundle.image(i).source``, ``index.image(i)``, ...) and ``n_clusters``.
* ``ground_truth_place``: when known (``vforest eval --trace``), each hit and the
  prediction are marked correct / wrong, and running accuracy is logged.  Through
  ``Index.query`` pass ``tracer=tracer.with_truth(place, label=path)``, which fills it in.
  A set / frozenset / list means "any of these places is correct".  Serial callers may
  instead set ``tracer.truth = place`` before each ``Index.query`` (used when the
  argument is None).
* ``label``: a name for the query (default: the path when ``image_bgr`` is a path).

Per query, on the ``query`` (sequence) and ``wall_time`` timelines, it logs
(entity paths in :mod:`vforest.viewer.blueprints`): the JPEG-encoded query image,
downscaled to ``max_side``; its keypoints (Points2D); the centroid similarity
(BarChart); the clusters visited (BarChart of 0/1) and ``metrics/budget_exhausted``;
stage timings as one multi-series ``timings_ms`` Scalars (series names, logged static,
are the first query's stages, in order; NaN where a later query lacks one); the top-k hits as thumbnails (from database files
resolved under ``image_root``; otherwise a placeholder TextDocument) plus a markdown
table with score, place and correctness; the predicted place and confidence
(TextDocument) and one TextLog line.  The recording is written to a temporary file beside
``path``: ``close()`` (or leaving the ``with`` block normally) writes a summary, closes it and
renames it over ``path``; ``close(success=False)`` / ``discard()``, a ``with`` block left by an
exception, or a tracer never closed leaves ``path`` as it was.

Thread-safe: ``Index.query_batch`` may call ``log_query`` from several threads; the
encoding work runs in the caller's thread and only the log calls hold the lock (a
query's rows stay together under its query number).
"""

from __future__ import annotations

import math
import os
import threading
import time
from collections import OrderedDict
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Optional

import numpy as np

from . import blueprints as bp
from ._util import (
    JPEG_QUALITY,
    MAX_SIDE,
    THUMB_SIDE,
    RecordingFile,
    TraceError,
    encoded_image,
    first_attr,
    bundle_turns_upright,
    load_reduced,
    prepare_output,
    to_bgr8,
)

_THUMB_CACHE_ENTRIES = 256


def _as_float(x: Any) -> Optional[float]:
    try:
        v = float(x)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def _truth_set(gt: Any) -> Optional[frozenset]:
    """None, one place, or a collection of acceptable places -> frozenset of str (None = unknown)."""
    if gt is None:
        return None
    if isinstance(gt, (set, frozenset, list)):
        return frozenset(str(g) for g in gt)
    return frozenset([str(gt)])


def _md(s: Any) -> str:
    """Escape a value for a markdown table cell."""
    return str(s).replace("|", "\\|").replace("\n", " ")


class QueryTracer(RecordingFile):
    """Writes one Rerun recording (.rrd) of a sequence of queries.

    Parameters
    ----------
    path: the .rrd file to write (its folder must exist; an existing file is replaced on a successful close).
    image_root: folder under which the bundle's image ``source`` paths resolve, for thumbnails.
    top_k: number of hit views in the blueprint (hits beyond it are still logged).
    max_side / thumb_side: longest side of logged query images / hit thumbnails.
    max_keypoints: at most this many keypoints are logged per query.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        image_root: str | os.PathLike | None = None,
        top_k: int = 5,
        max_side: int = MAX_SIDE,
        thumb_side: int = THUMB_SIDE,
        jpeg_quality: int = JPEG_QUALITY,
        thumb_quality: int = 70,
        max_keypoints: int = 1000,
        application_id: str = "vforest-query",
    ):
        self.path = prepare_output(path)
        self.image_root = Path(os.fspath(image_root)) if image_root is not None else None
        if self.image_root is not None and not self.image_root.is_dir():
            raise TraceError(f"image_root is not a folder: {self.image_root}")
        self.max_side = int(max_side)
        self.thumb_side = int(thumb_side)
        self.jpeg_quality = int(jpeg_quality)
        self.thumb_quality = int(thumb_quality)
        self.max_keypoints = int(max_keypoints)
        self._lock = threading.Lock()
        self._thumb_lock = threading.Lock()
        self._thumbs: OrderedDict[int, Any] = OrderedDict()
        self._open_recording(application_id, self.path, bp.query_blueprint(top_k))
        self._closed = False
        self.n_queries = 0
        self.n_with_truth = 0
        self.n_correct = 0
        self.n_budget_exhausted = 0
        self._timing_sums: dict[str, float] = {}
        self._stages: Optional[list[str]] = None
        # Default ground truth for log_query calls that pass none (serial callers may set it
        # before each Index.query; threaded callers use with_truth() instead).
        self.truth: Any = None

    def _final_log(self) -> None:
        self._rec.log(bp.Q_SUMMARY, self._summary_doc(), static=True)

    # ---- the call the SDK makes ---------------------------------------------
    def log_query(
        self,
        image_bgr: Any,
        result: Any,
        *,
        keypoints: Any = None,
        centroid_similarity: Any = None,
        index: Any = None,
        ground_truth_place: Any = None,
        label: Optional[str] = None,
    ) -> int:
        """Log one query; returns its number on the ``query`` timeline.

        The expensive part (JPEG encoding, thumbnails) runs before the lock is taken,
        so parallel queries (``Index.query_batch``) only serialise on the log calls.
        """
        import rerun as rr

        if self._closed:
            raise TraceError(f"trace {self.path} is closed; cannot log another query")
        items: list[tuple[str, Any]] = []

        # -- query image + keypoints
        bgr = to_bgr8(image_bgr)
        scale = 1.0
        if bgr is not None:
            img, scale = encoded_image(bgr, self.max_side, self.jpeg_quality)
            items.append((bp.Q_IMAGE, img))
        else:
            items.append((bp.Q_IMAGE, rr.Clear(recursive=False)))
        kp = self._keypoints_array(keypoints)
        if kp is not None:
            n_kp = int(kp.shape[0])
        else:
            n_kp = int(first_attr(result, ("n_keypoints",), 0) or 0)
        if kp is not None and n_kp:
            kp = kp[: self.max_keypoints]
            radii = np.clip(kp[:, 2] * scale * 0.5, 1.0, 8.0) if kp.shape[1] >= 3 else 1.5
            items.append((bp.Q_KEYPOINTS, rr.Points2D(kp[:, :2] * scale, radii=radii, colors=(60, 230, 60))))
        else:
            items.append((bp.Q_KEYPOINTS, rr.Clear(recursive=False)))

        # -- clusters
        sims = None
        if centroid_similarity is not None:
            sims = np.asarray(centroid_similarity, dtype=np.float64).reshape(-1)
            items.append((bp.Q_SIMILARITY, rr.BarChart(sims, color=(90, 140, 230))))
        n_clusters = self._n_clusters(index, sims)
        visited = [int(c) for c in (first_attr(result, ("clusters_visited", "visited_clusters")) or [])]
        if n_clusters is None and visited:
            n_clusters = max(visited) + 1
        if n_clusters:
            mask = np.zeros(int(n_clusters), np.float64)
            for c in visited:
                if 0 <= c < n_clusters:
                    mask[c] = 1.0
            items.append((bp.Q_VISITED, rr.BarChart(mask, color=(230, 150, 60))))
        budget = bool(first_attr(result, ("budget_exhausted",), False))
        items.append((f"{bp.Q_METRICS}/budget_exhausted", rr.Scalars(1.0 if budget else 0.0)))
        items.append((f"{bp.Q_METRICS}/clusters_visited", rr.Scalars(float(len(visited)))))
        items.append((f"{bp.Q_METRICS}/keypoints", rr.Scalars(float(n_kp))))

        # -- timings (stage names fixed under the lock, below)
        timings = first_attr(result, ("timings_ms", "timings", "stage_ms")) or {}
        if not isinstance(timings, Mapping):
            timings = {}

        # -- hits
        hits = list(first_attr(result, ("hits",)) or [])
        items.append((bp.Q_HITS, rr.Clear(recursive=True)))
        truth_set = _truth_set(ground_truth_place if ground_truth_place is not None else self.truth)
        truth = None if truth_set is None else " or ".join(sorted(truth_set))
        rows, scores = [], []
        any_pos = False
        for rank, hit in enumerate(hits):
            img_idx = first_attr(hit, ("image_index", "index", "image"))
            img_idx = int(img_idx) if img_idx is not None else None
            hit_id = first_attr(hit, ("image_id", "id"), "")
            place = first_attr(hit, ("place",), "")
            score = _as_float(first_attr(hit, ("score",)))
            cluster = first_attr(hit, ("cluster",), "")
            correct = None if truth_set is None else (str(place) in truth_set)
            scores.append(score if score is not None else float("nan"))
            thumb, size, why = self._thumbnail(hit, img_idx, index)
            base = f"{bp.Q_HITS}/{rank}"
            mark = "" if correct is None else (" ✔" if correct else " ✘")
            if thumb is not None:
                items.append((f"{base}/thumbnail", thumb))
            else:
                items.append((f"{base}/placeholder", rr.TextDocument(f"no thumbnail: {why}")))
                size = (self.thumb_side, self.thumb_side * 3 // 4)
            # A frame around the thumbnail (or where it would be) names the hit in the 2-D view;
            # green = correct place, red = wrong, grey = no ground truth.
            colour = (150, 150, 150) if correct is None else ((40, 200, 40) if correct else (230, 40, 40))
            score_s = f"{score:.3f}" if score is not None else "n/a"
            items.append((f"{base}/frame", rr.Boxes2D(mins=[0, 0], sizes=[list(size)], colors=[colour],
                                                      labels=[f"#{rank + 1} {place}{mark} ({score_s})"],
                                                      show_labels=True)))
            ok_s = "" if correct is None else ("yes" if correct else "no")
            score_t = f"{score:.4f}" if score is not None else "n/a"
            pos = first_attr(hit, ("position",))
            pos_s = ""
            if pos is not None:
                try:
                    pos_s = "(" + ", ".join(f"{float(v):.2f}" for v in pos) + ")"
                except (TypeError, ValueError):
                    pos_s = _md(pos)
                any_pos = True
            rows.append([str(rank + 1), _md(place), score_t, _md(hit_id), _md(cluster), ok_s, pos_s])
        if scores:
            items.append((bp.Q_HIT_SCORES, rr.BarChart(np.asarray(scores, np.float64), color=(200, 90, 200))))
            items.append((f"{bp.Q_METRICS}/top_score", rr.Scalars(scores[0])))
        else:
            items.append((bp.Q_HIT_SCORES, rr.Clear(recursive=False)))
        if rows:
            cols = ["rank", "place", "score", "id", "cluster", "correct", "position"]
            align = ["---:", "---", "---:", "---", "---:", "---", "---"]
            if not any_pos:  # no positions in this bundle: drop the column
                cols, align, rows = cols[:-1], align[:-1], [r[:-1] for r in rows]
            table = "\n".join("| " + " | ".join(r) + " |" for r in [cols, align, *rows])
        else:
            table = "_no hits_"
        items.append((bp.Q_HITS_TABLE, rr.TextDocument(table, media_type=rr.MediaType.MARKDOWN)))

        # -- geometric verification: inlier correspondences between the query and each verified hit
        items.extend(self._match_items(bgr, result, hits, index))

        # -- prediction
        predicted = first_attr(result, ("place", "predicted_place", "prediction"))
        confidence = _as_float(first_attr(result, ("confidence", "place_confidence")))
        if confidence is not None:
            items.append((f"{bp.Q_METRICS}/confidence", rr.Scalars(confidence)))
        pred_ok = None if truth_set is None else (predicted is not None and str(predicted) in truth_set)
        conf_s = f"{confidence:.3f}" if confidence is not None else "n/a"
        details = []
        if truth is not None:
            details += ["", f"**ground truth** {truth}: {'correct' if pred_ok else 'WRONG'}"]
        reason = first_attr(result, ("global_only_reason",))
        if reason:
            details += ["", f"**global descriptor only**: {reason}"]
        votes = first_attr(result, ("votes",))
        if isinstance(votes, Mapping) and votes:
            details += ["", "**votes** " + ", ".join(f"{_md(p)} {(_as_float(v) or 0):.2f}" for p, v in list(votes.items())[:5])]
        inputs = first_attr(result, ("confidence_features",))
        if isinstance(inputs, Mapping) and inputs:  # what the calibrated confidence was computed from
            details += ["", "**confidence from** " + ", ".join(f"{_md(str(k))} {(_as_float(v) or 0):.2f}" for k, v in inputs.items())]
        not_sure = first_attr(result, ("not_sure_reason",))
        if not_sure:
            details += ["", f"**{_md(str(not_sure))}**"]
        if timings:
            details += ["", "**timings (ms)** " + ", ".join(f"{k} {_as_float(v) or 0:.1f}" for k, v in timings.items())]
        level = rr.TextLogLevel.INFO
        if budget:
            level = rr.TextLogLevel.WARN
        if pred_ok is False:
            level = rr.TextLogLevel.ERROR

        with self._lock:
            if self._closed:
                raise TraceError(f"trace {self.path} is closed; cannot log another query")
            seq = self.n_queries
            self.n_queries += 1
            self.n_budget_exhausted += int(budget)
            rec = self._rec
            rec.set_time(bp.QUERY_TIMELINE, sequence=seq)
            rec.set_time(bp.WALL_TIMELINE, timestamp=time.time())
            for path, archetype in items:
                rec.log(path, archetype)
            if timings:
                # One multi-series entity (one log call) per query; the series names are
                # static, fixed by the first query's stages (NaN where a later one lacks one).
                if self._stages is None:
                    self._stages = [str(k) for k in timings]
                    rec.log(bp.Q_TIMINGS, rr.SeriesLines(names=self._stages), static=True)
                vals = []
                for stage in self._stages:
                    v = _as_float(timings[stage]) if stage in timings else None
                    vals.append(float("nan") if v is None else v)
                    if v is not None:
                        self._timing_sums[stage] = self._timing_sums.get(stage, 0.0) + v
                rec.log(bp.Q_TIMINGS, rr.Scalars(vals))
            if pred_ok is not None:
                self.n_with_truth += 1
                self.n_correct += int(pred_ok)
                rec.log(f"{bp.Q_METRICS}/correct", rr.Scalars(1.0 if pred_ok else 0.0))
                rec.log(f"{bp.Q_METRICS}/accuracy", rr.Scalars(self.n_correct / self.n_with_truth))
            if label is not None:
                name = str(label)
            elif isinstance(image_bgr, (str, os.PathLike)):
                name = os.fspath(image_bgr)
            else:
                name = f"query {seq}"
            lines = [
                f"# {predicted if predicted is not None else 'no answer'}",
                "",
                f"**confidence** {conf_s}",
                "",
                f"**query** {name} (#{seq})",
                "",
                f"**clusters visited** {visited if visited else 'n/a'}"
                + (" — **budget exhausted, search cut short**" if budget else ""),
                *details,
            ]
            rec.log(bp.Q_PREDICTION, rr.TextDocument("\n".join(lines), media_type=rr.MediaType.MARKDOWN))
            msg = f"#{seq} {name}: {predicted} (conf {conf_s}), clusters {visited}"
            if budget:
                msg += ", budget exhausted"
            if truth is not None:
                msg += f", truth {truth}: {'ok' if pred_ok else 'WRONG'}"
            rec.log(bp.Q_LOG, rr.TextLog(msg, level=level))
            return seq

    def with_ground_truth(self, ground_truth_place: Any = None, *, label: Optional[str] = None) -> "BoundQueryTracer":
        """A tracer for one query whose ground truth is known, to pass as ``Index.query(..., tracer=)``.

        ``Index.query`` calls ``log_query`` without ``ground_truth_place``; evaluation code does
        ``index.query(q.path, tracer=tracer.with_truth(q.place, label=q.path))`` instead.
        """
        return BoundQueryTracer(self, ground_truth_place, label)

    with_truth = with_ground_truth

    # ---- helpers -----------------------------------------------------------
    @staticmethod
    def _keypoints_array(keypoints: Any) -> Optional[np.ndarray]:
        if keypoints is None:
            return None
        arr = getattr(keypoints, "keypoints", keypoints)
        if isinstance(arr, (list, tuple)) and arr and hasattr(arr[0], "pt"):  # cv2.KeyPoint list
            arr = [(k.pt[0], k.pt[1], k.size) for k in arr]
        try:
            arr = np.asarray(arr, dtype=np.float32)
        except (TypeError, ValueError):
            return None
        if arr.ndim != 2 or arr.shape[1] < 2:
            return None
        return arr[np.isfinite(arr[:, :2]).all(axis=1)]

    @staticmethod
    def _n_clusters(index: Any, sims: Optional[np.ndarray]) -> Optional[int]:
        if sims is not None:
            return int(sims.shape[0])
        for obj in (index, getattr(index, "bundle", None)):
            n = first_attr(obj, ("n_clusters",))
            if n is not None:
                try:
                    return int(n)
                except (TypeError, ValueError):
                    pass
        return None

    @staticmethod
    def _record(index: Any, i: int) -> Any:
        for obj in (getattr(index, "bundle", None), index):
            if obj is None:
                continue
            fn = getattr(obj, "image", None)
            if callable(fn):
                try:
                    return fn(i)
                except Exception:
                    pass
            for name in ("images", "records", "image_records"):
                seq = getattr(obj, name, None)
                if callable(seq):
                    try:
                        seq = seq()
                    except Exception:
                        seq = None
                if seq is not None:
                    try:
                        return seq[i]
                    except Exception:
                        pass
        return None

    def _match_items(self, bgr: Optional[np.ndarray], result: Any, hits: list, index: Any) -> list[tuple[str, Any]]:
        """Per verified hit (by rank): the query and the hit side by side, inliers joined by lines."""
        import rerun as rr

        out: list[tuple[str, Any]] = [(bp.Q_MATCHES, rr.Clear(recursive=True))]
        ver = first_attr(result, ("verification",))
        if ver is None or bgr is None or not hits:
            return out
        by_image = {int(h.image_index): h for h in getattr(ver, "hits", ())}
        q_scale = float(getattr(ver, "query_scale", 1.0) or 1.0)
        bundle = first_attr(index, ("bundle",), index)
        max_side = int(first_attr(first_attr(bundle, ("local_config",)), ("max_side",), 640) or 640)
        for rank, hit in enumerate(hits):
            img_idx = first_attr(hit, ("image_index", "index"))
            hv = by_image.get(int(img_idx)) if img_idx is not None else None
            if hv is None or not hv.inliers:
                continue
            source = first_attr(hit, ("source",)) or first_attr(self._record(index, int(img_idx)), ("source",))
            db = None
            if source and self.image_root is not None:
                rel = os.path.normpath(str(source))
                if not (os.path.isabs(rel) or rel.startswith("..")):
                    db = to_bgr8(self.image_root / rel, bundle_turns_upright(index))  # as its geometry was made
            if db is None:
                continue
            h = self.thumb_side * 2
            qf, df = h / bgr.shape[0], h / db.shape[0]
            import cv2

            q_small = cv2.resize(bgr, (max(1, round(bgr.shape[1] * qf)), h), interpolation=cv2.INTER_AREA)
            d_small = cv2.resize(db, (max(1, round(db.shape[1] * df)), h), interpolation=cv2.INTER_AREA)
            canvas = np.concatenate([q_small, d_small], axis=1)
            d_scale = min(1.0, max_side / float(max(db.shape[:2])))  # the feature image of the database photo
            qp = np.asarray(hv.query_inliers, np.float64) / q_scale * qf
            dp = np.asarray(hv.db_inliers, np.float64) / d_scale * df + [q_small.shape[1], 0.0]
            strips = np.stack([qp, dp], axis=1)[: self.max_keypoints]
            img, _ = encoded_image(canvas, canvas.shape[1], self.thumb_quality)
            base = f"{bp.Q_MATCHES}/{rank}"
            out.append((base, img))
            out.append((f"{base}/inliers", rr.LineStrips2D(strips, colors=(60, 230, 60), radii=0.6,
                                                           labels=None)))
            out.append((f"{base}/label", rr.TextDocument(f"#{rank + 1}: {hv.inliers} inliers of {hv.tentative} tentative "
                                                         f"({getattr(ver, 'model', '')})")))
        return out

    def _thumbnail(self, hit: Any, img_idx: Optional[int], index: Any) -> tuple[Any, Any, str]:
        """(EncodedImage or None, (width, height) or None, why there is none)."""
        if img_idx is not None:
            with self._thumb_lock:
                if img_idx in self._thumbs:
                    self._thumbs.move_to_end(img_idx)
                    return (*self._thumbs[img_idx], "")
        source = first_attr(hit, ("source",)) or None  # "" = unknown
        if source is None and img_idx is not None and index is not None:
            source = first_attr(self._record(index, img_idx), ("source",)) or None
        if source is None:
            return None, None, "source file unknown"
        if self.image_root is None:
            return None, None, f"{source} (pass image_root to show thumbnails)"
        rel = os.path.normpath(str(source))
        if os.path.isabs(rel) or rel == ".." or rel.startswith(".." + os.sep):
            return None, None, f"{source} is outside image_root"
        path = self.image_root / rel
        if not path.is_file():
            return None, None, f"{source} not found under {self.image_root}"
        bgr = load_reduced(path, self.thumb_side, bundle_turns_upright(index))
        if bgr is None:
            return None, None, f"{source} could not be decoded"
        thumb, scale = encoded_image(bgr, self.thumb_side, self.thumb_quality)
        size = (max(1, round(bgr.shape[1] * scale)), max(1, round(bgr.shape[0] * scale)))
        if img_idx is not None:
            with self._thumb_lock:
                self._thumbs[img_idx] = (thumb, size)
                while len(self._thumbs) > _THUMB_CACHE_ENTRIES:
                    self._thumbs.popitem(last=False)
        return thumb, size, ""

    def _summary_doc(self):
        import rerun as rr

        lines = ["# vforest query trace", "", f"queries: {self.n_queries}"]
        if self.n_with_truth:
            lines.append(f"with ground truth: {self.n_with_truth}, correct: {self.n_correct} "
                         f"({100.0 * self.n_correct / self.n_with_truth:.1f} %)")
        lines.append(f"budget exhausted: {self.n_budget_exhausted}")
        if self.n_queries and self._timing_sums:
            lines += ["", "mean timings (ms):"]
            lines += [f"- {k}: {v / self.n_queries:.2f}" for k, v in self._timing_sums.items()]
        return rr.TextDocument("\n".join(lines), media_type=rr.MediaType.MARKDOWN)


class BoundQueryTracer:
    """``log_query`` of a :class:`QueryTracer` with ``ground_truth_place`` / ``label`` filled in."""

    __slots__ = ("tracer", "ground_truth_place", "label")

    def __init__(self, tracer: QueryTracer, ground_truth_place: Any, label: Optional[str]):
        self.tracer = tracer
        self.ground_truth_place = ground_truth_place
        self.label = label

    def log_query(self, image_bgr: Any, result: Any, **kwargs: Any) -> int:
        kwargs.setdefault("ground_truth_place", self.ground_truth_place)
        kwargs.setdefault("label", self.label)
        return self.tracer.log_query(image_bgr, result, **kwargs)
