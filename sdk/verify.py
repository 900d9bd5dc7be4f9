"""Geometric verification of a query's top candidates (the "verify" stage of a query).

For each candidate, in rank order, while the query's budget lasts:

1. tentative correspondences through shared visual words (Philbin et al. 2007, DBoW2's direct index):
   the query's words in the candidate's cluster (known after descent) against the candidate's stored
   words; a word shared by more than ``max_pairs_per_word`` (query x database) feature pairs is skipped
   (bursts: repeated texture says nothing about position).  With ``VerifyConfig.coarse`` (off by default),
   features left unmatched are matched again through the leaves' parent nodes (coarser words), so a match
   survives quantisation noise at the leaf;
2. the pairs are made one-to-one (least ambiguous first);
3. a robust model through OpenCV's USAC (``USAC_FAST`` by default; ``VerifyConfig.method``): a homography
   or a fundamental matrix (:class:`VerifyConfig`).  ``cv2.error`` (OpenCV 5's ``!model.empty()`` from
   ``findFundamentalMat`` on some point sets) counts as no model.

The inlier count means the same in every cluster, which is what makes it comparable across the trees of a
forest.  numpy + OpenCV only.
"""

from __future__ import annotations

import math
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Mapping, Optional, Protocol, Sequence

import cv2
import numpy as np

__all__ = [
    "GEOMETRIC_MODELS",
    "VerifyConfig",
    "VerifyConfigError",
    "VerifyQuery",
    "HitVerification",
    "Verification",
    "GeometrySource",
    "BundleGeometry",
    "tentative_matches",
    "fit_model",
    "verify",
]

GEOMETRIC_MODELS = ("homography", "fundamental")
_METHODS = {"magsac": cv2.USAC_MAGSAC, "accurate": cv2.USAC_ACCURATE, "default": cv2.USAC_DEFAULT, "fast": cv2.USAC_FAST}


class VerifyConfigError(ValueError):
    """Verification settings the verifier cannot honour (unknown model or method, a bad count or threshold)."""


@dataclass(frozen=True)
class VerifyConfig:
    """How candidates are verified.  Defaults: see benchmarks/results/verify.md for the measurements."""

    top_n: int = 10  # candidates verified per query, in rank order
    model: str = "homography"  # "homography" | "fundamental"
    threshold_px: float = 4.0  # inlier threshold, pixels of the feature image (longer side <= max_side)
    method: str = "fast"  # OpenCV USAC flavour: fast | magsac (MAGSAC++) | accurate | default
    max_iters: int = 300
    confidence: float = 0.999
    max_pairs_per_word: int = 4  # skip a word shared by more (query x database) feature pairs than this
    coarse: bool = False  # also match still-unmatched features through their leaf's parent node (measured: no gain on ukbench)
    min_tentative: int = 8  # fewer tentative pairs: no model is fitted (0 inliers)
    min_inliers: int = 15  # a result is "verified" when its answer's best hit has at least this many inliers

    def validate(self) -> None:
        if self.model not in GEOMETRIC_MODELS:
            raise VerifyConfigError(f"unknown geometric model {self.model!r}; use one of {', '.join(GEOMETRIC_MODELS)}")
        if self.method not in _METHODS:
            raise VerifyConfigError(f"unknown USAC method {self.method!r}; use one of {', '.join(_METHODS)}")
        if not (_is_int(self.top_n) and self.top_n >= 0):
            raise VerifyConfigError(f"top_n must be an integer >= 0, got {self.top_n!r}")
        if not (_is_number(self.threshold_px) and self.threshold_px > 0 and math.isfinite(self.threshold_px)):
            raise VerifyConfigError(f"threshold_px must be a positive number, got {self.threshold_px!r}")
        counts = (self.min_tentative, self.max_pairs_per_word, self.max_iters, self.min_inliers)
        if not all(_is_int(c) for c in counts) or self.min_tentative < 4 or min(counts[1:]) < 1:
            raise VerifyConfigError("min_tentative must be an integer >= 4; max_pairs_per_word, max_iters and "
                                    "min_inliers integers >= 1")
        if not (_is_number(self.confidence) and 0.0 < self.confidence < 1.0):
            raise VerifyConfigError(f"confidence must be a number in (0, 1), got {self.confidence!r}")


def _is_int(v) -> bool:
    return isinstance(v, (int, np.integer)) and not isinstance(v, bool)


def _is_number(v) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool)


@dataclass(frozen=True)
class VerifyQuery:
    """What verification needs of a query: its keypoints and, per visited cluster, their words there."""

    points: np.ndarray  # (n, 2) float32 x, y in pixels of the feature image
    words: Mapping[int, np.ndarray]  # cluster -> (n,) leaf words of the query's descriptors in that cluster's tree
    scale: float = 1.0  # the feature image's side / the original photo's side (for drawing)


