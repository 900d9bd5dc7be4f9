"""Query results: immutable, JSON-friendly records returned by :class:`vforest.sdk.Index`."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from typing import Any, Iterator, Optional

STAGES = ("decode_resize", "cnn", "local_features", "routing", "descent", "scoring", "merge", "verify", "total")


@dataclass(frozen=True)
class Hit:
    """One ranked database image."""

    rank: int  # 1-based
    image_index: int  # bundle order, 0..n_images-1
    image_id: str
    place: str
    score: float  # merged score, higher is better, comparable only within one result
    cluster: int  # the cluster that owns the image
    position: Optional[tuple[float, float, float]] = None
    heading: Optional[float] = None  # degrees
    source: str = ""  # source file name relative to the build's image folder
    inliers: Optional[int] = None  # geometric inliers with the query; None: not verified (beyond top-N, old bundle, off)
    probability: Optional[float] = None  # fused P(same place) of a verified hit (bundles with a fitted fusion)

    def to_dict(self) -> dict:
        d = asdict(self)
        if d["position"] is not None:
            d["position"] = list(d["position"])
        return d


@dataclass(frozen=True)
class StageTimings(Mapping):
    """Wall-clock milliseconds spent in each stage of one query.

    ``descent`` and ``scoring`` are summed over the visited clusters; ``descent``
    includes decoding a cluster's sections on a cache miss.  Also a read-only mapping
    (``timings["total"]``, ``dict(timings)``).
    """

    decode_resize: float = 0.0
    cnn: float = 0.0
    local_features: float = 0.0
    routing: float = 0.0
    descent: float = 0.0
    scoring: float = 0.0
    merge: float = 0.0
    verify: float = 0.0  # geometric verification of the top candidates
    total: float = 0.0

    @property
    def search(self) -> float:
        """routing + descent + scoring + merge: the part the forest makes cheaper than flat BoW."""
        return self.routing + self.descent + self.scoring + self.merge

    def as_dict(self) -> dict[str, float]:
        return {s: float(getattr(self, s)) for s in STAGES}

    def __getitem__(self, key: str) -> float:
        if key not in STAGES:
            raise KeyError(key)
        return float(getattr(self, key))

    def __iter__(self) -> Iterator[str]:
        return iter(STAGES)

    def __len__(self) -> int:
        return len(STAGES)


@dataclass(frozen=True)
class QueryResult:
    """The answer to one "where am I?" query.

    * ``hits`` — ranked best first (at most ``top_k``).
    * ``place`` / ``confidence`` — the place label winning a score-weighted vote over
      the hits, and the winner's share of the vote in [0, 1] (``None`` / 0.0 when there
      are no hits).  With a fitted fusion the vote is a noisy-or over the top-N verified
      candidates, so with a small ``top_k`` the place may be one no hit shows.
    * ``clusters_visited`` — cluster ids in the order they were searched; ``visit_reason`` says why
      that many (``"auto: ..."``, ``visit=N``, the budget) and ``router`` how they were chosen.
    * ``budget_exhausted`` — the ``budget_ms`` deadline stopped the search before it visited
      every cluster it would have, or verification before it checked every candidate it would have
      (or had passed before either started).
    * ``used_global_only`` / ``global_only_reason`` — the ranking comes from the CNN
      global descriptor alone (no keypoints, no shared visual word, or no time left).
    * ``verified`` — None when geometric verification did not run (``verification_reason`` says
      why: a format 1.0 bundle, ``verify=0``, no keypoints, no time); else whether a verified
      candidate of the answer's place (among the top-N checked, which ``top_k`` may cut from ``hits``)
      is backed by a geometric model with enough inliers.  Each verified hit has ``inliers``.
    * ``calibrated`` — ``confidence`` is the bundle's fitted probability that the answer is right
      (else, for bundles without a fitted model, the vote share).  With ``min_confidence`` an
      answer below it becomes ``place=None`` ("not sure") and ``not_sure_reason`` says why.
      ``confidence_features`` are the inputs the calibrated confidence was computed from (why it is high or low).
    """

    hits: tuple[Hit, ...]
    place: Optional[str]
    confidence: float
    clusters_visited: tuple[int, ...]
    budget_exhausted: bool
    used_global_only: bool
    global_only_reason: Optional[str]
    timings: StageTimings
    metric: str
    n_keypoints: int
    budget_ms: Optional[float] = None
    postings_touched: int = 0
    votes: dict = field(default_factory=dict, compare=False)  # place -> vote share, best first
    verified: Optional[bool] = None  # a verified candidate of the answer place has enough inliers (None: verification did not run)
    verification_reason: Optional[str] = None  # why verification did not run, when it did not
    calibrated: bool = False  # confidence is the bundle's fitted probability (else the vote share)
    not_sure_reason: Optional[str] = None  # set when place is None because confidence < min_confidence
    verification: Any = field(default=None, compare=False, repr=False)  # vforest.sdk.verify.Verification, or None
    # place hierarchy (bundles built with --levels): the answer and its calibrated probability per level,
    # coarse to fine (vforest.sdk.hierarchy.LevelEstimate); () for flat bundles
    levels: tuple = field(default=(), compare=False)
    visit_reason: str = ""  # why the query visited as many clusters as it did ("auto: ...", "visit=3", budget)
    router: str = "centroids"  # "centroids" (nearest CNN centroid) | "images" (clusters of the nearest images)
    # the fused answer's features (vforest.sdk.fusion.CONFIDENCE_FEATURES, by name) that the confidence is computed
    # from; empty when no fused answer was made (no fitted model, nothing verified)
    confidence_features: dict = field(default_factory=dict, compare=False)

    def level(self, name: str):
        """The :class:`~vforest.sdk.hierarchy.LevelEstimate` of level ``name`` (KeyError when absent)."""
        for e in self.levels:
            if e.level == name:
                return e
        raise KeyError(name)

    @property
    def top(self) -> Optional[Hit]:
        return self.hits[0] if self.hits else None

    @property
    def timings_ms(self) -> dict[str, float]:
        return self.timings.as_dict()

    def to_dict(self) -> dict:
        return {
            "place": self.place,
            "confidence": self.confidence,
            "votes": dict(self.votes),
            "hits": [h.to_dict() for h in self.hits],
            "clusters_visited": list(self.clusters_visited),
            "visit_reason": self.visit_reason,
            "router": self.router,
            "metric": self.metric,
            "budget_ms": self.budget_ms,
            "budget_exhausted": self.budget_exhausted,
            "used_global_only": self.used_global_only,
            "global_only_reason": self.global_only_reason,
            "n_keypoints": self.n_keypoints,
            "postings_touched": self.postings_touched,
            "timings_ms": self.timings.as_dict(),
            "verified": self.verified,
            "verification_reason": self.verification_reason,
            "calibrated": self.calibrated,
            "not_sure_reason": self.not_sure_reason,
            "confidence_features": dict(self.confidence_features),
            "levels": [e.to_dict() for e in self.levels],
        }
