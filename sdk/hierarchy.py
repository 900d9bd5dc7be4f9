"""Hierarchical places at query time: the answer and a calibrated probability at each level.

A bundle built with ``--levels site,deck,area`` records each image's value per level.  A query's
place vote (``QueryResult.votes``) is summed per level value; the bundle's build-time reliability
``r`` of that level then calibrates it: ``p(v) = r * vote(v) + (1 - r) * share(v)`` where
``share(v)`` is the fraction of gallery images with value v.  A level whose vote the builder found
unreliable (decks that look alike) so stays near its gallery prior, and the app can say "deck
unknown" instead of a confident wrong deck.  A prior from the app (``where=`` with weights, e.g. a
barometer) multiplies in by Bayes' rule.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Optional, Sequence

import numpy as np

from vforest.format.model import FLAG_TRANSIT
from vforest.sdk.query import real_number, shown

#: below this probability a level is reported as unknown by :meth:`LevelEstimate.known` and ``describe``
DEFAULT_KNOWN_PROBABILITY = 0.5


class PriorError(ValueError):
    """App prior weights a level cannot use; callers re-raise it as their own error (one line)."""


@dataclass(frozen=True)
class LevelEstimate:
    """The answer at one level of the place hierarchy."""

    level: str  # level name, e.g. "deck"
    value: Optional[str]  # most probable value (None when the result has no hits)
    probability: float  # its calibrated probability
    distribution: tuple[tuple[str, float], ...] = ()  # the most probable values, best first (at most 5)

    def known(self, threshold: float = DEFAULT_KNOWN_PROBABILITY) -> bool:
        return self.value is not None and self.probability >= threshold

    def to_dict(self) -> dict:
        return {"level": self.level, "value": self.value, "probability": self.probability,
                "distribution": [list(x) for x in self.distribution]}


def describe_levels(levels: Sequence[LevelEstimate], threshold: float = DEFAULT_KNOWN_PROBABILITY) -> str:
    """Finest first, e.g. ``"pump room, deck unknown"``."""
    parts = [e.value if e.known(threshold) else f"{e.level} unknown" for e in reversed(levels)]
    return ", ".join(parts)


class PlaceHierarchy:
    """The bundle's hierarchy, ready for per-query use (built once per Index; read-only after)."""

    def __init__(self, hierarchy, place_labels: Sequence[str]):
        h = hierarchy
        self.level_names: tuple[str, ...] = tuple(h.level_names)
        self.values: tuple[tuple[str, ...], ...] = tuple(tuple(v) for v in h.values)
        self.image_values = np.asarray(h.image_values, dtype=np.int64)
        self.image_flags = np.asarray(h.image_flags, dtype=np.uint8)
        self.transit = (self.image_flags & FLAG_TRANSIT) != 0
        self.reliability = np.asarray(h.reliabilities(), dtype=np.float64)
        self.walk_evidence_exponent = float(h.walk_evidence_exponent)  # the walk model's, fitted at build time
        self.walk_names: tuple[str, ...] = tuple(h.walk_names)
        n = self.image_values.shape[0]
        self.image_walk = (np.asarray(h.image_walk, dtype=np.int64) if h.image_walk is not None
                           else np.stack([np.full(n, -1, np.int64), np.zeros(n, np.int64)], axis=1))
        self.shares = []
        for lv, vals in enumerate(self.values):
            c = np.bincount(self.image_values[:, lv], minlength=len(vals)).astype(np.float64)
            self.shares.append(c / max(c.sum(), 1.0))
        self._level_pos = {name: i for i, name in enumerate(self.level_names)}
        self._shares_within: dict[tuple, list[np.ndarray]] = {}  # shares_given, per allowed value set
        self._value_pos = [{v: i for i, v in enumerate(vals)} for vals in self.values]
        # place label -> value index per level (the label of every image of a place has the same levels)
        self.place_levels: dict[str, np.ndarray] = {}
        for i, p in enumerate(place_labels):
            if p not in self.place_levels:
                self.place_levels[p] = self.image_values[i]

    @classmethod
    def from_bundle(cls, bundle) -> Optional["PlaceHierarchy"]:
        h = bundle.hierarchy
        if h is None:
            return None
        return cls(h, [r.place for r in bundle.images()])

    @property
    def n_levels(self) -> int:
        return len(self.level_names)

    def level_index(self, name: str) -> int:
        """Position of a level by name; KeyError when unknown."""
        return self._level_pos[name]

    def value_index(self, level: int, value: str) -> int:
        """Position of a value in a level; KeyError when unknown."""
        return self._value_pos[level][value]

    def prior_vector(self, level: int, weights: Mapping, label: str) -> np.ndarray:
        """(n_values,) prior of one level from an app's ``weights`` (value -> finite weight >= 0, not all 0),
        summing to 1; :class:`PriorError` naming ``label`` (the argument as the caller wrote it) otherwise.
        The one check of app priors, for ``where=`` filters and the place filter alike."""
        name, values = self.level_names[level], self.values[level]
        vec = np.zeros(len(values))
        for value, w in weights.items():
            k = self._value_pos[level].get(str(value))
            if k is None:
                some = ", ".join(values[:8]) + (", ..." if len(values) > 8 else "")
                raise PriorError(f"no database image has {name}={shown(str(value))} (values: {some})")
            f = real_number(w)
            if f is None or f < 0:
                raise PriorError(f"{label}[{shown(value)}]: a prior weight must be a finite number >= 0, got {shown(w)}")
            vec[k] = f
        if vec.max(initial=0.0) <= 0:
            raise PriorError(f"{label} gives every value weight 0")
        given = vec > 0
        vec /= vec.max()  # each <= 1 first, so the sum cannot overflow
        vec /= vec.sum()
        vec[given & (vec == 0)] = np.finfo(np.float64).tiny  # a weight > 0 keeps its value in the filter, however small
        return vec

    def shares_given(self, priors: Optional[Sequence[Optional[np.ndarray]]]) -> list[np.ndarray]:
        """Each level's value shares among the gallery images whose values the priors allow (weight > 0): what
        a search filtered by those priors could return.  No restricting prior: the gallery shares."""
        key = tuple((j, (p > 0).tobytes()) for j, p in enumerate(priors or ()) if p is not None and (p <= 0).any())
        if not key:
            return self.shares
        out = self._shares_within.get(key)
        if out is None:  # once per allowed value set: a walk passes the same hint frame after frame
            mask = np.ones(self.image_values.shape[0], bool)
            for j, p in enumerate(priors):
                if p is not None and (p <= 0).any():
                    mask &= p[self.image_values[:, j]] > 0
            out = self.shares
            if mask.any():
                out = [np.bincount(self.image_values[mask, j], minlength=len(vals)).astype(np.float64) / mask.sum()
                       for j, vals in enumerate(self.values)]
            if len(self._shares_within) >= 64:  # bounded: an app may pass many different hints
                self._shares_within.clear()
            self._shares_within[key] = out
        return out

    def level_votes(self, votes: Mapping[str, float]) -> list[np.ndarray]:
        """A result's place vote (label -> share) summed per level value: one distribution per level
        (all zeros when there is no vote)."""
        out = [np.zeros(len(v), np.float64) for v in self.values]
        for place, share in votes.items():
            lv = self.place_levels.get(place)
            if lv is None:
                continue
            for j in range(self.n_levels):
                out[j][lv[j]] += float(share)
        for j in range(self.n_levels):
            s = out[j].sum()
            if s > 0:
                out[j] /= s
        return out

    def _calibrate(self, j: int, raw: np.ndarray, share: np.ndarray) -> np.ndarray:
        """Level j's calibrated probability of each value: ``r * vote + (1 - r) * share`` (no vote: the share)."""
        r = self.reliability[j] if raw.sum() > 0 else 0.0
        return r * raw + (1.0 - r) * share

    def likelihood_ratios(self, votes: Mapping[str, float], priors: Optional[Sequence[Optional[np.ndarray]]] = None
                          ) -> list[np.ndarray]:
        """Per level, each value's calibrated probability over its share, among the images the priors allow (a search
        filtered by them votes among those); 0 for values they rule out.  The walk model's evidence of a frame."""
        raw = self.level_votes(votes)
        shares = self.shares_given(priors)
        out = []
        for j in range(self.n_levels):
            with np.errstate(divide="ignore", invalid="ignore"):
                out.append(np.where(shares[j] > 0, self._calibrate(j, raw[j], shares[j]) / shares[j], 0.0))
        return out

    def calibrated(self, votes: Mapping[str, float], priors: Optional[Sequence[Optional[np.ndarray]]] = None
                   ) -> list[np.ndarray]:
        """Calibrated per-level distributions; ``priors[l]`` (or None) an app prior over level l's values."""
        raw = self.level_votes(votes)
        out = []
        for j in range(self.n_levels):
            p = self._calibrate(j, raw[j], self.shares[j])
            if priors is not None and priors[j] is not None:
                # the gallery share is the prior already inside p; replace it by the app's prior
                with np.errstate(divide="ignore", invalid="ignore"):
                    p = np.where(self.shares[j] > 0, p / self.shares[j], 0.0) * priors[j]
            s = p.sum()
            out.append(p / s if s > 0 else p)
        return out

    def estimate(self, votes: Mapping[str, float], priors: Optional[Sequence[Optional[np.ndarray]]] = None
                 ) -> tuple[LevelEstimate, ...]:
        if not votes:
            return tuple(LevelEstimate(name, None, 0.0) for name in self.level_names)
        out = []
        for j, p in enumerate(self.calibrated(votes, priors)):
            order = np.lexsort((np.arange(len(p)), -p))[:5]
            dist = tuple((self.values[j][int(k)], float(p[k])) for k in order if p[k] > 0)
            best = int(order[0])
            out.append(LevelEstimate(self.level_names[j], self.values[j][best], float(p[best]), dist))
        return tuple(out)