@dataclass(frozen=True)
class HitVerification:
    """The outcome for one candidate."""

    image_index: int
    tentative: int  # one-to-one tentative correspondences
    inliers: int  # 0 when no model was found
    model_found: bool
    query_inliers: np.ndarray = field(repr=False, default_factory=lambda: np.zeros((0, 2), np.float32))  # (inliers, 2) px
    db_inliers: np.ndarray = field(repr=False, default_factory=lambda: np.zeros((0, 2), np.float32))  # (inliers, 2) px


@dataclass(frozen=True)
class Verification:
    """The verify stage's output: one :class:`HitVerification` per checked candidate, in rank order."""

    hits: tuple[HitVerification, ...]
    requested: int  # candidates that were to be checked (min(top_n, candidates))
    budget_exhausted: bool  # stopped before checking all of them
    ms: float
    model: str
    query_scale: float = 1.0  # the query's feature image side / its original side

    @property
    def checked(self) -> int:
        return len(self.hits)

    def inliers_of(self) -> dict[int, int]:
        return {h.image_index: h.inliers for h in self.hits}


@dataclass
class VerifyMemo:
    """What one query's verify calls share: each candidate's outcome and each cluster's query side.  Both
    depend only on the query and that cluster's words, so a later call (another stop check, stage 5)
    reuses them instead of recomputing."""

    outcomes: dict = field(default_factory=dict)  # (image index, cluster it was checked in) -> HitVerification
    sides: dict = field(default_factory=dict)  # cluster -> _QuerySide


class GeometrySource(Protocol):
    """Where verification reads database geometry (``BundleGeometry`` reads a bundle)."""

    def locate(self, image_index: int) -> tuple[int, int]: ...  # (cluster, cluster-local index)

    # (points (m, 2) px, words (m,)) of a cluster slot: a member's local index, or image_count + j for guest j
    def image(self, cluster: int, local: int) -> tuple[np.ndarray, np.ndarray]: ...

    def parents(self, cluster: int) -> np.ndarray: ...  # (n_words,) coarse id of each leaf word


GEOMETRY_CACHE_BYTES = 32 << 20  # decoded geometric records a BundleGeometry keeps, at most (LRU)


class BundleGeometry:
    """:class:`GeometrySource` over an open :class:`vforest.format.Bundle` with geometric records."""

    def __init__(self, bundle, tree_of=None, cache_bytes: int = GEOMETRY_CACHE_BYTES) -> None:
        self._b = bundle
        self._cap = int(cache_bytes)
        self._blocks: "OrderedDict[tuple[int, int], tuple[np.ndarray, np.ndarray]]" = OrderedDict()
        self._size = 0
        self._lock = threading.Lock()
        k = bundle.n_clusters
        infos = [bundle.cluster_info(c) for c in range(k)]
        self._starts = np.array([i.image_start for i in infos], np.int64)
        self._counts = np.array([i.image_count for i in infos], np.int64)
        self._order = np.argsort(self._starts, kind="stable")
        self._tree_of = tree_of  # cluster -> VocabularyTree (the caller's cache), else the bundle decodes it
        self._parents: dict[int, np.ndarray] = {}

    def locate(self, image_index: int) -> tuple[int, int]:
        i = int(image_index)
        pos = int(np.searchsorted(self._starts[self._order], i, side="right")) - 1
        while pos >= 0:
            c = int(self._order[pos])
            if self._starts[c] <= i < self._starts[c] + self._counts[c]:
                return c, i - int(self._starts[c])
            pos -= 1
        raise IndexError(f"image {i} is in no cluster")

    def image(self, cluster: int, local: int) -> tuple[np.ndarray, np.ndarray]:
        guest = local >= self._counts[cluster]  # a guest's record in this cluster's words (format 1.5)
        g = self._b.guest_geometry(cluster) if guest else self._b.cluster_geometry(cluster)
        if g is None:
            raise LookupError(f"cluster {cluster} has no geometric record" + (" for its guests" if guest else ""))
        if guest:
            local -= int(self._counts[cluster])
        blk, a, z = g.locate(local)
        key = (int(cluster), int(guest), blk)
        with self._lock:
            got = self._blocks.get(key)
            if got is not None:
                self._blocks.move_to_end(key)
        if got is None:  # decoded blocks are kept (LRU, byte-capped): the reader keeps nothing for an Index
            got = g.block(blk)
            n = got[0].nbytes + got[1].nbytes
            with self._lock:
                if key not in self._blocks and n <= self._cap:
                    self._blocks[key] = got
                    self._size += n
                    while self._size > self._cap:
                        _, (p, w) = self._blocks.popitem(last=False)
                        self._size -= p.nbytes + w.nbytes
        return got[0][a:z], got[1][a:z]

    def parents(self, cluster: int) -> np.ndarray:
        p = self._parents.get(cluster)
        if p is None:
            tree = self._tree_of(cluster) if self._tree_of is not None else self._b.cluster(cluster).tree
            p = leaf_parents(np.asarray(tree.children), np.asarray(tree.node_word))
            self._parents[cluster] = p
        return p


