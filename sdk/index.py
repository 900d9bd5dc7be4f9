"""The on-device runtime: open a bundle, answer "where am I?" for an image.

Pipeline of one query (stage names as in :class:`~vforest.sdk.result.StageTimings`)::

    decode_resize  load_image (path/array -> 8-bit BGR) + downscale to the SIFT side
    cnn            GlobalDescriber: ONNX model -> whitened, normalised global descriptor
    sift           SIFT (RootSIFT) on the downscaled image, exactly as the builder did
    routing        rank the decomposition's centroids by the global descriptor
                   (the decomposition's distance, l2 or l1)
    descent        per visited cluster: (lazy decode of the cluster) + quantize the
                   descriptors down that cluster's vocabulary tree + tf-idf BoW vector
    scoring        per visited cluster: score_cluster through the inverted file
    merge          vforest.sdk.scoring merge of the per-cluster candidates (calibrated
                   so that visiting more clusters never lowers accuracy), vote

Strategies: ``"nearest"`` (the 1 nearest cluster), ``"l-nearest"`` (the ``clusters``
nearest) and ``"budget"`` (clusters in order of centroid similarity until ``clusters``
are visited or the next one's predicted cost would overrun ``budget_ms``; the cost of a
cluster is predicted as ``a + b * postings`` with ``a, b`` learned online by an
exponentially weighted least-squares fit of the measured times).

Thread safety: one :class:`Index` may be used from many threads at once.  The ONNX
session is thread-safe, each thread gets its own SIFT detector, the bundle's cluster
cache belongs to the format reader (it is locked there), and the only state the query
path mutates — the budget cost model — is guarded by a lock.  Results do not depend on
that state (it only decides how many clusters budget mode visits), so concurrent use
gives the same answers as serial use for the ``nearest`` and ``l-nearest`` strategies.
"""

from __future__ import annotations

import hashlib
import math
import os
import threading
import time
from collections import defaultdict
from typing import Any, Iterable, Optional, Protocol, Sequence, runtime_checkable

import numpy as np

from vforest.sdk.features import ImageError, ImageInput, SiftExtractor, load_image, resize_max_side
from vforest.sdk.result import Hit, QueryResult, StageTimings

from vforest.sdk.vocabulary import bow_vector, prepare_tree, quantize, score_cluster

from vforest.sdk.cnn import GlobalDescriber, ModelMismatchError
from vforest.sdk.scoring import merge_candidates

__all__ = [
    "Index",
    "QueryTracer",
    "IndexError_",
    "MissingModelError",
    "ModelMismatchError",
    "QueryError",
    "IndexClosedError",
    "STRATEGIES",
    "METRICS",
]

STRATEGIES = ("nearest", "l-nearest", "budget")
METRICS = ("l1", "l2")
DEFAULT_L = 3  # clusters searched by "l-nearest" when `clusters` is not given


class IndexError_(ValueError):
    """Base class of the runtime's own errors (named with a trailing underscore so it
    does not shadow the builtin ``IndexError``)."""


class MissingModelError(IndexError_):
    """The bundle embeds no ONNX model and no ``model_path`` was given (or it is unreadable)."""


class QueryError(IndexError_):
    """Invalid query arguments (strategy, top_k, clusters, budget, metric)."""


class IndexClosedError(IndexError_):
    """The index was closed."""


@runtime_checkable
class QueryTracer(Protocol):
    """What :meth:`Index.query` calls when given ``tracer=``; `vforest.viewer.QueryTracer`
    implements it (writing a Rerun recording).

    ``log_query`` is called once per query, after the result is complete, from the
    querying thread, with:

    * ``image_bgr`` — the decoded 8-bit BGR query image at its original size;
    * ``result`` — the :class:`QueryResult` returned to the caller;
    * ``keypoints`` — ``(n, 4)`` float32 SIFT keypoints (x, y, size, angle) in the
      original image's pixels (``n`` may be 0);
    * ``centroid_similarity`` — ``(k,)`` float32, the negated routing distance from the
      query's global descriptor to each centroid (higher = closer), in cluster order;
    * ``index`` — the :class:`Index` (for ``index.bundle``, ``index.image(i)``, ...).

    With no tracer the query path does no extra work.
    """

    def log_query(
        self,
        image_bgr: np.ndarray,
        result: QueryResult,
        *,
        keypoints: np.ndarray,
        centroid_similarity: np.ndarray,
        index: "Index",
    ) -> None: ...


