"""The on-device runtime: open a bundle, answer "where am I?" for an image.

One query is ``search(describe(image))``, in stages (types in :mod:`vforest.sdk.query`)::

    describe  image -> QueryFeatures      decode, CNN global descriptor, local features
    route     QueryFeatures -> Route      clusters ranked: by their best images (CNN + local aggregate,
                                          fused by evidence; format >= 1.2) or by centroid distance
    visit     Route -> ClusterSearch      per visited cluster: descend its vocabulary tree
                                          (decoding the cluster on a cache miss), score its
                                          inverted file; the Budget decides how many fit, and
                                          "auto" stops once the answer so far (merge, verify,
                                          answer) is verified with a calibrated confidence
                                          of at least ``stop_confidence``
    merge     ClusterSearch -> Candidates the hybrid merge (sdk/scoring.py); the global
                                          descriptor alone when BoW cannot rank
    verify    Candidates -> Verification  the top-N candidates' shared-word matches, fitted by USAC
    answer    Candidates -> QueryResult   top hits and the place vote (fused with the verification)

Stage timings (:class:`~vforest.sdk.result.StageTimings`) come from one Stopwatch.

Thread safety: one :class:`Index` may be used from many threads at once.  The ONNX session is
thread-safe, each thread gets its own local-feature extractor, the cluster cache is locked, and
the only state a query mutates, the budget's cost model, is locked and decides only how many
clusters a budgeted query visits; so concurrent queries without ``budget_ms`` give the same
answers as serial ones.
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
import os
import threading
import time
from collections import OrderedDict, defaultdict
from typing import Any, Iterable, Mapping, Optional, Protocol, runtime_checkable

import numpy as np

from vforest.format.errors import BundleClosedError
from vforest.format.layout import honours_exif_orientation
from vforest.sdk.budget import Budget, CostModel
from vforest.sdk.cnn import CnnError, GlobalDescriber, ModelMismatchError, check_threads
from vforest.sdk.features import ImageError, ImageInput, make_extractor, prepare_image
from vforest.sdk.query import (
    DEFAULT_STOP_CONFIDENCE,
    Candidates,
    ClusterHits,
    ClusterSearch,
    OptionsError,
    QueryFeatures,
    Route,
    SearchOptions,
    Stopwatch,
    real_number,
    shown,
)
from vforest.sdk.fusion import CONFIDENCE_FEATURES, FusionModel, evidence_of, fuse
from vforest.sdk.result import Hit, QueryResult, StageTimings
from vforest.sdk.verify import (
    GEOMETRY_CACHE_BYTES,
    BundleGeometry,
    Verification,
    VerifyConfig,
    VerifyMemo,
    VerifyQuery,
    verify,
)
from vforest.sdk.routing import ImageRouter, auto_visit_count, distances_to, kth_best, nearest_first
from vforest.sdk.scoring import DEFAULT_GLOBAL_WEIGHT, global_similarity, hybrid_merge
from vforest.sdk.vocabulary import bow_vector, prepare_tree, quantize, score_cluster

__all__ = [
    "Index",
    "QueryTracer",
    "IndexError_",
    "MissingModelError",
    "ModelMismatchError",
    "QueryError",
    "IndexClosedError",
    "METRICS",
]

METRICS = ("l1", "l2")


class IndexError_(ValueError):
    """Base class of the runtime's own errors (named with a trailing underscore so it
    does not shadow the builtin ``IndexError``)."""


class MissingModelError(IndexError_):
    """The bundle embeds no ONNX model and no ``model_path`` was given (or it is unreadable)."""


class QueryError(IndexError_):
    """Invalid query arguments (top_k, visit, budget_ms, metric, exclude, ...)."""


class IndexClosedError(IndexError_):
    """The index was closed."""


@runtime_checkable
class QueryTracer(Protocol):
    """What :meth:`Index.query` calls when given ``tracer=``; `vforest.viewer.QueryTracer`
    implements it (writing a Rerun recording).

    ``log_query`` is called once per query, after the result is complete, from the
    querying thread, with:

    * ``image_bgr`` — the decoded 8-bit BGR query image (a JPEG maybe decoded at 1/2 to 1/8 size, SPEC.md §3.8);
    * ``result`` — the :class:`QueryResult` returned to the caller;
    * ``keypoints`` — ``(n, 4)`` float32 local-feature keypoints (x, y, size, angle) in the
      pixels of ``image_bgr`` (``n`` may be 0);
    * ``centroid_similarity`` — ``(k,)`` float32, each cluster's routing score in cluster order (higher =
      closer): the negated distance to its centroid, or with the "images" router its best image's fused
      score (``Route.scores``);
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


def _file_path(name: str, value) -> str:
    try:
        return os.fsdecode(value)
    except TypeError:
        raise QueryError(f"{name} must be a file path (str, bytes or os.PathLike), got {type(value).__name__}") from None


class _ClosedPart:
    """What a closed Index holds in place of its released parts: any use says the index is closed."""

    def __getattr__(self, name):
        raise IndexClosedError("this Index is closed")

    def __getitem__(self, key):
        raise IndexClosedError("this Index is closed")


def _closed_is_index_error(method):
    """A query racing :meth:`Index.close` meets the closed bundle or a released part: say the index closed."""

    @functools.wraps(method)
    def wrapper(self, *args, **kwargs):
        try:
            return method(self, *args, **kwargs)
        except BundleClosedError:
            if self._closed:
                raise IndexClosedError("this Index was closed during the call") from None
            raise

    return wrapper


def _check_tracer(tracer) -> None:
    if tracer is not None and not isinstance(tracer, QueryTracer):
        raise QueryError(f"tracer must be a QueryTracer (e.g. vforest.viewer.QueryTracer), got {type(tracer).__name__}")


def _cluster_nbytes(cl) -> int:
    t, inv = cl.tree, cl.inverted
    arrays = [cl.idf, inv.offsets, inv.images, inv.weights, cl.image_norms_l1, cl.image_norms_l2]
    g = cl.guests
    if g is not None:
        arrays += [g.images, g.inverted.offsets, g.inverted.images, g.inverted.weights, g.image_norms_l1, g.image_norms_l2]
    return int(sum(np.asarray(a).nbytes for a in arrays) + t.nbytes)