def leaf_parents(children: np.ndarray, node_word: np.ndarray) -> np.ndarray:
    """(n_words,) the parent node of each leaf word (the root's id 0 for a one-leaf tree)."""
    parent = np.zeros(node_word.shape[0], np.int64)
    rows, cols = np.nonzero(children >= 0)
    parent[children[rows, cols]] = rows
    leaves = np.flatnonzero(node_word >= 0)
    out = np.zeros(int(node_word.max()) + 1 if leaves.size else 0, np.int64)
    out[node_word[leaves]] = parent[leaves]
    return out


class _QuerySide:
    """The query's features in one cluster, indexed by word (built once per cluster, used for every candidate)."""

    __slots__ = ("n", "order", "count", "start", "parent_of", "pkeys")

    def __init__(self, words: np.ndarray, parents: Optional[np.ndarray]) -> None:
        w = np.asarray(words, np.int64)
        self.n = w.size
        top = int(w.max()) + 1 if w.size else 1
        if parents is not None and parents.size:
            top = max(top, parents.size)
        self.order = np.argsort(w, kind="stable")
        self.count = np.bincount(w, minlength=top)
        self.start = np.cumsum(self.count) - self.count
        self.parent_of = parents
        self.pkeys = parents[np.minimum(w, parents.size - 1)] if parents is not None and parents.size else None


def _runs(keys: np.ndarray) -> np.ndarray:
    """For sorted ``keys``: how many entries share each entry's key."""
    m = keys.size
    if m == 0:
        return np.zeros(0, np.int64)
    starts = np.flatnonzero(np.r_[True, keys[1:] != keys[:-1]])
    lens = np.diff(np.r_[starts, m])
    return np.repeat(lens, lens)


def _expand(qorder: np.ndarray, qstart: np.ndarray, qcnt: np.ndarray, didx: np.ndarray, amb: np.ndarray):
    """Pairs (query idx, db idx, ambiguity): db feature didx[j] with each of its word's qcnt[j] query features."""
    rep = np.repeat(np.arange(didx.size), qcnt)
    within = np.arange(rep.size) - np.repeat(np.cumsum(qcnt) - qcnt, qcnt)
    return qorder[qstart[rep] + within], didx[rep], amb[rep]


def _leaf_pairs(q: _QuerySide, dw: np.ndarray, max_pairs: int):
    ok = dw < q.count.size
    cq = np.zeros(dw.size, np.int64)
    cq[ok] = q.count[dw[ok]]
    amb = cq * _runs(dw)
    keep = np.flatnonzero((cq > 0) & (amb <= max_pairs))
    return _expand(q.order, q.start[dw[keep]], cq[keep], keep, amb[keep])


def _coarse_pairs(q: _QuerySide, q_free: np.ndarray, dw: np.ndarray, d_free: np.ndarray, max_pairs: int):
    """Pairs through the parent node, between features the leaf level left unmatched."""
    par = q.parent_of
    qi = np.flatnonzero(q_free)
    di = np.flatnonzero(d_free & (dw < par.size))
    if qi.size == 0 or di.size == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64)
    qk = q.pkeys[qi]
    qorder = qi[np.argsort(qk, kind="stable")]
    qcount = np.bincount(qk, minlength=int(par.max()) + 1)
    qstart = np.cumsum(qcount) - qcount
    dk = par[dw[di]]
    dsort = np.argsort(dk, kind="stable")
    di, dk = di[dsort], dk[dsort]
    cq = qcount[dk]
    amb = cq * _runs(dk)
    keep = np.flatnonzero((cq > 0) & (amb <= max_pairs))
    return _expand(qorder, qstart[dk[keep]], cq[keep], di[keep], amb[keep])


