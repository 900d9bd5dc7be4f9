"""The typed values that flow between the stages of one query.

    describe  image -> QueryFeatures
    route     QueryFeatures -> Route
    visit     Route -> ClusterSearch
    merge     ClusterSearch -> Candidates
    verify    Candidates -> Verification (vforest.sdk.verify)
    answer    Candidates -> QueryResult (vforest.sdk.result)

The stages are :class:`vforest.sdk.Index`'s (its module docstring describes each); each takes one of these and
returns the next.
"""

from __future__ import annotations

import math
import time
from collections import defaultdict
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Iterator, Optional, Union

import numpy as np

__all__ = [
    "QueryFeatures",
    "SearchOptions",
    "Route",
    "ClusterHits",
    "ClusterSearch",
    "Candidates",
    "Stopwatch",
    "DEFAULT_VISIT",
    "AUTO",
    "DEFAULT_STOP_CONFIDENCE",
    "VISIT_HELP",
    "visit_arg",
]

DEFAULT_VISIT = 3  # clusters a query visits on a bundle without fitted routing, when neither `visit` nor `budget_ms` is given
AUTO = "auto"  # visit=AUTO: the fitted auto rule decides (bundles with fitted routing, format >= 1.2; their default)
# "auto" stops visiting once the answer is verified and its calibrated confidence is at least this, and visits one
# cluster more when nothing is verified (a probability, so one value means the same on every bundle; 1.0: neither)
DEFAULT_STOP_CONFIDENCE = 0.9


class Stopwatch:
    """Milliseconds per named stage; ``with watch.stage("cnn"): ...`` adds to that stage."""

    def __init__(self, started: Optional[float] = None) -> None:
        self.started = time.perf_counter() if started is None else float(started)
        self.ms: dict[str, float] = defaultdict(float)

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.ms[name] += (time.perf_counter() - t0) * 1000.0

    def elapsed_ms(self) -> float:
        return (time.perf_counter() - self.started) * 1000.0


@dataclass(frozen=True)
class QueryFeatures:
    """What :meth:`Index.describe` extracts from one image; :meth:`Index.search` needs nothing else.

    ``keypoints`` are (x, y, size, angle) in the pixels of the image the local features were
    extracted from, which is the original scaled by ``scale`` (<= 1).
    """

    image_bgr: Optional[np.ndarray]  # the decoded 8-bit BGR frame (SPEC.md §3.8; None once dropped from a cache)
    global_descriptor: np.ndarray  # (dim,) float32, final (whitened, normalised)
    keypoints: np.ndarray  # (n, 4) float32
    descriptors: np.ndarray  # (n, descriptor_dim) local descriptors
    scale: float
    timings: dict = field(default_factory=dict, compare=False)  # decode_resize, cnn, local_features (ms)
    started: float = field(default=0.0, compare=False)  # time.perf_counter() when describe began

    @property
    def n_keypoints(self) -> int:
        return int(self.descriptors.shape[0])

    def keypoints_in_original(self) -> np.ndarray:
        """``keypoints`` with position and size in the pixels of ``image_bgr``, the decoded frame."""
        if self.scale == 1.0 or not len(self.keypoints):
            return self.keypoints
        kp = self.keypoints.copy()
        kp[:, :3] /= self.scale
        return kp


class OptionsError(ValueError):
    """Raised by :meth:`SearchOptions.checked`; the Index re-raises it as its QueryError."""


def _bad_visit(v: str):
    raise OptionsError(f"visit must be a positive integer or {AUTO!r}, got {v!r}")


def _positive_int(name: str, v) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
        raise OptionsError(f"{name} must be a positive integer, got {shown(v)}")
    return int(v)


MAX_GLOBAL_WEIGHT = 1000.0  # beyond it the merge is the global descriptor alone; the bound keeps sums finite


def shown(v) -> str:
    """``repr(v)`` cut to one short line, for error messages about values a caller passed."""
    if isinstance(v, int) and v.bit_length() > 64:  # repr of a huge int is slow, or refused past 4300 digits
        return f"an integer of {v.bit_length()} bits"
    r = repr(v)
    return r if len(r) <= 60 else r[:57] + "..."


def real_number(v) -> Optional[float]:
    """``v`` as a finite float when it is a real number (int, float or numpy scalar; not bool), else None."""
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer, np.floating)):
        return None
    try:
        f = float(v)
    except OverflowError:  # an int beyond float's range
        return None
    return f if math.isfinite(f) else None


def _image_indices(exclude, n_images: int) -> np.ndarray:
    """Sorted unique int64 image indices of ``exclude`` (an iterable of integers), each in [0, n_images)."""
    bad = OptionsError("exclude must be an iterable of integer database image indices")
    if isinstance(exclude, (str, bytes, bytearray, memoryview)):
        raise bad
    if isinstance(exclude, np.ndarray) and exclude.dtype.kind in "iu":
        items = exclude.reshape(-1)
    else:
        try:
            items = list(exclude)
        except TypeError:
            raise bad from None
        if any(isinstance(i, (bool, np.bool_)) or not isinstance(i, (int, np.integer)) for i in items):
            raise bad
    if len(items) and (int(min(items)) < 0 or int(max(items)) >= n_images):  # before any int64 conversion
        raise OptionsError(f"exclude holds image indices outside [0, {n_images})")
    return np.unique(np.asarray(items, np.int64))


def visit_arg(text: str) -> Union[int, str]:
    """argparse ``type=`` for every command's ``--visit``: "auto" or an integer (its range is the SDK's check)."""
    import argparse

    if text == AUTO:
        return AUTO
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a positive integer or {AUTO!r}, got {text!r}") from None