def _field(info: Any, name: str, pos: int):
    """Read a cluster_info field whether it is an object, a mapping or a tuple."""
    if isinstance(info, dict):
        return info[name]
    if hasattr(info, name):
        return getattr(info, name)
    return info[pos]


class _CostModel:
    """Predicts the milliseconds a cluster costs: ``a + b * postings``.

    Fitted online by exponentially weighted least squares (EMA of the sufficient
    statistics), starting from a prior.  Also learns how far the postings a query
    actually touches are from the size-based estimate.  Guarded by a lock.
    """

    def __init__(self, a_ms: float = 1.0, b_ms: float = 2e-4, alpha: float = 0.15):
        self._lock = threading.Lock()
        self.alpha = alpha
        # Prior as two pseudo-observations: 0 postings -> a, 10k postings -> a + b*10k.
        xs = np.array([0.0, 10_000.0])
        ys = a_ms + b_ms * xs
        self._sx, self._sy = xs.mean(), ys.mean()
        self._sxx, self._sxy = (xs * xs).mean(), (xs * ys).mean()
        self._ratio = 1.0  # actual postings / estimated postings
        self._rho = 0.1  # postings per (image * word): density prior for unseen clusters
        self._density: dict[int, float] = {}  # cluster -> nnz / n_words (known after a visit)

    def coefficients(self) -> tuple[float, float]:
        with self._lock:
            var = self._sxx - self._sx * self._sx
            if var <= 1e-9:
                return max(self._sy, 0.0), 0.0
            b = max((self._sxy - self._sx * self._sy) / var, 0.0)
            a = max(self._sy - b * self._sx, 0.0)
            return a, b

    def estimate_postings(self, cluster: int, n_desc: int, image_count: int, n_words: int) -> float:
        with self._lock:
            dens = self._density.get(cluster)
            if dens is None:
                dens = image_count * self._rho
            return float(n_desc) * dens * self._ratio

    def predict_ms(self, postings: float) -> float:
        a, b = self.coefficients()
        return a + b * postings

    def observe(self, cluster: int, *, estimated: float, actual: int, ms: float, nnz: int, n_words: int,
                image_count: int) -> None:
        al = self.alpha
        x, y = float(actual), float(ms)
        with self._lock:
            self._sx += al * (x - self._sx)
            self._sy += al * (y - self._sy)
            self._sxx += al * (x * x - self._sxx)
            self._sxy += al * (x * y - self._sxy)
            if n_words > 0:
                dens = nnz / n_words
                self._density[cluster] = dens
                if image_count > 0:
                    self._rho += al * (dens / image_count - self._rho)
            if estimated > 0:
                self._ratio += al * (min(max(actual / estimated, 0.05), 20.0) - self._ratio)


def _cluster_nbytes(cl) -> int:
    t, inv = cl.tree, cl.inverted
    arrays = (cl.idf, inv.offsets, inv.images, inv.weights, cl.image_norms_l1, cl.image_norms_l2)
    return int(sum(np.asarray(a).nbytes for a in arrays) + t.nbytes)