def _one_to_one(qi: np.ndarray, di: np.ndarray, amb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    if qi.size == 0:
        return qi, di
    order = np.lexsort((di, qi, amb))  # least ambiguous first, deterministic
    qi, di = qi[order], di[order]
    _, first = np.unique(qi, return_index=True)
    first.sort()
    qi, di = qi[first], di[first]
    _, first = np.unique(di, return_index=True)
    first.sort()
    return qi[first], di[first]


def _matches(q: _QuerySide, db_words: np.ndarray, config: VerifyConfig) -> tuple[np.ndarray, np.ndarray]:
    dw = np.asarray(db_words, np.int64)
    qi, di, amb = _leaf_pairs(q, dw, config.max_pairs_per_word)
    if config.coarse and q.pkeys is not None:
        q_free = np.ones(q.n, bool)
        q_free[qi] = False
        d_free = np.ones(dw.size, bool)
        d_free[di] = False
        cq, cd, ca = _coarse_pairs(q, q_free, dw, d_free, config.max_pairs_per_word)
        # a coarse pair ranks after every leaf pair of the same ambiguity
        qi, di, amb = np.concatenate([qi, cq]), np.concatenate([di, cd]), np.concatenate([amb * 2, ca * 2 + 1])
    return _one_to_one(qi, di, amb)


def tentative_matches(
    query_words: np.ndarray, db_words: np.ndarray, parents: Optional[np.ndarray], config: VerifyConfig
) -> tuple[np.ndarray, np.ndarray]:
    """One-to-one tentative correspondences (query feature idx, db feature idx) through shared words.

    ``db_words`` must be sorted (as stored); ``parents`` maps a leaf word to its coarse id (None: leaf only).
    """
    return _matches(_QuerySide(query_words, parents if config.coarse else None), db_words, config)


def fit_model(src: np.ndarray, dst: np.ndarray, config: VerifyConfig) -> Optional[np.ndarray]:
    """Inlier mask (bool, len(src)) of a USAC fit, or None when no model is found."""
    if src.shape[0] < max(config.min_tentative, 8 if config.model == "fundamental" else 4):
        return None
    src = np.ascontiguousarray(src, np.float32)
    dst = np.ascontiguousarray(dst, np.float32)
    method = _METHODS[config.method]
    try:
        if config.model == "homography":
            m, mask = cv2.findHomography(src, dst, method, float(config.threshold_px), maxIters=int(config.max_iters),
                                         confidence=float(config.confidence))
        else:
            m, mask = cv2.findFundamentalMat(src, dst, method, float(config.threshold_px), float(config.confidence),
                                             int(config.max_iters))
    except cv2.error:  # e.g. "!model.empty()" in setModelParameters: no model
        return None
    if m is None or mask is None or m.size == 0:
        return None
    return np.asarray(mask).reshape(-1).astype(bool)


def verify(
    query: VerifyQuery,
    candidates: Sequence[int],
    geometry: GeometrySource,
    config: VerifyConfig,
    *,
    deadline: Optional[float] = None,
    memo: Optional[VerifyMemo] = None,
    sources: Optional[Sequence[tuple[int, int]]] = None,
) -> Verification:
    """Verify the first ``config.top_n`` of ``candidates`` (global image indices, rank order).

    Anytime: before each candidate the ``deadline`` (a ``time.perf_counter()`` value) is checked, and the
    stage stops with ``budget_exhausted`` when it has passed; what was verified so far is returned.
    ``memo``: this query's earlier calls' work, reused and extended.  ``sources[j]``: the (cluster, slot)
    candidate j is checked in (a guest is checked in its host's words); default ``geometry.locate``.
    """
    t0 = time.perf_counter()
    todo = [int(c) for c in list(candidates)[: config.top_n]]
    where = [tuple(int(v) for v in sources[j]) for j in range(len(todo))] if sources is not None \
        else [geometry.locate(i) for i in todo]
    qpts = np.asarray(query.points, np.float32).reshape(-1, 2)
    out: list[HitVerification] = []
    exhausted = False
    memo = memo if memo is not None else VerifyMemo()
    for image_index, (cluster, slot) in zip(todo, where):
        key = (image_index, cluster)
        if key in memo.outcomes:
            out.append(memo.outcomes[key])
            continue
        if deadline is not None and time.perf_counter() >= deadline:
            exhausted = True
            break
        out.append(_verify_one(query, qpts, image_index, cluster, slot, geometry, config, memo.sides))
        memo.outcomes[key] = out[-1]
    return Verification(tuple(out), len(todo), exhausted, (time.perf_counter() - t0) * 1000.0, config.model, float(query.scale))


def _verify_one(query: VerifyQuery, qpts: np.ndarray, image_index: int, cluster: int, local: int,
                geometry: GeometrySource, config: VerifyConfig, sides: dict) -> HitVerification:
    """One candidate, checked in ``cluster`` (slot ``local``): tentative matches through shared words, then the
    robust fit."""
    qw = query.words.get(cluster)
    if qw is None or qpts.shape[0] == 0:
        return HitVerification(image_index, 0, 0, False)
    dpts, dw = geometry.image(cluster, local)
    side = sides.get(cluster)
    if side is None:
        side = sides[cluster] = _QuerySide(qw, geometry.parents(cluster) if config.coarse else None)
    qi, di = _matches(side, dw, config)
    mask = fit_model(qpts[qi], dpts[di], config) if qi.size else None
    if mask is None:
        return HitVerification(image_index, int(qi.size), 0, False)
    return HitVerification(image_index, int(qi.size), int(mask.sum()), True,
                           qpts[qi[mask]].copy(), np.asarray(dpts[di[mask]], np.float32))