def _narrow_postings(inv, n_images: int):
    """The inverted file with int32 offsets and, for at most 65,536 images, uint16 image slots (the reader checked
    every slot is below ``n_images``): a third fewer cached bytes; scoring widens them to int64 again, so scores do
    not change (benchmarks/results/postings_narrow.md)."""
    off, img = inv.offsets, inv.images
    if off.size and int(off[-1]) < 2**31 and off.dtype != np.int32:
        off = off.astype(np.int32)
    if int(n_images) <= 1 << 16 and img.dtype != np.uint16:
        img = img.astype(np.uint16)
    return dataclasses.replace(inv, offsets=off, images=img)


def _guest_view(cl):
    """A cluster's guests as a :class:`ClusterIndex` of their own: the host's tree and idf, the guests' postings
    and norms (guest-local indices), so :func:`score_cluster` scores them exactly as it scores members."""
    g = cl.guests
    return dataclasses.replace(cl, inverted=g.inverted, image_start=0, image_count=g.count, image_norms_l1=g.image_norms_l1,
                               image_norms_l2=g.image_norms_l2, geometry=None, guests=None)


@dataclasses.dataclass(frozen=True)
class _AnswerOptions:
    """How stages 5-6 run: the verification settings, whether to fuse, and the abstention threshold."""

    config: VerifyConfig
    fuse: bool
    min_confidence: Optional[float]
    stop_confidence: float = DEFAULT_STOP_CONFIDENCE  # "auto" visiting stops once a verified answer reaches it


_SPENT_BEFORE_VERIFICATION = "ms budget was spent before verification"


def answer_verified(verification: Verification, place_of, place: str, min_inliers: int) -> bool:
    """Whether some checked candidate of ``place`` (``place_of(image_index)``) has at least ``min_inliers``: over
    every candidate verification checked, not only the ``top_k`` hits returned, so that ``top_k`` never changes
    whether an answer is verified (nor, through "auto"'s stop, which clusters are visited)."""
    best = max((h.inliers for h in verification.hits if place_of(int(h.image_index)) == place), default=None)
    return best is not None and best >= int(min_inliers)


def _verification_cut(verification: Optional[Verification], why_not: Optional[str]) -> bool:
    """The budget stopped verification short: before it began, or before it checked every candidate."""
    if verification is not None:
        return bool(verification.budget_exhausted)
    return why_not is not None and why_not.endswith(_SPENT_BEFORE_VERIFICATION)


@dataclasses.dataclass(frozen=True)
class _Decision:
    """Stage 6 before abstention: the hits, the place they vote for, its confidence, whether it is verified."""

    hits: tuple
    place: Optional[str]
    confidence: float
    votes: dict
    calibrated: bool
    verified: Optional[bool]
    confidence_features: dict = dataclasses.field(default_factory=dict)