class _ClusterCache:
    """Keeps the clusters of recent queries ready to search (LRU, byte-capped).

    An entry is the decoded :class:`ClusterIndex` with its tree replaced by a
    :class:`~vforest.sdk.vocabulary.PreparedTree`, so nothing holds the decoded float16
    centres and a float32 copy of them at once.  The layout is chosen once, at open: the fast
    float32 child blocks when every cluster fits under the cap that way (a flat bundle, a small
    forest), else the compact float16 layout, which holds about twice the clusters in the same
    bytes for a slightly slower descent (same words either way).  The other arrays are the
    reader's (shared, read-only); nothing is mutated after insertion.  Thread-safe: a lock
    guards the dict; two threads missing the same cluster at once both prepare it and the first
    insert wins.
    """

    def __init__(self, bundle, cap_bytes: int):
        from collections import OrderedDict

        self._bundle = bundle
        self.cap = max(0, int(cap_bytes))
        self.size = 0
        self.hits = 0
        self.misses = 0
        self._d: "OrderedDict[int, tuple[Any, int]]" = OrderedDict()
        self._lock = threading.Lock()
        dim = int(bundle.local_config.descriptor_dim)
        wide = 0
        for c in range(int(bundle.n_clusters)):
            info = bundle.cluster_info(c)
            # decoded sections, with the float16 centres replaced by float32 blocks (2 more bytes each)
            wide += int(_field(info, "decoded_bytes", 9)) + int(_field(info, "n_nodes", 3)) * dim * 2
        self.compact = wide > self.cap
    def get(self, c: int):
        with self._lock:
            hit = self._d.get(c)
            if hit is not None:
                self._d.move_to_end(c)
                self.hits += 1
                return hit[0]
            self.misses += 1
        import dataclasses

        cl = self._bundle.cluster(c)
        cl = dataclasses.replace(cl, tree=prepare_tree(cl.tree, compact=self.compact))
        n = _cluster_nbytes(cl)
        with self._lock:
            hit = self._d.get(c)
            if hit is not None:
                return hit[0]
            if n <= self.cap:
                self._d[c] = (cl, n)
                self.size += n
                while self.size > self.cap:
                    _, (_, m) = self._d.popitem(last=False)
                    self.size -= m
        return cl

    def stats(self) -> dict:
        with self._lock:
            return {"bytes": self.size, "cap": self.cap, "entries": len(self._d), "hits": self.hits,
                    "misses": self.misses, "compact_trees": self.compact}


