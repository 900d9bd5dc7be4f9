"""Temporal smoothing of place estimates for a stream of frames (a walk).

A handheld app queries frame after frame; a single bad frame must not make the
"you are here" marker jump.  :class:`PlaceFilter` is a discrete HMM forward
filter over place labels.

* ``PlaceFilter(places)``: flat places; the person stays at a place with
  probability ``stay_probability`` per frame and otherwise moves to any other
  place; each query's hits are the emission evidence.
* ``PlaceFilter.from_index(index)``: the walk model of a bundle with a place
  hierarchy (``--levels``).  Transitions come from the hierarchy and from the
  gallery's own walks: staying is likely (the stay probability is learned from
  the gallery walks), moving to another place that shares the coarser levels
  (another area of the same deck) is possible, weighted by the moves seen in
  the gallery walks; the coarser levels (the deck) change only between transit
  places (stairs, lifts) or where a gallery walk crossed them.  The evidence of
  a frame is its calibrated per-level probabilities as likelihood ratios
  against the share of the gallery images its priors allow (all of them, or
  one deck when the app filters by deck), raised to the bundle's ``walk_evidence_exponent``
  (consecutive frames of a walk are correlated, so each counts for less than an
  independent observation; fitted at build time), times an optional per-frame
  prior from the app (e.g. a barometer floor estimate); a level is reported
  unknown until its posterior reaches ``settle_probability``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Mapping, Optional, Sequence

import numpy as np

from vforest.sdk.hierarchy import LevelEstimate, PlaceHierarchy, PriorError
from vforest.sdk.query import real_number, shown

#: a walk-model level is settled (reported, not "unknown") once its posterior reaches this
DEFAULT_SETTLE_PROBABILITY = 0.9


class PlaceFilterError(ValueError):
    """Arguments the place filter cannot use (no places, a probability outside [0, 1], NaN scores, ...)."""


@dataclass(frozen=True)
class SmoothedPlace:
    place: str  # the filtered "you are here" place
    probability: float  # posterior probability of that place
    raw_place: str | None  # the single-frame prediction that came in
    levels: tuple[LevelEstimate, ...] = ()  # walk model: posterior marginal of each level, coarse to fine
    settled: tuple[bool, ...] = ()  # walk model: level posterior >= settle_probability

    def describe(self) -> str:
        """Finest first, e.g. ``"pump room, deck unknown"`` (walk model), else the place."""
        if not self.levels:
            return self.place
        return ", ".join(e.value if ok else f"{e.level} unknown" for e, ok in zip(reversed(self.levels), reversed(self.settled)))


class PlaceFilter:
    """HMM forward filter over a fixed set of places.

    Parameters
    ----------
    places:
        All place labels of the bundle (e.g. ``sorted({img.place for img in index.images})``).
    stay_probability:
        Probability of staying at the same place between two frames.  Higher values
        absorb more bad frames but lag longer after a real change of place; 0.7 never
        did worse than single-frame answers on the shipped walk (2-3 frames a place),
        0.85 lagged by a frame at most changes.
    floor:
        Evidence every place gets from a frame whatever the hits say, so a place
        missing from one frame's hits is not ruled out.
    """

    def __init__(self, places: Iterable[str], *, stay_probability: float = 0.7, floor: float = 0.05):
        if isinstance(places, (str, bytes)):
            raise PlaceFilterError("places must be an iterable of place labels, not one string")
        try:
            self.places: list[str] = sorted(set(places))
        except TypeError:
            raise PlaceFilterError("places must be an iterable of place labels (strings)") from None
        if not self.places:
            raise PlaceFilterError("PlaceFilter needs at least one place")
        if not all(isinstance(p, str) for p in self.places):
            raise PlaceFilterError("places must be strings (the bundle's place labels)")
        stay, fl = real_number(stay_probability), real_number(floor)
        if stay is None or not 0.0 <= stay <= 1.0:
            raise PlaceFilterError(f"stay_probability must be a number in [0, 1], got {shown(stay_probability)}")
        if fl is None or fl <= 0:
            raise PlaceFilterError(f"floor must be a finite number > 0, got {shown(floor)}")
        stay_probability, floor = stay, fl
        self._pos = {p: i for i, p in enumerate(self.places)}
        self.stay = float(stay_probability)
        self.floor = float(floor)
        self.transition: Optional[np.ndarray] = None  # walk model: (n, n) row-stochastic, else the flat model
        self.hierarchy: Optional[PlaceHierarchy] = None
        self.settle = DEFAULT_SETTLE_PROBABILITY
        self.walk: Optional["WalkTransitions"] = None  # walk model: what the transitions were learned from
        self._levels: Optional[np.ndarray] = None  # walk model: (n_places, n_levels) value indices
        self.evidence_exponent = 1.0  # walk model: a frame's likelihood ratios are raised to this power
        self.initial: Optional[np.ndarray] = None  # walk model: the gallery's place shares, else uniform
        self.reset()

    def reset(self) -> None:
        n = len(self.places)
        self.belief = self.initial.copy() if self.initial is not None else np.full(n, 1.0 / n)

    def _predict(self) -> np.ndarray:
        if self.transition is not None:
            return self.belief @ self.transition
        n = len(self.places)
        if n == 1:
            return self.belief.copy()
        move = (1.0 - self.stay) / (n - 1)
        return self.belief * self.stay + (1.0 - self.belief) * move

    def update(self, hit_places: Sequence[str], hit_scores: Sequence[float], raw_place: str | None = None) -> SmoothedPlace:
        """Fold one frame's hits (places and finite scores, one per place) into the belief."""
        if isinstance(hit_places, str) or len(hit_places) != len(hit_scores):
            raise PlaceFilterError("update takes one score per hit place (two sequences of the same length)")
        evidence = np.full(len(self.places), self.floor)
        try:
            scores = np.asarray(hit_scores, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError):
            raise PlaceFilterError("hit_scores must be numbers") from None
        if not np.isfinite(scores).all():
            raise PlaceFilterError("hit_scores must be finite numbers")
        if scores.size:
            scores = scores - min(0.0, float(scores.min()))  # make non-negative
            total = float(scores.sum())
            if total > 0:
                for place, s in zip(hit_places, scores / total):
                    i = self._pos.get(place)
                    if i is not None:
                        evidence[i] += s
        return self._fold(evidence, raw_place)

    def _fold(self, evidence: np.ndarray, raw_place: str | None) -> SmoothedPlace:
        """One HMM step: the predicted belief times this frame's evidence, normalised."""
        posterior = self._predict() * evidence
        total = float(posterior.sum())
        if not np.isfinite(total) or total <= 0:  # never poison the belief: keep the prediction
            posterior, total = self._predict(), 1.0
        posterior /= total
        self.belief = posterior
        best = int(np.argmax(posterior))
        return SmoothedPlace(self.places[best], float(posterior[best]), raw_place)

    def update_answer(self, place: Optional[str], probability: float, raw_place: str | None = None) -> SmoothedPlace:
        """Fold one frame's calibrated answer: ``place`` is right with ``probability``, and every other place
        shares the rest equally (the likelihood a calibrated confidence states)."""
        n = len(self.places)
        q = real_number(probability)
        if q is None or not 0.0 <= q <= 1.0:
            raise PlaceFilterError(f"probability must be a number in [0, 1], got {shown(probability)}")
        p = min(max(q, 1e-6), 1.0 - 1e-6)
        i = self._pos.get(place) if place is not None else None
        evidence = np.full(n, (1.0 - p) / max(1, n - 1) if i is not None else 1.0 / n)
        if i is not None:
            evidence[i] = p
        return self._fold(evidence, raw_place)

    def update_from_result(self, result, priors: Optional[Mapping[str, Mapping[str, float]]] = None) -> SmoothedPlace:
        """Fold a :class:`vforest.sdk.QueryResult`.

        With a calibrated confidence (``result.calibrated``) the evidence is that probability, for the answer
        or, for a "not sure" result, for the place it would have answered; otherwise the hits' scores.

        Walk model only: ``priors`` maps a level name to weights per value for this frame (an external
        floor estimate, e.g. ``{"deck": {"4": 0.6, "5": 0.4}}``; values left out get 0)."""
        if not (hasattr(result, "votes") and hasattr(result, "hits") and hasattr(result, "place")):
            raise PlaceFilterError(f"update_from_result takes a QueryResult, got {type(result).__name__}")
        if self.hierarchy is None:
            if priors:
                raise PlaceFilterError("priors need the walk model (PlaceFilter.from_index on a bundle with --levels)")
            if getattr(result, "calibrated", False) and result.votes:
                answer = result.place if result.place is not None else max(result.votes, key=result.votes.get)
                return self.update_answer(answer, result.confidence, raw_place=result.place)
            return self.update([h.place for h in result.hits], [h.score for h in result.hits], raw_place=result.place)
        return self.update_levels(result.votes, priors=priors, raw_place=result.place)

    # ------------------------------------------------------------------ walk model
    @classmethod
    def from_index(cls, index, *, exclude_walks: Iterable[str] = (), settle_probability: float = DEFAULT_SETTLE_PROBABILITY,
                   stay_probability: Optional[float] = None, evidence_exponent: Optional[float] = None) -> "PlaceFilter":
        """The walk model of ``index``'s bundle (needs a place hierarchy: build with ``--levels``).

        ``exclude_walks``: gallery walks (video names) not to learn from, e.g. the walk under evaluation.
        ``stay_probability``: None learns it from the gallery walks.
        ``evidence_exponent``: None takes the bundle's (fitted at build time; 1.0 before format 1.3)."""
        ph = getattr(index, "hierarchy", None)
        if ph is None:
            ph = PlaceHierarchy.from_bundle(index.bundle)
        if ph is None:
            raise PlaceFilterError("the bundle has no place hierarchy (build it with --levels); use PlaceFilter(places)")
        return cls.from_hierarchy(ph, exclude_walks=exclude_walks, settle_probability=settle_probability,
                                  stay_probability=stay_probability, evidence_exponent=evidence_exponent)

    @classmethod
    def from_hierarchy(cls, ph: PlaceHierarchy, *, exclude_walks: Iterable[str] = (),
                       settle_probability: float = DEFAULT_SETTLE_PROBABILITY,
                       stay_probability: Optional[float] = None,
                       evidence_exponent: Optional[float] = None) -> "PlaceFilter":
        settle = real_number(settle_probability)
        if settle is None or not 0.0 < settle <= 1.0:
            raise PlaceFilterError(f"settle_probability must be in (0, 1], got {shown(settle_probability)}")
        alpha = ph.walk_evidence_exponent if evidence_exponent is None else real_number(evidence_exponent)
        if alpha is None or not 0.0 < alpha <= 1.0:
            raise PlaceFilterError(f"evidence_exponent must be in (0, 1], got {shown(evidence_exponent)}")
        model = walk_transitions(ph, exclude_walks=exclude_walks, stay_probability=stay_probability)
        f = cls(model.places, stay_probability=model.stay)
        order = [model.places.index(p) for p in f.places]  # PlaceFilter keeps places sorted
        f.transition = model.matrix[np.ix_(order, order)]
        f.initial = model.share[order]
        f.reset()
        f.hierarchy = ph
        f.settle = float(settle_probability)
        f.evidence_exponent = alpha
        f._levels = np.stack([ph.place_levels[p] for p in f.places])  # (n_places, n_levels) value indices
        f.walk = model
        return f

    def update_levels(self, votes: Mapping[str, float], *, priors: Optional[Mapping[str, Mapping[str, float]]] = None,
                      raw_place: Optional[str] = None) -> SmoothedPlace:
        """Fold one frame's place vote (``QueryResult.votes``) through the per-level evidence."""
        ph = self.hierarchy
        if ph is None:
            raise PlaceFilterError("update_levels needs the walk model (PlaceFilter.from_index)")
        level_priors = prior_vectors(ph, priors)
        evidence = np.ones(len(self.places))
        for lv, ratio in enumerate(ph.likelihood_ratios(votes, level_priors)):
            evidence *= ratio[self._levels[:, lv]]
        if self.evidence_exponent != 1.0:  # the image's evidence is tempered; the app's priors are not
            evidence = evidence ** self.evidence_exponent
        for lv in range(ph.n_levels):
            if level_priors[lv] is not None:
                evidence *= level_priors[lv][self._levels[:, lv]]
        posterior = self._predict() * evidence
        total = posterior.sum()
        if not np.isfinite(total) or total <= 0:  # the evidence ruled out every place: keep the prediction
            posterior = self._predict()
            total = posterior.sum()
        self.belief = posterior / total
        best = int(np.argmax(self.belief))
        levels, settled = [], []
        for lv in range(ph.n_levels):
            m = np.bincount(self._levels[:, lv], weights=self.belief, minlength=len(ph.values[lv]))
            order = np.lexsort((np.arange(len(m)), -m))[:5]
            dist = tuple((ph.values[lv][int(k)], float(m[k])) for k in order if m[k] > 0)
            k = int(order[0])
            levels.append(LevelEstimate(ph.level_names[lv], ph.values[lv][k], float(m[k]), dist))
            settled.append(bool(m[k] >= self.settle))
        return SmoothedPlace(self.places[best], float(self.belief[best]), raw_place, tuple(levels), tuple(settled))


