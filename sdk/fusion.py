"""Evidence-aware fusion of BoW, global similarity and geometry, and the calibrated answer confidence.

Both are logistic models fitted at build time from the gallery itself (``vforest.builder.fit_verification``)
and stored in the bundle (``VerificationModel``):

* per candidate given (an unverified one counts 0 inliers), ``P(same place) = sigmoid(b + w . f)`` with
  ``f`` = :data:`FUSION_FEATURES`.  The interaction terms with the query's *evidence* ``e`` (how many keypoints
  it has, on a log scale, 0..1) let the weights depend on it: with few keypoints inliers are noise and the
  global descriptor should count more; with many, geometry decides;
* places are scored by a noisy-or of their candidates' probabilities; the answer's confidence is
  ``sigmoid(c + v . a)`` with ``a`` = :data:`CONFIDENCE_FEATURES`, fitted on the correctness of held-out
  gallery answers, so that among answers with confidence >= c about a fraction c are right (on data like
  the gallery: see benchmarks/results for how it holds on queries).

numpy only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np

__all__ = [
    "FUSION_FEATURES",
    "CONFIDENCE_FEATURES",
    "FusionModel",
    "FusedAnswer",
    "evidence_of",
    "candidate_features",
    "answer_features",
    "fuse",
]

FUSION_FEATURES = ("merged", "global", "log_inliers", "log_inliers_x_evidence", "global_x_evidence", "merged_x_evidence")
CONFIDENCE_FEATURES = ("place_logit", "margin_logit", "log_inliers", "evidence", "log_rival_inliers")
_LOGIT_CLIP = 12.0


def _sigmoid(x):
    return 1.0 / (1.0 + np.exp(-np.clip(x, -50.0, 50.0)))


def _logit(p: float) -> float:
    p = min(max(float(p), 1e-6), 1.0 - 1e-6)
    return max(-_LOGIT_CLIP, min(_LOGIT_CLIP, math.log(p / (1.0 - p))))


def evidence_of(n_keypoints: int, max_features: int) -> float:
    """How much local evidence the query has: log(1 + n) / log(1 + max_features), in [0, 1]."""
    return float(min(1.0, math.log1p(max(0, int(n_keypoints))) / math.log1p(max(1, int(max_features)))))


def candidate_features(merged: np.ndarray, global_sim: np.ndarray, inliers: np.ndarray, evidence: float) -> np.ndarray:
    """(m, len(FUSION_FEATURES)) float64 features of m verified candidates."""
    m = np.asarray(merged, np.float64)
    g = np.asarray(global_sim, np.float64)
    li = np.log1p(np.maximum(np.asarray(inliers, np.float64), 0.0))
    e = float(evidence)
    return np.stack([m, g, li, li * e, g * e, m * e], axis=1)


def answer_features(place_prob: float, runner_up_prob: float, inliers: int, evidence: float,
                    rival_inliers: int = 0) -> np.ndarray:
    """(len(CONFIDENCE_FEATURES),) features of an answer: its place's fused probability, the margin over the
    runner-up place, the inliers of its best hit, the query's evidence, and the most inliers any verified
    candidate of another place has (geometry that also fits elsewhere, as on a look-alike floor)."""
    pl = _logit(place_prob)
    return np.array([pl, pl - _logit(runner_up_prob), math.log1p(max(0, int(inliers))), float(evidence),
                     math.log1p(max(0, int(rival_inliers)))], np.float64)


@dataclass(frozen=True)
class FusionModel:
    """The fitted logistic coefficients (intercept first) read from a bundle's ``VerificationModel``."""

    fusion_coefficients: np.ndarray  # (1 + len(FUSION_FEATURES),)
    confidence_coefficients: Optional[np.ndarray]  # (1 + len(confidence_columns),) or None: no calibration
    confidence_columns: tuple[int, ...] = tuple(range(len(CONFIDENCE_FEATURES)))  # the bundle's features in CONFIDENCE_FEATURES

    @classmethod
    def from_verification(cls, vm) -> tuple[Optional["FusionModel"], Optional[str]]:
        """(model, None), or (None, why not) when the bundle's model is absent or speaks other features."""
        if vm is None:
            return None, "the bundle has no fitted verification model"
        if tuple(vm.fusion_features) != FUSION_FEATURES or len(vm.fusion_coefficients) != len(FUSION_FEATURES) + 1:
            return None, f"the bundle's fusion model uses features {list(vm.fusion_features)}, this SDK knows {list(FUSION_FEATURES)}"
        names = tuple(vm.confidence_features)
        conf, cols = None, ()
        # any subset of the known answer features, in any order (bundles before log_rival_inliers use four)
        if names and set(names) <= set(CONFIDENCE_FEATURES) and len(set(names)) == len(names) \
                and len(vm.confidence_coefficients) == len(names) + 1:
            conf = np.asarray(vm.confidence_coefficients, np.float64)
            cols = tuple(CONFIDENCE_FEATURES.index(n) for n in names)
        return cls(np.asarray(vm.fusion_coefficients, np.float64), conf, cols), None

    def candidate_probability(self, features: np.ndarray) -> np.ndarray:
        c = self.fusion_coefficients
        return _sigmoid(c[0] + np.asarray(features, np.float64) @ c[1:])

    def confidence(self, features: np.ndarray) -> Optional[float]:
        if self.confidence_coefficients is None:
            return None
        c = self.confidence_coefficients
        a = np.asarray(features, np.float64)[list(self.confidence_columns)]
        return float(_sigmoid(c[0] + float(a @ c[1:])))