class Index:
    """A memory-mapped vforest bundle plus the models needed to query it.

    Use :meth:`Index.open`; it is a context manager (``with Index.open(p) as idx:``).
    """

    def __init__(self, bundle, describer, *, path: str = "", owns_bundle: bool = True, cache_bytes: int = 64 << 20):
        self._bundle = bundle
        self._describer = describer
        self._owns_bundle = owns_bundle
        self.path = path
        self._closed = False
        self._local = threading.local()
        self._local_config = bundle.local_config
        dec = bundle.decomposition
        self._route_distance = str(dec.distance).lower()
        self._centroids = np.ascontiguousarray(np.asarray(dec.centroids, dtype=np.float32))
        self._n_clusters = int(bundle.n_clusters)
        self._n_images = int(bundle.n_images)
        self._descriptor_distance = str(bundle.global_config.distance).lower()
        self._image_descriptors = bundle.image_descriptors
        # Per-cluster facts we need without decoding: image range, vocabulary size.
        self._ranges: list[tuple[int, int]] = []
        self._n_words: list[int] = []
        for c in range(self._n_clusters):
            info = bundle.cluster_info(c)
            self._ranges.append((int(_field(info, "image_start", 0)), int(_field(info, "image_count", 1))))
            self._n_words.append(int(_field(info, "n_words", 2)))
        self._cost = _CostModel()
        self._clusters = _ClusterCache(bundle, cache_bytes)
        self._levels_lock = threading.Lock()
        self._hierarchy: Any = None  # PlaceHierarchy, built on first use (opening stays O(1))
        self._filters: Any = None  # FilterCompiler, likewise

    # ------------------------------------------------------------------ opening
    @classmethod
    def open(
        cls,
        path: str | os.PathLike,
        *,
        model_path: str | os.PathLike | None = None,
        threads: int = 2,
        cache_bytes: int = 64 << 20,
    ) -> "Index":
        """Open a bundle (memory-mapped, O(1) in its size) and load its CNN.

        The ONNX model is the one embedded in the bundle, or ``model_path`` when given
        (for bundles built without ``--embed-model``).  Its sha256 must equal the
        bundle's ``model.onnx_sha256`` (else :class:`ModelMismatchError`).  ``threads``
        is the onnxruntime intra-op thread count; ``cache_bytes`` caps the decoded
        cluster cache of the reader.
        """
        if not isinstance(threads, int) or isinstance(threads, bool) or threads < 1:
            raise QueryError(f"threads must be a positive integer, got {threads!r}")
        from vforest.format import open_bundle

        path = os.fspath(path)
        # The index keeps the decoded clusters it uses (see _ClusterCache, capped at cache_bytes, which
        # also holds the reader's arrays); the reader only needs a small cache of its own.
        bundle = open_bundle(path, cache_bytes=max(cache_bytes // 8, 1))
        try:
            onnx_bytes, source = cls._model_bytes(bundle, model_path, path)
            expected = str(bundle.model.onnx_sha256).lower()
            actual = hashlib.sha256(onnx_bytes).hexdigest()
            if actual != expected:
                raise ModelMismatchError(
                    f"the ONNX model {source} (sha256 {actual[:16]}...) is not the model this bundle was built "
                    f"with (sha256 {expected[:16]}...); its global descriptors would not be comparable. "
                    f"Pass the bundle's own model (--model / model_path) or rebuild the bundle."
                )
            describer = GlobalDescriber(onnx_bytes, bundle.model, bundle.global_config, threads=threads)
            return cls(bundle, describer, path=path, cache_bytes=cache_bytes)
        except BaseException:
            bundle.close()
            raise

    @staticmethod
    def _model_bytes(bundle, model_path, bundle_path: str) -> tuple[bytes, str]:
        if model_path is not None:
            mp = os.fspath(model_path)
            if not os.path.isfile(mp):
                raise MissingModelError(f"model file not found: {mp}")
            try:
                with open(mp, "rb") as fh:
                    data = fh.read()
            except OSError as exc:
                raise MissingModelError(f"cannot read model file {mp}: {exc}") from exc
            if not data:
                raise MissingModelError(f"model file is empty: {mp}")
            return data, f"at {mp}"
        data = bundle.onnx_model_bytes()
        if not data:
            raise MissingModelError(
                f"bundle {bundle_path} has no embedded ONNX model; pass the model it was built with "
                f"(Index.open(..., model_path=...) or `vforest query --model PATH`)"
            )
        return bytes(data), "embedded in the bundle"

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            if self._owns_bundle:
                self._bundle.close()

    def __enter__(self) -> "Index":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "closed" if self._closed else f"{self._n_images} images, {self._n_clusters} clusters"
        return f"Index({self.path!r}, {state})"

    # ------------------------------------------------------------------ facts
    @property
    def bundle(self):
        return self._bundle

    @property
    def n_images(self) -> int:
        return self._n_images

    @property
    def n_clusters(self) -> int:
        return self._n_clusters

    @property
    def model(self):
        return self._bundle.model

    def image(self, i: int):
        """The :class:`~vforest.format.model.ImageRecord` of database image ``i`` (bundle order)."""
        return self._bundle.image(int(i))

    @property
    def images(self) -> list:
        return list(self._bundle.images())

    @property
    def hierarchy(self):
        """The bundle's place hierarchy (:class:`~vforest.sdk.hierarchy.PlaceHierarchy`), or None."""
        if self._hierarchy is None and self._bundle.hierarchy is not None:
            from vforest.sdk.hierarchy import PlaceHierarchy

            with self._levels_lock:
                if self._hierarchy is None:
                    self._hierarchy = PlaceHierarchy.from_bundle(self._bundle)
        return self._hierarchy

    def _compile_where(self, where):
        if where is None:
            return None
        if self._filters is None:
            from vforest.sdk.filters import FilterCompiler

            ph = self.hierarchy
            with self._levels_lock:
                if self._filters is None:
                    self._filters = FilterCompiler(ph, self._ranges, self._n_images)
        return self._filters.compile(where)

    def cache_stats(self) -> dict:
        """The cluster cache: ``bytes`` held, ``cap``, ``entries``, ``hits``, ``misses`` (since open).

        A miss decodes the cluster (zstd) and builds its descent tables, roughly 15 ms for a
        10^4-word tree; raise ``Index.open(cache_bytes=...)`` when misses dominate."""
        return self._clusters.stats()

    def cost_model(self) -> dict:
        """The budget cost model's current coefficients (``ms = a + b * postings``)."""
        a, b = self._cost.coefficients()
        return {"a_ms": a, "b_ms_per_posting": b}

    # ------------------------------------------------------------------ helpers
    def _sift(self) -> SiftExtractor:
        ex = getattr(self._local, "sift", None)
        if ex is None:
            ex = SiftExtractor(self._local_config)
            self._local.sift = ex
        return ex

    def _check_open(self) -> None:
        if self._closed:
            raise IndexClosedError("this Index is closed")

    @staticmethod
    def _distances(x: np.ndarray, mat: np.ndarray, kind: str) -> np.ndarray:
        if kind == "l1":
            return np.abs(mat - x[None, :]).sum(axis=1)
        diff = mat - x[None, :]
        return np.sqrt(np.einsum("ij,ij->i", diff, diff))

    def _resolve(self, strategy, clusters, budget_ms) -> tuple[str, int]:
        if budget_ms is not None:
            if isinstance(budget_ms, bool) or not isinstance(budget_ms, (int, float)) or not math.isfinite(budget_ms) \
                    or budget_ms <= 0:
                raise QueryError(f"budget_ms must be a positive number of milliseconds, got {budget_ms!r}")
        if clusters is not None:
            if isinstance(clusters, bool) or not isinstance(clusters, (int, np.integer)) or clusters < 1:
                raise QueryError(f"clusters must be a positive integer, got {clusters!r}")
            clusters = int(clusters)
        if strategy is None:
            # Default: search the DEFAULT_L nearest clusters; with the hybrid merge visiting more
            # clusters does not lower accuracy (benchmarks/results/method_merge.md), and l=1
            # loses the queries whose place was routed to a neighbouring cluster.
            strategy = "budget" if budget_ms is not None else ("nearest" if clusters == 1 else "l-nearest")
        if strategy not in STRATEGIES:
            raise QueryError(f"unknown strategy {strategy!r}; use one of {', '.join(STRATEGIES)}")
        k = self._n_clusters
        if strategy == "nearest":
            if clusters not in (None, 1):
                raise QueryError(f"strategy 'nearest' searches 1 cluster; got clusters={clusters} "
                                 f"(use strategy='l-nearest')")
            if budget_ms is not None:
                raise QueryError("budget_ms needs strategy='budget'")
            return strategy, 1
        if strategy == "l-nearest":
            if budget_ms is not None:
                raise QueryError("budget_ms needs strategy='budget'")
            return strategy, min(k, clusters if clusters is not None else DEFAULT_L)
        if budget_ms is None:
            raise QueryError("strategy 'budget' needs budget_ms")
        return strategy, min(k, clusters if clusters is not None else k)

    def _global_rank(self, g: np.ndarray, cluster_ids: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
        """Rank the database images of ``cluster_ids`` by global-descriptor distance."""
        idx_parts, score_parts = [], []
        for c in cluster_ids:
            s, n = self._ranges[c]
            if n == 0:
                continue
            block = np.asarray(self._image_descriptors[s:s + n], dtype=np.float32)
            d = self._distances(g, block, self._descriptor_distance)
            idx_parts.append(np.arange(s, s + n, dtype=np.int64))
            score_parts.append(-d.astype(np.float64))
        if not idx_parts:
            return np.zeros(0, np.int64), np.zeros(0, np.float64)
        idx = np.concatenate(idx_parts)
        sc = np.concatenate(score_parts)
        order = np.lexsort((idx, -sc))
        return idx[order], sc[order]

    # ------------------------------------------------------------------ query
    def query(
        self,
        image: ImageInput,
        top_k: int = 5,
        clusters: Optional[int] = None,
        budget_ms: Optional[float] = None,
        strategy: Optional[str] = None,
        tracer: Optional[QueryTracer] = None,
        *,
        metric: str = "l1",
        exclude: Optional[Iterable[int]] = None,
        where: Optional[dict] = None,
    ) -> QueryResult:
        """Answer one query.

        ``image``: a path or a numpy array (grey, BGR, BGRA; uint8, uint16 or float in
        [0, 1]; any size).  ``strategy``: ``"nearest"``, ``"l-nearest"`` (``clusters``,
        default 3) or ``"budget"`` (``budget_ms``, at most ``clusters``, default all);
        ``None`` picks ``"budget"`` when ``budget_ms`` is given, ``"nearest"`` when
        ``clusters == 1``, else ``"l-nearest"`` (so the default searches 3 clusters).  ``metric``: BoW score, ``"l1"``
        (DBoW2-style normalised L1, default) or ``"l2"``.  ``exclude``: database image
        indices never to return (e.g. the frames of the query's own video in an
        evaluation); the place vote is taken over the remaining hits.

        Raises :class:`~vforest.sdk.features.ImageError` (a ValueError) for empty,
        zero-size or undecodable input and :class:`QueryError` for bad arguments.
        """
        t_start = time.perf_counter()
        self._check_open()
        if isinstance(top_k, bool) or not isinstance(top_k, (int, np.integer)) or top_k < 1:
            raise QueryError(f"top_k must be a positive integer, got {top_k!r}")
        top_k = int(top_k)
        if metric not in METRICS:
            raise QueryError(f"unknown metric {metric!r}; use 'l1' or 'l2'")
        strategy, l_max = self._resolve(strategy, clusters, budget_ms)
        excluded = self._check_exclude(exclude)
        filt = self._compile_where(where)
        deadline = t_start + budget_ms / 1000.0 if budget_ms is not None else None

        t = {s: 0.0 for s in ("decode_resize", "cnn", "sift", "routing", "descent", "scoring", "merge")}

        # decode + resize
        t0 = time.perf_counter()
        bgr = load_image(image)
        small, scale = resize_max_side(bgr, int(self._local_config.max_side))
        t1 = time.perf_counter()
        t["decode_resize"] = (t1 - t0) * 1000.0

        # CNN global descriptor (the describer resizes to its input size itself)
        g = np.asarray(self._describer.describe(bgr), dtype=np.float32).reshape(-1)
        t2 = time.perf_counter()
        t["cnn"] = (t2 - t1) * 1000.0

        # SIFT on the already-downscaled image (so it is not resized twice)
        feats = self._sift().extract(small)
        desc = feats.descriptors
        n_kp = int(len(desc))
        t3 = time.perf_counter()
        t["sift"] = (t3 - t2) * 1000.0

        # routing
        dist = self._distances(g, self._centroids, self._route_distance)
        order = np.lexsort((np.arange(len(dist)), dist))  # ties -> lower cluster id
        if filt is not None:  # skip clusters without a matching image
            order = order[filt.cluster_any[order]]
        t4 = time.perf_counter()
        t["routing"] = (t4 - t3) * 1000.0

        visited: list[int] = []
        budget_exhausted = False
        global_reason: Optional[str] = None
        per_cluster: list[tuple[int, Any, np.ndarray, np.ndarray]] = []
        postings_total = 0

        if len(order) == 0:
            global_reason = "no database image matches the filter"
        elif n_kp == 0:
            global_reason = "no SIFT keypoints in the query image; ranked by the global descriptor only"
            visited = [int(c) for c in order[:l_max]] if strategy != "budget" else [int(order[0])]
        elif deadline is not None and time.perf_counter() >= deadline:
            budget_exhausted = True
            global_reason = (f"the {budget_ms:g} ms budget was spent before the search (CNN + SIFT); "
                             f"ranked the nearest cluster by the global descriptor only")
            visited = [int(order[0])]
        else:
            for rank, c in enumerate(order[:l_max]):
                c = int(c)
                start, count = self._ranges[c]
                est = 0.0
                if deadline is not None:
                    est = self._cost.estimate_postings(c, n_kp, count, self._n_words[c])
                    if rank > 0:
                        remaining_ms = (deadline - time.perf_counter()) * 1000.0
                        if self._cost.predict_ms(est) > remaining_ms:
                            budget_exhausted = True
                            break
                tc0 = time.perf_counter()
                cl = self._clusters.get(c)
                words = quantize(cl.tree, desc)
                word_ids, weights = bow_vector(words, cl.idf)
                tc1 = time.perf_counter()
                bitmap = filt.cluster_bitmap(start, count) if filt is not None else None
                loc, raw = score_cluster(cl, word_ids, weights, metric=metric, image_mask=bitmap)
                tc2 = time.perf_counter()
                t["descent"] += (tc1 - tc0) * 1000.0
                t["scoring"] += (tc2 - tc1) * 1000.0
                off = cl.inverted.offsets
                wid = np.asarray(word_ids, dtype=np.int64)
                touched = int((off[wid + 1] - off[wid]).sum()) if len(wid) else 0
                postings_total += touched
                visited.append(c)
                per_cluster.append((c, cl, np.asarray(loc, dtype=np.int64), np.asarray(raw, dtype=np.float64)))
                if deadline is not None:
                    self._cost.observe(c, estimated=est, actual=touched, ms=(tc2 - tc0) * 1000.0,
                                       nnz=int(off[-1]), n_words=len(off) - 1, image_count=count)
            if strategy == "budget" and len(visited) < l_max:
                budget_exhausted = True

        # merge
        t5 = time.perf_counter()
        if global_reason is None:
            cand_idx, cand_scores = self._merge(per_cluster, g)
            if len(cand_idx) == 0:
                global_reason = "no database image in the searched clusters shares a visual word with the query; " \
                                "ranked by the global descriptor only"
        if global_reason is not None:
            cand_idx, cand_scores = self._global_rank(g, visited)
        if filt is not None and len(cand_idx):
            keep = filt.image_mask[cand_idx]
            cand_idx, cand_scores = cand_idx[keep], cand_scores[keep]
        if excluded is not None and len(cand_idx):
            keep = ~np.isin(cand_idx, excluded)
            cand_idx, cand_scores = cand_idx[keep], cand_scores[keep]
        hits, place, confidence, votes = self._hits_and_vote(cand_idx, cand_scores, top_k)
        ph = self.hierarchy
        levels = ph.estimate(votes, filt.level_priors if filt is not None else None) if ph is not None else ()
        t6 = time.perf_counter()
        t["merge"] = (t6 - t5) * 1000.0
        t["total"] = (t6 - t_start) * 1000.0

        result = QueryResult(
            hits=hits,
            place=place,
            confidence=confidence,
            clusters_visited=tuple(visited),
            budget_exhausted=budget_exhausted,
            used_global_only=global_reason is not None,
            global_only_reason=global_reason,
            timings=StageTimings(**t),
            strategy=strategy,
            metric=metric,
            n_keypoints=n_kp,
            budget_ms=float(budget_ms) if budget_ms is not None else None,
            postings_touched=postings_total,
            votes=votes,
            levels=levels,
        )
        if tracer is not None:
            keypoints = feats.keypoints
            if scale != 1.0 and len(keypoints):  # extracted on the downscaled image: back to original pixels
                keypoints = keypoints.copy()
                keypoints[:, :3] /= scale
            tracer.log_query(bgr, result, keypoints=keypoints, centroid_similarity=(-dist).astype(np.float32),
                             index=self)
        return result

    def _check_exclude(self, exclude) -> Optional[np.ndarray]:
        if exclude is None:
            return None
        try:
            arr = np.fromiter((int(i) for i in exclude), dtype=np.int64)
        except (TypeError, ValueError):
            raise QueryError("exclude must be an iterable of database image indices") from None
        if arr.size and (arr.min() < 0 or arr.max() >= self._bundle.n_images):
            raise QueryError(f"exclude holds image indices outside [0, {self._bundle.n_images})")
        return np.unique(arr)

    def _merge(self, per_cluster, g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per-cluster (cluster, ClusterIndex, local idx, raw scores) -> global idx, merged scores, best first.

        Uses :func:`vforest.sdk.scoring.merge_candidates` in its default mode.
        """
        if not per_cluster:
            return np.zeros(0, np.int64), np.zeros(0, np.float64)
        entries = [(c, int(cl.image_start) + loc, raw) for c, cl, loc, raw in per_cluster]
        info = {c: cl for c, cl, _, _ in per_cluster}
        idx, sc = merge_candidates(entries, clusters_info=info, query_global_desc=g,
                                   image_descriptors=self._image_descriptors)
        idx = np.asarray(idx, dtype=np.int64)
        sc = np.asarray(sc, dtype=np.float64)
        order = np.lexsort((idx, -sc))  # deterministic: score desc, then image index
        return idx[order], sc[order]

    def _hits_and_vote(self, idx: np.ndarray, scores: np.ndarray, top_k: int):
        n = min(top_k, len(idx))
        hits = []
        for r in range(n):
            i = int(idx[r])
            rec = self._bundle.image(i)
            pos = tuple(float(v) for v in rec.position) if rec.position is not None else None
            hits.append(Hit(rank=r + 1, image_index=i, image_id=rec.image_id, place=rec.place,
                            score=float(scores[r]), cluster=int(rec.cluster), position=pos,
                            heading=None if rec.heading is None else float(rec.heading), source=rec.source))
        if not hits:
            return (), None, 0.0, {}
        # Score-weighted vote: weights are the hits' margins over the first candidate that
        # did not make the list (or below the last hit), so only relative scores matter.
        s = scores[:n]
        if len(scores) > n:
            floor = float(scores[n])
        else:
            spread = float(s[0] - s[-1])
            floor = float(s[-1]) - max(spread, 1e-6) * 0.1 - 1e-9
        w = np.maximum(s - floor, 0.0) + 1e-12
        votes: dict[str, float] = defaultdict(float)
        first_seen: dict[str, int] = {}
        for h, wi in zip(hits, w):
            votes[h.place] += float(wi)
            first_seen.setdefault(h.place, h.rank)
        total = sum(votes.values())
        ranked = sorted(votes.items(), key=lambda kv: (-kv[1], first_seen[kv[0]]))
        shares = {p: v / total for p, v in ranked}
        place, conf = ranked[0][0], shares[ranked[0][0]]
        return tuple(hits), place, float(min(max(conf, 0.0), 1.0)), shares

    def query_batch(self, images: Iterable[ImageInput], *, workers: int = 1, **kw) -> list[QueryResult]:
        """Query several images (same keyword arguments as :meth:`query`).

        ``workers > 1`` runs them on a thread pool (results in input order).
        """
        images = list(images)
        if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
            raise QueryError(f"workers must be a positive integer, got {workers!r}")
        if workers == 1 or len(images) <= 1:
            return [self.query(im, **kw) for im in images]
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(max_workers=int(workers)) as pool:
            return list(pool.map(lambda im: self.query(im, **kw), images))