def prior_vectors(ph: PlaceHierarchy, priors: Optional[Mapping[str, Mapping[str, float]]]) -> list[Optional[np.ndarray]]:
    """App priors by level name -> one weight vector per level (None = no prior); unknown names raise."""
    out: list[Optional[np.ndarray]] = [None] * ph.n_levels
    if priors is None:
        return out
    if not isinstance(priors, Mapping):
        raise PlaceFilterError(f"priors must be a mapping of level name to {{value: weight}}, got {type(priors).__name__}")
    for name, weights in priors.items():
        try:
            lv = ph.level_index(name)
        except (KeyError, TypeError):
            raise PlaceFilterError(f"unknown level {name!r} in priors; the bundle's levels are {', '.join(ph.level_names)}") from None
        if not isinstance(weights, Mapping):
            raise PlaceFilterError(f"priors[{name!r}] must be a mapping of value to weight, got {type(weights).__name__}")
        try:
            out[lv] = ph.prior_vector(lv, weights, f"priors[{name!r}]")
        except PriorError as exc:
            raise PlaceFilterError(str(exc)) from None
    return out


@dataclass(frozen=True)
class WalkTransitions:
    """The walk model's transition matrix and what it was learned from (printable)."""

    places: list[str]
    matrix: np.ndarray  # (n, n) row-stochastic
    stay: float  # probability of staying at a place between two frames
    n_walks: int  # gallery walks learned from
    n_steps: int  # consecutive frame pairs in them
    n_moves: int  # pairs that changed place
    n_level_crossings: int  # pairs that changed a coarser level (learned crossings)
    transit_places: int
    share: np.ndarray  # (n,) each place's share of the gallery images: the walk's prior before any frame