class _ClusterCache:
    """Keeps the clusters of recent queries ready to search (LRU, byte-capped).

    An entry is the decoded :class:`ClusterIndex` with its tree replaced by a
    :class:`~vforest.sdk.vocabulary.PreparedTree`, so nothing holds the decoded float16
    centres and a float32 copy of them at once.  The layout is chosen once, at open: the fast
    float32 child blocks when every cluster fits under the cap that way (a flat bundle, a small
    forest), else the compact float16 layout, which holds about twice the clusters in the same
    bytes for a slightly slower descent (same words either way).  Its postings are narrowed
    copies (:func:`_narrow_postings`); the other arrays are the reader's (shared, read-only);
    nothing is mutated after insertion.  Thread-safe: a lock
    guards the dict; two threads missing the same cluster at once both prepare it and the first
    insert wins.
    """

    def __init__(self, bundle, cap_bytes: int):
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
            wide += int(info.decoded_bytes) + int(info.n_nodes) * dim * 2
        self.compact = wide > self.cap

    def get(self, c: int):
        with self._lock:
            hit = self._d.get(c)
            if hit is not None:
                self._d.move_to_end(c)
                self.hits += 1
                return hit[0]
            self.misses += 1
        cl = self._prepare(self._bundle.cluster(c))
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

    def _prepare(self, cl):
        """A decoded cluster as it is cached: its tree replaced by the descent tables, its postings narrowed."""
        g = cl.guests
        return dataclasses.replace(cl, tree=prepare_tree(cl.tree, compact=self.compact),
                                   inverted=_narrow_postings(cl.inverted, cl.image_count),
                                   guests=None if g is None else dataclasses.replace(g, inverted=_narrow_postings(g.inverted, g.count)))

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
        self._cnn_input = bundle.global_config.cnn_input
        self._exif_orientation = honours_exif_orientation(bundle.header.version)  # format 1.7
        self._image_descriptors = bundle.image_descriptors
        # Per-cluster facts known without decoding anything.
        infos = [bundle.cluster_info(c) for c in range(self._n_clusters)]
        self._ranges = [(int(i.image_start), int(i.image_count)) for i in infos]
        self._sizes = [(int(i.nnz), int(i.n_words)) for i in infos]  # postings, words: for the budget
        self._cost = CostModel()
        self._clusters = _ClusterCache(bundle, cache_bytes)
        # Geometric verification and fitted fusion (format >= 1.1 bundles; older ones answer without them)
        # verification's decoded geometric records: their own LRU, at most GEOMETRY_CACHE_BYTES and never over the cap
        self._geometry = BundleGeometry(bundle, cache_bytes=min(GEOMETRY_CACHE_BYTES, cache_bytes)) if bundle.has_geometry else None
        vm = bundle.verification
        self._verify_config = (VerifyConfig(top_n=int(vm.top_n), model=vm.geometric_model, threshold_px=float(vm.threshold_px))
                               if vm is not None else VerifyConfig())
        self._fusion, self._fusion_reason = FusionModel.from_verification(vm)
        self._router_lock = threading.Lock()
        self._global_lock = threading.Lock()
        self._global_rows: Any = None  # (float32 image descriptors, their norms), made on first query
        self._routing: Any = None  # (Routing or None, ImageRouter or None), read on first query (opening stays O(1))
        self._levels_lock = threading.Lock()
        self._hierarchy: Any = None  # PlaceHierarchy, built on first use (opening stays O(1))
        self._filters: Any = None  # FilterCompiler (where=), likewise

    # ------------------------------------------------------------------ opening
    @classmethod
    def open(
        cls,
        path: str | os.PathLike,
        *,
        model_path: str | os.PathLike | None = None,
        threads: int = 2,
        cache_bytes: int = 64 << 20,
        trusted_keys=None,
        verify_checksums: bool = True,
    ) -> "Index":
        """Open a bundle (memory-mapped) and load its CNN.

        ``verify_checksums``: check every section's CRC-32 now, one read of the whole file, so a damaged
        bundle is refused here and not by the first query that touches the damage; ``False`` leaves each
        section's check to its first use, and opening then reads O(1) of the file.

        ``trusted_keys`` (Ed25519 public keys: paths, PEM/raw bytes or key objects; needs
        ``vforest[sign]``): refuse the bundle unless ``<path>.sig`` signs it with one of them
        (:mod:`vforest.format.signing`; hashes the whole file once).

        The ONNX model is the one embedded in the bundle, or ``model_path`` when given
        (for bundles built with ``--no-embed-model``).  Its sha256 must equal the
        bundle's ``model.onnx_sha256`` (else :class:`ModelMismatchError`).  ``threads``
        is the onnxruntime intra-op thread count; ``cache_bytes`` caps the bytes of decoded
        clusters the index keeps between queries (least recently used first out; a cluster
        larger than the cap is decoded for each query that visits it and not kept), and
        separately the decoded geometric records verification keeps (at most
        ``min(cache_bytes, GEOMETRY_CACHE_BYTES)``, 32 MiB).
        """
        try:
            check_threads(threads)  # before any file is read
        except CnnError as exc:
            raise QueryError(str(exc)) from None
        from vforest.format import open_bundle

        path = _file_path("path", path)
        if model_path is not None:
            model_path = _file_path("model_path", model_path)
        if isinstance(cache_bytes, bool) or not isinstance(cache_bytes, int) or cache_bytes < 0:
            raise QueryError(f"cache_bytes must be a non-negative integer, got {cache_bytes!r}")
        # The index's cluster cache is the only one: the reader keeps no decoded arrays of its own.
        if not isinstance(verify_checksums, (bool, np.bool_)):
            raise QueryError(f"verify_checksums must be True or False, got {shown(verify_checksums)}")
        bundle = open_bundle(path, cache_bytes=0)
        try:
            # after open_bundle's header checksum (header, metadata, section table), before the sections' CRCs:
            # a signature says more about a changed section byte than its checksum
            if trusted_keys is not None:
                from vforest.format.signing import verify_bundle

                verify_bundle(bundle, trusted_keys)
            if verify_checksums:
                bundle.verify_checksums()
            onnx_bytes, source = cls._model_bytes(bundle, model_path, path)
            try:  # the describer checks the model's sha256 against the bundle's (once)
                describer = GlobalDescriber(onnx_bytes, bundle.model, bundle.global_config, threads=threads)
            except ModelMismatchError as exc:
                if "sha256" not in str(exc):
                    raise
                raise ModelMismatchError(
                    f"the ONNX model {source} is not the model this bundle was built with ({exc}); its global "
                    f"descriptors would not be comparable. Pass the bundle's own model (--model / model_path) "
                    f"or rebuild the bundle."
                ) from None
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
        """Release the CNN session, the decoded clusters, the descriptor tables and (when the index opened it)
        the bundle's memory map.  A query still running in another thread ends with :class:`IndexClosedError`;
        arrays it already holds stay valid until it drops them."""
        if self._closed:
            return
        self._closed = True
        closed = _ClosedPart()
        self._describer, self._clusters, self._geometry = closed, closed, closed
        self._image_descriptors, self._centroids, self._global_rows, self._routing = closed, closed, None, None
        self._hierarchy, self._filters = None, None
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
        """``where=`` -> a compiled :class:`~vforest.sdk.filters.ImageFilter` (None = no filter)."""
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
        """The cluster cache: ``bytes`` held, ``cap``, ``entries``, ``hits``, ``misses`` (since open), and
        ``compact_trees`` (whether cached trees use the compact float16 descent layout, chosen at open).

        A miss decodes the cluster (zstd) and builds its descent tables, far slower than a hit (misses
        against search times: benchmarks/results/postings_narrow.md); raise ``Index.open(cache_bytes=...)``
        when misses dominate."""
        return self._clusters.stats()

    def cost_model(self) -> dict:
        """The budget cost model's current coefficients (``ms = a + b * postings``)."""
        a, b = self._cost.coefficients()
        return {"a_ms": a, "b_ms_per_posting": b}

    # ------------------------------------------------------------------ query
    @_closed_is_index_error
    def query(self, image: ImageInput, *, top_k: int = 5, visit: Optional[int] = None,
              budget_ms: Optional[float] = None, metric: str = "l1", exclude: Optional[Iterable[int]] = None,
              global_weight: Optional[float] = None, verify: Optional[int] = None,
              min_confidence: Optional[float] = None, tracer: Optional[QueryTracer] = None,
              where: Optional[Mapping] = None, stop_confidence: Optional[float] = None) -> QueryResult:
        """Answer one query: ``search(describe(image), ...)``.

        ``image``: a path or a numpy array (grey, BGR, BGRA; uint8, uint16 or float in [0, 1]; any
        size).  ``visit``: clusters searched, best first: a number, or ``"auto"`` (the default on
        bundles with fitted routing, format >= 1.2: the bundle's fitted auto rule decides, and
        ``result.visit_reason`` says why; older bundles default to 3, or with ``budget_ms`` as many as
        fit).  ``budget_ms`` caps every choice.  ``budget_ms``: a deadline counted from the call; the
        search and verification stop at it with the best ranking found so far (``budget_exhausted``).
        Decoding, the CNN and the local features cannot be cut short, so a deadline shorter than
        they take is passed.  ``metric``: BoW
        score, ``"l1"`` (DBoW2-style normalised L1) or ``"l2"``.  ``exclude``: database image
        indices never to return; the place vote is taken over the remaining hits.
        ``global_weight``: weight of the global descriptor in the merge (default 0.75; 0 = BoW
        alone).  ``verify``: candidates verified geometrically, in rank order, within the budget
        (it replaces ``VerificationModel.top_n``, the bundle's fitted top-N and the default, for this
        query; 0 turns verification off).  ``min_confidence``: answer
        ``place=None`` ("not sure", with ``not_sure_reason``) when the confidence is below it.
        ``stop_confidence``: "auto" visiting stops before its last cluster once the answer is verified
        with a calibrated confidence at least this, and visits one cluster more when nothing is verified
        (default ``DEFAULT_STOP_CONFIDENCE``; 1.0: the route's own count, verification does not steer).
        ``tracer``: a :class:`QueryTracer` to record the query.
        ``where``: only images whose place levels match, e.g. ``{"deck": "4"}``, ``{"deck": ["4", "5"]}``
        or a prior per value ``{"deck": {"4": 0.7, "5": 0.3}}`` (:mod:`vforest.sdk.filters`; bundles built
        with ``--levels``).

        Raises :class:`~vforest.sdk.features.ImageError` (a ValueError) for empty, zero-size or
        undecodable input and :class:`QueryError` for bad arguments.
        """
        options = self._options(top_k=top_k, visit=visit, budget_ms=budget_ms, metric=metric, exclude=exclude,
                                global_weight=global_weight)
        answer = self._answer_options(verify, min_confidence, None, True, stop_confidence)
        filt = self._compile_where(where)
        _check_tracer(tracer)
        return self._search(self.describe(image), options, tracer, answer, filt)

    @_closed_is_index_error
    def describe(self, image: ImageInput) -> QueryFeatures:
        """Stage 1: decode the image, its CNN global descriptor and its local features."""
        self._check_open()
        watch = Stopwatch()
        with watch.stage("decode_resize"):  # exactly as the builder did (SPEC.md §3.8)
            img = prepare_image(image, int(self._local_config.max_side), self._cnn_input,
                                exif_orientation=self._exif_orientation)
        with watch.stage("cnn"):  # the describer resizes to its input size itself
            g = np.asarray(self._describer.describe(img.cnn_image), dtype=np.float32).reshape(-1)
        with watch.stage("local_features"):
            local = self._extractor().extract(img.feature_image)
        return QueryFeatures(image_bgr=img.frame, global_descriptor=g, keypoints=local.keypoints,
                             descriptors=local.descriptors, scale=img.scale, timings=dict(watch.ms),
                             started=watch.started)

    @_closed_is_index_error
    def search(self, features: QueryFeatures, *, top_k: int = 5, visit: Optional[int] = None,
               budget_ms: Optional[float] = None, metric: str = "l1", exclude: Optional[Iterable[int]] = None,
               global_weight: Optional[float] = None, verify: Optional[int] = None,
               min_confidence: Optional[float] = None, tracer: Optional[QueryTracer] = None,
               verify_config: Optional[VerifyConfig] = None, fuse: bool = True,
               where: Optional[Mapping] = None, stop_confidence: Optional[float] = None) -> QueryResult:
        """Stages 2-6 for features from :meth:`describe` (same keywords as :meth:`query`).

        ``verify_config`` replaces the bundle's verification settings (``verify`` still sets its ``top_n``);
        ``fuse=False`` keeps the merged order and vote (the builder's self-test uses both).

        ``budget_ms`` counts from when :meth:`describe` began, so describing and searching are one
        budget.  The same features may be searched many times (e.g. with another ``visit``).
        """
        if not isinstance(features, QueryFeatures):
            raise QueryError(f"search() takes the QueryFeatures of Index.describe(), got {type(features).__name__}")
        options = self._options(top_k=top_k, visit=visit, budget_ms=budget_ms, metric=metric, exclude=exclude,
                                global_weight=global_weight)
        answer = self._answer_options(verify, min_confidence, verify_config, fuse, stop_confidence)
        _check_tracer(tracer)
        return self._search(features, options, tracer, answer, self._compile_where(where))

    def _answer_options(self, verify_n, min_confidence, config: Optional[VerifyConfig], fuse_on: bool,
                        stop_confidence=None) -> "_AnswerOptions":
        if config is not None and not isinstance(config, VerifyConfig):
            raise QueryError(f"verify_config must be a VerifyConfig, got {type(config).__name__}")
        if not isinstance(fuse_on, (bool, np.bool_)):
            raise QueryError(f"fuse must be True or False, got {fuse_on!r}")
        cfg = config if config is not None else self._verify_config
        if verify_n is not None:
            if isinstance(verify_n, bool) or not isinstance(verify_n, (int, np.integer)) or verify_n < 0:
                raise QueryError(f"verify must be an integer >= 0 (candidates to verify), got {shown(verify_n)}")
            cfg = dataclasses.replace(cfg, top_n=int(verify_n))
        try:
            cfg.validate()
        except ValueError as exc:
            raise QueryError(str(exc)) from None
        if min_confidence is not None:
            m = real_number(min_confidence)
            if m is None or not 0.0 <= m <= 1.0:
                raise QueryError(f"min_confidence must be a number in [0, 1], got {shown(min_confidence)}")
            min_confidence = m
        if stop_confidence is None:
            stop_confidence = DEFAULT_STOP_CONFIDENCE
        else:
            c = real_number(stop_confidence)
            if c is None or not 0.0 < c <= 1.0:
                raise QueryError(f"stop_confidence must be a number in (0, 1], got {shown(stop_confidence)}")
            stop_confidence = c
        return _AnswerOptions(cfg, bool(fuse_on), min_confidence, float(stop_confidence))

    def _options(self, **kw) -> SearchOptions:
        try:
            return SearchOptions.checked(n_images=self._n_images, **kw)
        except OptionsError as exc:
            raise QueryError(str(exc)) from None

    def _search(self, features: QueryFeatures, options: SearchOptions, tracer, answer: "_AnswerOptions",
                filt=None) -> QueryResult:
        self._check_open()
        self._check_features(features)
        watch = Stopwatch()
        budget = Budget(options.budget_ms, features.started, self._cost)
        with watch.stage("routing"):
            route = self._route(features, filt, options.exclude)
        memo = VerifyMemo()  # shared by the stop checks and stage 5
        settled: list = []  # the stop check that ended the visit: (clusters, candidates, verification, why_not, decision)

        def verified_enough(partial: ClusterSearch, beyond: bool) -> Optional[str]:
            """After each "auto" cluster but the last: stages 4-6 on what was searched so far.  Within the
            route's own count it stops on a verified, confident answer; ``beyond`` it, on any verified one."""
            with watch.stage("merge"):
                cands = self._merge(features, partial, options, filt)
            with watch.stage("verify"):
                ver, why = self._verify(features, partial, cands, answer.config, budget, memo)
            with watch.stage("merge"):
                decision = self._decide(features, cands, ver, options, answer)
            if beyond and decision.verified:
                reason = "stopped: the answer was verified"
            elif decision.verified and decision.calibrated and decision.confidence >= answer.stop_confidence:
                reason = (f"stopped: the answer was verified at confidence {decision.confidence:.2f} "
                          f">= stop_confidence {answer.stop_confidence:.2f}")
            else:
                return None
            settled.append((len(partial.visited), cands, ver, why, decision))
            return reason

        until = verified_enough if self._stops_when_verified(features, route, options, answer) else None
        search = self._visit(features, route, options, budget, watch, filt, until)
        if settled and settled[-1][0] == len(search.visited):
            _, candidates, verification, why_not, decision = settled[-1]
        else:
            with watch.stage("merge"):
                candidates = self._merge(features, search, options, filt)
            with watch.stage("verify"):
                verification, why_not = self._verify(features, search, candidates, answer.config, budget, memo)
            decision = None
        result = self._answer(features, search, candidates, options, watch, verification, why_not, answer, filt,
                              decision)
        if tracer is not None and features.image_bgr is not None:
            tracer.log_query(features.image_bgr, result, keypoints=features.keypoints_in_original(),
                             centroid_similarity=route.scores, index=self)
        return result

    @property
    def routing(self):
        """The bundle's fitted :class:`~vforest.format.model.Routing` (format >= 1.2), or None."""
        return self._router_state()[0]

    def _router_state(self):
        if self._routing is None:
            with self._router_lock:
                if self._routing is None:
                    routing = getattr(self._bundle, "routing", None)
                    router = None
                    if routing is not None and routing.router == "images":
                        starts = np.array([s for s, _ in self._ranges] + [self._n_images], np.int64)
                        kind = "l1" if self._descriptor_distance == "l1" else "l2"
                        signals = [(self._global_table()[0], kind)]
                        if routing.aggregate is not None:
                            signals.append((routing.aggregate.image_descriptors, "cos"))
                        router = ImageRouter(starts, signals)
                    self._routing = (routing, router)
        return self._routing

    def _global_table(self) -> tuple[np.ndarray, np.ndarray]:
        """The image descriptors as float32 and their L2 norms, converted once (n x (dim + 1) x 4 bytes): the
        merge, the fusion and the images router read them on every query, and float16 rows would be converted
        each time."""
        if self._global_rows is None:
            with self._global_lock:
                if self._global_rows is None:
                    rows = np.ascontiguousarray(np.asarray(self._image_descriptors, np.float32))
                    self._global_rows = (rows, np.linalg.norm(rows, axis=1))
        return self._global_rows

    def _route(self, features: QueryFeatures, filt=None, exclude: Optional[np.ndarray] = None) -> Route:
        """Stage 2: the clusters to visit, best first, and how many "auto" visiting takes.

        Without fitted routing: nearest centroid first.  With the "images" router: clusters in the order of
        their best image under the evidence-fused CNN and local-aggregate similarities (excluded and
        filtered-out images do not count).  A filter keeps only clusters holding a match."""
        routing, router = self._router_state()
        if router is None:
            d = distances_to(features.global_descriptor[None], self._centroids, self._route_distance)[0]
            order = nearest_first(d)
            scores = (-d).astype(np.float32)
        else:
            queries = [features.global_descriptor, None]
            if routing.aggregate is not None and features.n_keypoints:
                from vforest.sdk.aggregate import aggregate

                queries[1] = aggregate(routing.aggregate, features.descriptors, self._local_config.descriptor_layout)
            mask = None
            if filt is not None or (exclude is not None and len(exclude)):
                mask = np.ones(self._n_images, bool) if filt is None else filt.image_mask.copy()
                if exclude is not None:
                    mask[exclude] = False
            routed = router.route(queries[:router.n_signals], mask)
            scores, order = routed.cluster_scores, routed.order
        if filt is not None:
            order = order[filt.cluster_any[order]]
        if router is None:
            return Route(order=order, scores=scores)
        n_auto = auto_visit_count(scores[order], kth_best(routed.image_scores, routing.auto_images), routing.auto_max_visit)
        if routing.auto_images >= self._n_images:  # the build had nothing to fit the auto rule on (SPEC.md §3.5)
            why = (f"auto: the {n_auto} nearest cluster(s) (no fitted auto rule: the build had no held-out frame "
                   f"with another image of its place)")
        else:
            why = (f"auto: the {n_auto} cluster(s) holding the {routing.auto_images} best-ranked images "
                   f"(fitted; at most {routing.auto_max_visit})")
        return Route(order=order, scores=scores, router=routing.router, auto_visit=n_auto, auto_reason=why,
                     auto_max_visit=routing.auto_max_visit)

    def _stops_when_verified(self, features: QueryFeatures, route: Route, options: SearchOptions,
                             answer: "_AnswerOptions") -> bool:
        """Whether "auto" visiting is driven by verification: answers are verified and calibrated (fused
        with the bundle's fitted model) and there is more than one cluster it could visit."""
        return (not isinstance(options.visit, int) and route.auto_visit is not None and route.auto_max_visit > 1
                and answer.stop_confidence < 1.0 and answer.fuse and self._fusion is not None
                and self._geometry is not None and answer.config.top_n > 0 and features.n_keypoints > 0)

    def _visit(self, features: QueryFeatures, route: Route, options: SearchOptions, budget: Budget,
               watch: Stopwatch, filt=None, until=None) -> ClusterSearch:
        """Stage 3: descend and score the nearest clusters, as many as ``visit`` and the budget allow.

        ``until(search so far, beyond)``: called after each cluster but the last; a reason it returns ends
        the visit there.  With it, "auto" may visit one cluster past the route's own count (``beyond`` is
        then true; never more than ``auto_max_visit``) when no answer is verified."""
        limit = options.visit_limit(self._n_clusters, route.auto_visit)
        base = limit
        if until is not None:
            limit = max(limit, min(route.auto_max_visit, limit + 1, self._n_clusters))
        nearest = tuple(int(c) for c in route.order[:limit])
        if self._n_clusters == 1:
            why = "a flat bundle: its one cluster"
        elif isinstance(options.visit, int):
            why = f"visit={options.visit}"
        elif route.auto_visit is not None:
            why = route.auto_reason
        else:
            why = ("this bundle has no fitted auto visiting (format < 1.2, or router 'centroids'): "
                   + ("as many clusters as the budget allows" if options.budget_ms is not None and options.visit is None
                      else f"the default {limit} nearest clusters"))
        if not nearest:
            excluding = options.exclude is not None and len(options.exclude) > 0
            left = "the filter and exclude leave" if filt is not None and excluding else (
                "the filter leaves" if filt is not None else "exclude leaves")
            return ClusterSearch((), (), global_only_reason=f"{left} no database image to search", visit_reason=why)
        if features.n_keypoints == 0:
            return ClusterSearch((), nearest if not budget.limited else nearest[:1], global_only_reason=(
                "no keypoints in the query image; ranked by the global descriptor only"), visit_reason=why)
        if budget.expired():
            return ClusterSearch((), nearest[:1], budget_exhausted=True, global_only_reason=(
                f"the {options.budget_ms:g} ms budget was spent before the search (CNN + local features); "
                f"ranked the nearest cluster by the global descriptor only"), visit_reason=why + "; budget spent")
        visited: list[ClusterHits] = []
        for rank, c in enumerate(nearest):
            count = self._ranges[c][1]
            fits, estimated = budget.admits_cluster(rank, c, features.n_keypoints, count)
            if not fits:
                break
            t0 = time.perf_counter()
            hits = self._search_cluster(c, features.descriptors, options.metric, watch, filt)
            nnz, n_words = self._sizes[c]
            budget.observe_cluster(c, estimated=estimated, actual=hits.postings, ms=(time.perf_counter() - t0) * 1000.0,
                                   nnz=nnz, n_words=n_words, image_count=count)
            visited.append(hits)
            if until is not None and len(visited) < len(nearest):
                stop = until(ClusterSearch(tuple(visited), tuple(h.cluster for h in visited), visit_reason=why),
                             len(visited) >= base)
                if stop:
                    return ClusterSearch(tuple(visited), tuple(h.cluster for h in visited),
                                         visit_reason=f"{why}; {stop} after {len(visited)} of {len(nearest)}")
        if until is not None and len(visited) > base:
            why += f"; no answer was verified in the first {base}, so it went on to {len(visited)}"
        short = budget.limited and len(visited) < len(nearest)
        if short:
            why += f"; the {options.budget_ms:g} ms budget allowed {len(visited)} of {len(nearest)}"
        return ClusterSearch(tuple(visited), tuple(h.cluster for h in visited), budget_exhausted=short, visit_reason=why)

    def _search_cluster(self, c: int, descriptors: np.ndarray, metric: str, watch: Stopwatch,
                        filt=None) -> ClusterHits:
        """One cluster: the query's words in its tree, then its inverted file's scores (a filter's
        per-cluster bitmap drops the postings of non-matching images)."""
        with watch.stage("descent"):  # includes decoding the cluster on a cache miss
            cl = self._clusters.get(c)
            words = quantize(cl.tree, descriptors)
            word_ids, weights = bow_vector(words, cl.idf)
        start, count = self._ranges[c]
        with watch.stage("scoring"):
            bitmap = filt.cluster_bitmap(start, count) if filt is not None else None
            local, raw = score_cluster(cl, word_ids, weights, metric=metric, image_mask=bitmap)
            wid = np.asarray(word_ids, dtype=np.int64)
            off = cl.inverted.offsets
            postings = int((off[wid + 1] - off[wid]).sum()) if len(wid) else 0
            local = np.asarray(local, np.int64)
            idx, slots, raw, population = start + local, local, np.asarray(raw, np.float64), count
            member_hits = None
            guests = cl.guests
            if guests is not None:  # other clusters' images indexed here too (format 1.5): scored in this cluster's words
                gimg = np.asarray(guests.images, np.int64)
                gl, graw = score_cluster(_guest_view(cl), word_ids, weights, metric=metric,
                                         image_mask=filt.image_mask[gimg] if filt is not None else None)
                goff = guests.inverted.offsets
                postings += int((goff[wid + 1] - goff[wid]).sum()) if len(wid) else 0
                gl = np.asarray(gl, np.int64)
                member_hits = int(idx.size)
                idx, slots = np.concatenate([idx, gimg[gl]]), np.concatenate([slots, count + gl])
                raw, population = np.concatenate([raw, np.asarray(graw, np.float64)]), count + guests.count
        return ClusterHits(cluster=c, image_indices=idx, scores=raw, image_count=population,
                           query_words=np.asarray(words, np.int32), postings=postings, slots=slots,
                           member_hits=member_hits)

    def _merge(self, features: QueryFeatures, search: ClusterSearch, options: SearchOptions, filt=None) -> Candidates:
        """Stage 4: one ranking over the visited clusters (global descriptor only when BoW cannot rank)."""
        reason = search.global_only_reason
        if reason is None:
            w = DEFAULT_GLOBAL_WEIGHT if options.global_weight is None else options.global_weight
            rows, norms = self._global_table()
            idx, scores = hybrid_merge(search.visited, features.global_descriptor, rows, w, norms)
            if not len(idx):
                reason = ("bag-of-words scored no database image in the searched clusters (no visual word of the "
                          "query is there, or each one that is appears in all of their images and weighs 0); "
                          "ranked by the global descriptor only")
        if reason is not None:
            idx, scores = self._global_rank(features.global_descriptor, search.clusters_visited)
        if options.exclude is not None and len(idx):
            keep = ~np.isin(idx, options.exclude)
            idx, scores = idx[keep], scores[keep]
        if filt is not None and len(idx):  # the global-only ranking covers whole clusters
            keep = filt.image_mask[idx]
            idx, scores = idx[keep], scores[keep]
        return Candidates(idx, scores, reason)

    def _global_rank(self, g: np.ndarray, clusters: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
        """The images of ``clusters`` ranked by global-descriptor distance (nearest first)."""
        ranges = [self._ranges[c] for c in clusters if self._ranges[c][1] > 0]
        if not ranges:
            return np.zeros(0, np.int64), np.zeros(0, np.float64)
        idx = np.concatenate([np.arange(s, s + n, dtype=np.int64) for s, n in ranges])
        block = self._global_table()[0][idx]
        sc = -distances_to(g[None], block, self._descriptor_distance)[0].astype(np.float64)
        order = np.lexsort((idx, -sc))
        return idx[order], sc[order]

    def _verify(self, features: QueryFeatures, search: ClusterSearch, candidates: Candidates, config: VerifyConfig,
                budget: Budget, memo: Optional[VerifyMemo] = None) -> tuple[Optional[Verification], Optional[str]]:
        """Stage 5: geometric verification of the top candidates, in rank order, while the budget lasts."""
        if self._geometry is None:
            return None, ("this bundle has no geometric records (format 1.0): answers are not verified; "
                          "rebuild it with this version of vforest (bundle format 1.1 or later) to verify them")
        if config.top_n == 0:
            return None, "verification is off (verify=0)"
        if features.n_keypoints == 0:
            return None, "the query has no keypoints to verify with"
        if not search.visited or not len(candidates.image_indices):
            return None, candidates.global_only_reason or "no candidates to verify"
        if budget.expired():
            return None, f"the {budget.budget_ms:g} {_SPENT_BEFORE_VERIFICATION}"
        words = {h.cluster: h.query_words for h in search.visited}
        q = VerifyQuery(np.asarray(features.keypoints[:, :2], np.float32), words, float(features.scale))
        todo = candidates.image_indices[:config.top_n]
        return verify(q, todo, self._geometry, config, deadline=budget.deadline, memo=memo,
                      sources=self._sources(search, todo)), None

    def _sources(self, search: ClusterSearch, images: np.ndarray) -> list[tuple[int, int]]:
        """Where each candidate is verified: its own cluster when that was visited, else the first visited cluster
        that holds it as a guest (in that cluster's words).  Depends only on the clusters visited and their order."""
        visited = {h.cluster for h in search.visited}
        out = []
        for i in np.asarray(images, np.int64).tolist():
            c, local = self._geometry.locate(i)
            if c not in visited:
                for h in search.visited:
                    at = np.flatnonzero(h.image_indices == i) if h.slots is not None else ()
                    if len(at):
                        c, local = h.cluster, int(h.slots[at[0]])
                        break
            out.append((c, local))
        return out

    def _decide(self, features: QueryFeatures, candidates: Candidates, verification: Optional[Verification],
                options: SearchOptions, answer: "_AnswerOptions") -> _Decision:
        """The top hits and the place they vote for, fused with the verification when the bundle has a fitted
        model (then the confidence is calibrated)."""
        calibrated = False
        verified = None
        answer_inputs: dict = {}
        idx, scores = candidates.image_indices, candidates.scores
        inliers = probability = None
        fused = None
        if verification is not None:
            k = verification.checked
            inliers = np.array([h.inliers for h in verification.hits], np.int64)
            if answer.fuse and self._fusion is not None and k:
                m = max(k, min(options.top_k, len(idx)))  # candidates that can still become hits
                places = [self._bundle.image(int(i)).place for i in idx[:m]]
                rows, norms = self._global_table()
                gsim = global_similarity(features.global_descriptor, rows, idx[:m], norms)
                ev = evidence_of(features.n_keypoints, int(self._local_config.max_features))
                fused = fuse(places, scores[:m], gsim, inliers, k, ev, self._fusion)
                head = fused.order
                padded = np.full(m, -1, np.int64)
                padded[:k] = inliers
                idx, scores = idx[:m][head], fused.probability[head]  # a fused result ranks by probability
                inliers, probability = padded[head], fused.probability[head]
        hits, place, confidence, votes = self._hits_and_vote(idx, scores, options.top_k, inliers, probability)
        if fused is not None and fused.place is not None:
            total = sum(fused.votes.values()) or 1.0
            place, votes = fused.place, {pl: v / total for pl, v in fused.votes.items()}
            calibrated = fused.confidence is not None
            confidence = fused.confidence if calibrated else votes[place]
            if calibrated:  # the confidence was computed from them; a vote share was not
                answer_inputs = dict(zip(CONFIDENCE_FEATURES, fused.features.tolist()))
        if verification is not None and place is not None:
            verified = answer_verified(verification, lambda i: self._bundle.image(i).place, place, answer.config.min_inliers)
        return _Decision(hits, place, float(confidence), votes, calibrated, verified, answer_inputs)

    def _answer(self, features: QueryFeatures, search: ClusterSearch, candidates: Candidates,
                options: SearchOptions, watch: Stopwatch, verification: Optional[Verification] = None,
                why_not: Optional[str] = None, answer: Optional["_AnswerOptions"] = None, filt=None,
                decision: Optional[_Decision] = None) -> QueryResult:
        """Stage 6: the decision (``_decide``, unless a stop check already made it), abstention below
        ``min_confidence`` and, for bundles with place levels, each level's answer."""
        answer = answer or _AnswerOptions(self._verify_config, True, None)
        not_sure = None
        with watch.stage("merge"):
            if decision is None:
                decision = self._decide(features, candidates, verification, options, answer)
            hits, place, confidence, votes = decision.hits, decision.place, decision.confidence, decision.votes
            calibrated, verified = decision.calibrated, decision.verified
            if answer.min_confidence is not None and place is not None:
                not_sure = self._not_sure(confidence, calibrated, candidates, answer.min_confidence)
                place = None if not_sure else place
            ph = self.hierarchy
            levels = ph.estimate(votes, filt.level_priors if filt is not None else None) if ph is not None else ()
        timings = {**features.timings, **watch.ms, "total": sum(features.timings.values()) + watch.elapsed_ms()}
        return QueryResult(
            hits=hits,
            place=place,
            confidence=confidence,
            clusters_visited=search.clusters_visited,
            visit_reason=search.visit_reason,
            router="centroids" if self.routing is None else self.routing.router,
            budget_exhausted=search.budget_exhausted or _verification_cut(verification, why_not),
            used_global_only=candidates.global_only_reason is not None,
            global_only_reason=candidates.global_only_reason,
            timings=StageTimings(**timings),
            metric=options.metric,
            n_keypoints=features.n_keypoints,
            budget_ms=options.budget_ms,
            postings_touched=sum(h.postings for h in search.visited),
            votes=votes,
            verified=verified,
            verification_reason=why_not,
            calibrated=calibrated,
            not_sure_reason=not_sure,
            confidence_features=decision.confidence_features,
            verification=verification,
            levels=levels,
        )

    def answer_confidence(self, result: QueryResult) -> float:
        """The confidence ``min_confidence`` is compared with: ``result.confidence``, except 0 for an answer ranked by
        the global descriptor alone (no keypoints, or none sharing a word) on a bundle with a fitted confidence, whose
        vote share is not that calibrated probability.  ``vforest eval``'s precision against coverage uses it too."""
        return self._compared_confidence(result.confidence, result.calibrated, result.used_global_only)

    @property
    def _confidence_fitted(self) -> bool:
        return self._fusion is not None and self._fusion.confidence_coefficients is not None

    def _compared_confidence(self, confidence: float, calibrated: bool, global_only: bool) -> float:
        return 0.0 if global_only and self._confidence_fitted and not calibrated else float(confidence)

    def _not_sure(self, confidence: float, calibrated: bool, candidates: Candidates, min_confidence: float) -> Optional[str]:
        """Why an answer is withheld under ``min_confidence`` (None: it is given); see :meth:`answer_confidence`."""
        compared = self._compared_confidence(confidence, calibrated, candidates.global_only_reason is not None)
        if compared >= min_confidence:
            return None
        if compared != confidence:
            return (f"not sure: {candidates.global_only_reason}, so this bundle's fitted confidence does not apply "
                    f"(the {confidence:.2f} is an uncalibrated vote share)")
        why = "" if calibrated else (" (an uncalibrated vote share: " + (
            "the answer was not verified)" if self._confidence_fitted else "this bundle has no fitted confidence)"))
        return f"not sure: confidence {confidence:.2f} is below min_confidence {min_confidence:.2f}" + why

    def _hits_and_vote(self, idx: np.ndarray, scores: np.ndarray, top_k: int, inliers=None, probability=None):
        n = min(top_k, len(idx))
        hits = []
        for r in range(n):
            i = int(idx[r])
            rec = self._bundle.image(i)
            pos = tuple(float(v) for v in rec.position) if rec.position is not None else None
            inl = int(inliers[r]) if inliers is not None and r < len(inliers) and inliers[r] >= 0 else None
            prob = float(probability[r]) if probability is not None and r < len(probability) else None
            hits.append(Hit(rank=r + 1, image_index=i, image_id=rec.image_id, place=rec.place,
                            score=float(scores[r]), cluster=int(rec.cluster), position=pos,
                            heading=None if rec.heading is None else float(rec.heading), source=rec.source,
                            inliers=inl, probability=prob))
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

    @_closed_is_index_error
    def query_batch(self, images: Iterable[ImageInput], *, workers: int = 1, return_errors: bool = False,
                    **kw) -> list:
        """Query several images (same keyword arguments as :meth:`query`).

        ``workers > 1`` runs them on a thread pool (results in input order).  The images are read into a list
        first.  By default the first image that fails raises its error and no results are returned; with
        ``return_errors=True`` an image that fails with one of this project's errors (a ``ValueError``: an
        undecodable or missing image, a bad argument) gets that error in its place in the list, and the others
        their :class:`QueryResult`.
        """
        if isinstance(images, (str, bytes, os.PathLike, np.ndarray)):
            raise QueryError("query_batch takes an iterable of images (paths or arrays); for one image use query()")
        try:
            images = list(images)
        except TypeError:
            raise QueryError(f"query_batch takes an iterable of images, got {type(images).__name__}") from None
        unknown = sorted(set(kw) - _QUERY_KEYWORDS)
        if unknown:
            raise QueryError(f"query_batch got unknown keyword(s) {', '.join(unknown)} (it takes query()'s keywords)")
        if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
            raise QueryError(f"workers must be a positive integer, got {shown(workers)}")
        if not isinstance(return_errors, bool):
            raise QueryError(f"return_errors must be True or False, got {shown(return_errors)}")

        def one(im):
            if not return_errors:
                return self.query(im, **kw)
            try:
                return self.query(im, **kw)
            except IndexClosedError:
                raise
            except ValueError as exc:  # the project's errors; anything else is a defect and propagates
                if not type(exc).__module__.startswith("vforest."):
                    raise
                return exc

        if workers == 1 or len(images) <= 1:
            return [one(im) for im in images]
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(max_workers=int(workers)) as pool:
            return list(pool.map(one, images))

    # ------------------------------------------------------------------ helpers
    def _extractor(self):
        ex = getattr(self._local, "extractor", None)
        if ex is None:
            ex = make_extractor(self._local_config)
            self._local.extractor = ex
        return ex

    def _check_features(self, features: QueryFeatures) -> None:
        """Features a caller built or edited must still be what describe() makes for this bundle."""
        g, kp, d = features.global_descriptor, features.keypoints, features.descriptors
        dim = self._centroids.shape[1]
        if not isinstance(g, np.ndarray) or g.shape != (dim,) or g.dtype != np.float32:
            raise QueryError(f"the features' global descriptor must be a ({dim},) float32 array (this bundle's), got "
                             f"{type(g).__name__} {getattr(g, 'shape', '')}: describe with the same Index")
        if not np.isfinite(g).all():
            raise QueryError("the features' global descriptor holds NaN or infinity")
        lc = self._local_config
        dtype = np.uint8 if lc.descriptor_layout == "bits-u8" else np.float32
        if not (isinstance(d, np.ndarray) and d.ndim == 2 and d.shape[1] == lc.descriptor_dim and d.dtype == dtype):
            raise QueryError(f"the features' local descriptors must be (n, {lc.descriptor_dim}) {np.dtype(dtype).name}, "
                             f"got {type(d).__name__} {getattr(d, 'shape', '')} {getattr(d, 'dtype', '')}")
        if not (isinstance(kp, np.ndarray) and kp.ndim == 2 and kp.shape[0] == d.shape[0] and kp.shape[1] >= 2):
            raise QueryError(f"the features' keypoints must be one row per descriptor ({d.shape[0]}), "
                             f"got {type(kp).__name__} {getattr(kp, 'shape', '')}")
        # SIFT components are at most 512 (RootSIFT's at most 1): anything larger was not made by describe()
        if dtype == np.float32 and d.size and not float(np.abs(d).max()) <= 512.0 or not np.isfinite(kp[:, :2]).all():
            raise QueryError("the features' local descriptors or keypoints hold NaN, infinity or out-of-range values")
        scale, started = real_number(features.scale), real_number(features.started)
        if scale is None or not 0.0 < scale <= 1.0 or started is None:
            raise QueryError(f"the features' scale must be in (0, 1] and started a finite time, got "
                             f"{shown(features.scale)} / {shown(features.started)}")

    def _check_open(self) -> None:
        if self._closed:
            raise IndexClosedError("this Index is closed")
        self._bundle.check_unchanged()  # reading a file truncated under its map would crash the process (SIGBUS)


_QUERY_KEYWORDS = frozenset(inspect.signature(Index.query).parameters) - {"self", "image"}  # query_batch passes these on
