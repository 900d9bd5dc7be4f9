"""The latency budget of one query: its deadline and the cost model that decides what still fits.

A cluster's search cost is predicted as ``a + b * postings`` milliseconds, with ``a, b`` learned
online by exponentially weighted least squares over the measured cluster searches, and the
postings a cluster will touch estimated from its density (known after a first visit) and the
query's number of descriptors.  Only :class:`Budget` decides; the query path asks it.
"""

from __future__ import annotations

import threading
import time
from typing import Optional

import numpy as np

__all__ = ["CostModel", "Budget"]


class CostModel:
    """Predicts the milliseconds a cluster search costs; shared by the queries of one Index (locked)."""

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

    def estimate_postings(self, cluster: int, n_desc: int, image_count: int) -> float:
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


class Budget:
    """One query's deadline (``budget_ms`` after ``started``), or no deadline at all."""

    def __init__(self, budget_ms: Optional[float], started: float, cost: CostModel) -> None:
        self.budget_ms = budget_ms
        self.deadline = None if budget_ms is None else started + budget_ms / 1000.0
        self._cost = cost

    @property
    def limited(self) -> bool:
        return self.deadline is not None

    def remaining_ms(self) -> float:
        if self.deadline is None:
            return float("inf")
        return (self.deadline - time.perf_counter()) * 1000.0

    def expired(self) -> bool:
        return self.remaining_ms() <= 0.0

    def admits_cluster(self, rank: int, cluster: int, n_desc: int, image_count: int) -> tuple[bool, float]:
        """Whether the ``rank``-th visited cluster fits (the nearest always does), and its estimated postings."""
        if self.deadline is None:
            return True, 0.0
        est = self._cost.estimate_postings(cluster, n_desc, image_count)
        if rank == 0:
            return True, est
        return self._cost.predict_ms(est) <= self.remaining_ms(), est

    def admits_ms(self, ms: float) -> bool:
        """Whether a further step predicted to take ``ms`` still fits."""
        return ms <= self.remaining_ms()

    def observe_cluster(self, cluster: int, *, estimated: float, actual: int, ms: float, nnz: int, n_words: int,
                        image_count: int) -> None:
        if self.deadline is not None:  # only budgeted queries train the model, as before
            self._cost.observe(cluster, estimated=estimated, actual=actual, ms=ms, nnz=nnz, n_words=n_words,
                               image_count=image_count)