@dataclass(frozen=True)
class FusedAnswer:
    order: np.ndarray  # permutation of the candidates given, by fused probability (ties: earlier first)
    probability: np.ndarray  # fused P(same place) of each candidate given, in the order given
    place: Optional[str]
    place_probability: float  # noisy-or of the place's candidates among the first n_verified of ``order``
    runner_up_probability: float
    best_inliers: int  # inliers of the answer place's best candidate
    rival_inliers: int  # most inliers of a verified candidate of another place
    confidence: Optional[float]  # calibrated P(answer right); None without a confidence model
    votes: dict  # place -> noisy-or probability, best first
    features: Optional[np.ndarray] = None  # the answer's CONFIDENCE_FEATURES, the confidence model's input


def fuse(
    places: Sequence[str],
    merged: np.ndarray,
    global_sim: np.ndarray,
    inliers: np.ndarray,
    n_verified: int,
    evidence: float,
    model: FusionModel,
) -> FusedAnswer:
    """Fuse one query's candidates (merged rank order).  The first ``n_verified`` were verified (``inliers``
    theirs); the others count as 0 inliers, like a verified candidate without a model.  The place vote is a
    noisy-or over the best ``n_verified`` candidates of the fused order."""
    n = len(places)
    k = int(min(n_verified, n))
    if k == 0:
        return FusedAnswer(np.arange(n), np.zeros(n), None, 0.0, 0.0, 0, 0, None, {})
    inl = np.zeros(n, np.float64)
    inl[:k] = np.asarray(inliers, np.float64)[:k]
    x = candidate_features(np.asarray(merged)[:n], np.asarray(global_sim)[:n], inl, evidence)
    p = model.candidate_probability(x)
    order = np.lexsort((np.arange(n), -p))
    miss: dict[str, float] = {}
    best_inl: dict[str, int] = {}
    first: dict[str, int] = {}
    for r, j in enumerate(order[:k]):
        pl = places[j]
        miss[pl] = miss.get(pl, 1.0) * (1.0 - float(p[j]))
        best_inl[pl] = max(best_inl.get(pl, 0), int(inl[j]))
        first.setdefault(pl, r)
    score = {pl: 1.0 - m for pl, m in miss.items()}
    ranked = sorted(score.items(), key=lambda kv: (-kv[1], first[kv[0]]))
    place, pp = ranked[0]
    runner = ranked[1][1] if len(ranked) > 1 else 0.0
    rival = max((v for pl, v in best_inl.items() if pl != place), default=0)
    features = answer_features(pp, runner, best_inl[place], evidence, rival)
    conf = model.confidence(features)
    return FusedAnswer(order, p, place, float(pp), float(runner), best_inl[place], rival, conf, dict(ranked), features)