def walk_transitions(ph: PlaceHierarchy, *, exclude_walks: Iterable[str] = (),
                     stay_probability: Optional[float] = None) -> WalkTransitions:
    """Transition matrix over the hierarchy's places.

    * stay: learned from consecutive gallery frames, ``(stays + 1) / (pairs + 2)``, capped at
      ``1 - 1 / mean walk length`` so a walk may always leave a place; 0.9 without walks.
    * move (1 - stay) to place b: weight ``(1 + learned moves a -> b) * share(b)`` when b shares a's
      coarser levels, or when a and b are both transit places (stairs, lifts), or when a gallery walk went
      from a to b; every other move has weight 0 (no deck change outside stairs and lifts).  ``share(b)``
      is b's share of the gallery images, which is also the walk's prior before its first frame, so a
      walk with no evidence keeps the gallery's own place distribution.
    """
    places = sorted(ph.place_levels)
    pos = {p: i for i, p in enumerate(places)}
    n = len(places)
    lv = np.stack([ph.place_levels[p] for p in places])  # (n, L)
    # place index of each image: the place whose level values it has
    key_of = {tuple(v.tolist()): i for i, v in enumerate(lv)}
    img_place = np.array([key_of.get(tuple(v.tolist()), -1) for v in ph.image_values], np.int64)
    transit = np.zeros(n, bool)
    np.logical_or.at(transit, img_place[img_place >= 0], ph.transit[img_place >= 0])
    excluded = {ph.walk_names.index(w) for w in exclude_walks if w in ph.walk_names}
    counts = np.zeros((n, n), np.float64)
    n_steps = n_walks = 0
    lengths = []
    walk_ids = ph.image_walk[:, 0]
    for w in np.unique(walk_ids[walk_ids >= 0]):
        if int(w) in excluded:
            continue
        members = np.flatnonzero(walk_ids == w)
        seq = img_place[members[np.argsort(ph.image_walk[members, 1], kind="stable")]]
        seq = seq[seq >= 0]
        if len(seq) < 2:
            continue
        n_walks += 1
        lengths.append(len(seq))
        np.add.at(counts, (seq[:-1], seq[1:]), 1.0)
        n_steps += len(seq) - 1
    stays = float(np.trace(counts))
    moves = counts.copy()
    np.fill_diagonal(moves, 0.0)
    if stay_probability is None:
        if n_steps:
            stay = (stays + 1.0) / (n_steps + 2.0)
            stay = min(stay, 1.0 - 1.0 / float(np.mean(lengths)))
        else:
            stay = 0.9
    else:
        stay = float(stay_probability)
    if not 0.0 <= stay <= 1.0:
        raise PlaceFilterError(f"stay_probability must be in [0, 1], got {stay}")
    coarse_same = np.ones((n, n), bool)
    for j in range(lv.shape[1] - 1):
        coarse_same &= lv[:, j][:, None] == lv[:, j][None, :]
    allowed = coarse_same | (transit[:, None] & transit[None, :]) | (moves > 0)
    np.fill_diagonal(allowed, False)
    share = np.bincount(img_place[img_place >= 0], minlength=n).astype(np.float64)
    share /= max(share.sum(), 1.0)
    weight = np.where(allowed, (1.0 + moves) * share[None, :], 0.0)
    rows = weight.sum(axis=1, keepdims=True)
    m = np.divide(weight, rows, out=np.zeros_like(weight), where=rows > 0)
    matrix = (1.0 - stay) * m
    # a place with nowhere to go keeps its whole mass
    matrix[np.arange(n), np.arange(n)] = 1.0 - matrix.sum(axis=1)
    crossings = int((moves[~coarse_same]).sum()) if lv.shape[1] > 1 else 0
    return WalkTransitions(places, matrix, float(stay), n_walks, n_steps, int(moves.sum()), crossings, int(transit.sum()),
                           share)