def check_search_flags(**flags) -> None:
    """A command line's ``--top-k`` / ``--visit`` / ``--budget-ms`` (as ``top_k=``, ...), checked before any work
    by :meth:`SearchOptions.checked`, the SDK's own checks; the error names the flag (``--top-k must ...``).
    A flag given as None (not on the command line) is not checked."""
    flags = {k: v for k, v in flags.items() if v is not None}
    try:
        SearchOptions.checked(n_images=0, **flags)
    except OptionsError as exc:
        msg = str(exc)
        for name in flags:
            if msg.startswith(name + " "):
                raise OptionsError("--" + name.replace("_", "-") + msg[len(name):]) from None
        raise


VISIT_HELP = ("clusters each query visits, best first: a number, or 'auto' (the bundle's fitted auto rule decides; "
              "the default for bundles with fitted routing; older bundles default to 3, or with --budget-ms "
              "to as many as the deadline allows)")


@dataclass(frozen=True)
class SearchOptions:
    """The keyword arguments of :meth:`Index.search`, checked once.

    ``visit``: clusters the query visits, nearest first: a number, or ``"auto"`` (the bundle's fitted
    auto rule decides; the default on bundles with fitted routing).  Bundles without it default to 3, or
    every cluster with a ``budget_ms``, which then decides how many fit.  ``global_weight``: weight of the
    global-descriptor term in the merge (0 ranks by BoW alone).
    """

    top_k: int = 5
    visit: Union[int, str, None] = None
    budget_ms: Optional[float] = None
    metric: str = "l1"
    global_weight: Optional[float] = None
    exclude: Optional[np.ndarray] = None

    @classmethod
    def checked(cls, *, top_k=5, visit=None, budget_ms=None, metric="l1", global_weight=None, exclude=None,
                n_images: int) -> "SearchOptions":
        top_k = _positive_int("top_k", top_k)
        if visit is not None and visit != AUTO:
            visit = _positive_int("visit", visit) if not isinstance(visit, str) else _bad_visit(visit)
        if budget_ms is not None:
            b = real_number(budget_ms)
            if b is None or b <= 0:
                raise OptionsError(f"budget_ms must be a positive number of milliseconds, got {shown(budget_ms)}")
            budget_ms = b
        if not isinstance(metric, str) or metric not in ("l1", "l2"):
            raise OptionsError(f"unknown metric {metric!r}; use 'l1' or 'l2'")
        if global_weight is not None:
            g = real_number(global_weight)
            if g is None or not 0.0 <= g <= MAX_GLOBAL_WEIGHT:
                raise OptionsError(f"global_weight must be a number in [0, {MAX_GLOBAL_WEIGHT:g}], got {shown(global_weight)}")
            global_weight = g
        if exclude is not None:
            exclude = _image_indices(exclude, n_images)
        return cls(top_k, visit, budget_ms, metric, global_weight, exclude)

    def visit_limit(self, n_clusters: int, auto_visit: Optional[int] = None) -> int:
        """Clusters to visit at most: ``auto_visit`` is the route's own count (None: the bundle has no
        fitted routing, so "auto" and the default fall back to the fixed default)."""
        if isinstance(self.visit, int):
            return min(self.visit, n_clusters)
        if auto_visit is not None:
            return min(auto_visit, n_clusters)
        return n_clusters if self.budget_ms is not None and self.visit is None else min(DEFAULT_VISIT, n_clusters)


@dataclass(frozen=True)
class Route:
    """The clusters to consider, best first, and every cluster's routing score (higher = nearer).

    ``router`` "centroids": the score is the negated distance of the global descriptor to the centroid;
    "images": the best evidence-fused similarity among the cluster's images.  ``auto_visit``: the clusters
    "auto" visiting takes (None without fitted routing), ``auto_reason`` why; with verification it may stop
    sooner, or visit one cluster more (never more than ``auto_max_visit``) when nothing is verified."""

    order: np.ndarray  # (m,) int64, m <= k (a filter drops clusters without a match)
    scores: np.ndarray  # (k,) float32, cluster order
    router: str = "centroids"
    auto_visit: Optional[int] = None
    auto_reason: str = ""
    auto_max_visit: int = 1  # the most clusters "auto" visits (fitted)


@dataclass(frozen=True)
class ClusterHits:
    """One visited cluster's BoW candidates."""

    cluster: int
    image_indices: np.ndarray  # (m,) int64, bundle order
    scores: np.ndarray  # (m,) float64, the cluster's raw BoW scores
    image_count: int  # images the cluster indexes, members and guests (the z-score's population)
    query_words: np.ndarray  # (n_keypoints,) int32: each query feature's word in this cluster's tree
    postings: int  # posting-list entries read
    slots: Optional[np.ndarray] = None  # (m,) int64 each hit's slot: member-local index, or members + j for guest j
    member_hits: Optional[int] = None  # the first this many hits are members, the rest guests (None: all members)


@dataclass(frozen=True)
class ClusterSearch:
    """Every visited cluster, in visiting order, and why the search stopped short if it did."""

    visited: tuple[ClusterHits, ...]
    clusters_visited: tuple[int, ...]
    budget_exhausted: bool = False
    global_only_reason: Optional[str] = None  # set when BoW cannot rank (no keypoints, no time)
    visit_reason: str = ""  # why the search visited as many clusters as it did


@dataclass(frozen=True)
class Candidates:
    """Database images ranked best first with their merged scores."""

    image_indices: np.ndarray  # int64
    scores: np.ndarray  # float64
    global_only_reason: Optional[str] = None
