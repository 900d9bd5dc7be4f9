"""Decomposition of the database into k clusters of global descriptors.

Algorithms (scikit-learn):

* ``"kmeans"``    -- Lloyd k-means with *random* initialisation (``KMeans(init="random")``),
* ``"kmeans++"``  -- Lloyd k-means with k-means++ seeding (``KMeans(init="k-means++")``),
* ``"minibatch"`` -- ``MiniBatchKMeans`` (k-means++ seeding, mini-batches of 1024).

All three minimise the squared *L2* distortion (k-means inertia), so centroids
are per-cluster means of the final (float16-rounded) global descriptors.  For
the paper preset (flattened pool5, L1 distance) the centroids are computed the
same way -- L2 k-means means -- and the *query* is routed with the L1 distance
(``Decomposition.distance = "l1"``), as in the paper, which compares CNN
descriptors with L1.  The build report records ``route_agreement``: the
fraction of database images whose nearest centroid under the routing distance
is the cluster k-means assigned them to (1.0 for L2 by construction).

Choosing k automatically (``k="auto"``)
---------------------------------------
1. Candidate range: ``k_min .. min(k_max, n // min_cluster_images)`` in steps of
   ``k_step`` (defaults 2..50, step 1, at least 20 images per cluster on
   average).  When that range is empty (fewer than ``2 * min_cluster_images``
   images) the flat baseline ``k = 1`` is used.
2. Each candidate is fitted with the chosen algorithm and seed; its distortion
   D(k) is recorded.
3. Elbow (Kneedle, Satopaa et al. 2011): k and D are rescaled to [0, 1] over
   the range and the elbow is the k where the straight chord from the first to
   the last point lies furthest *above* the curve.
4. Balance floor: balance(k) = n / (k * largest cluster) must be at least
   ``balance_floor`` (default 0.25).  If the elbow falls below the floor, the
   candidate closest to the elbow (ties: the smaller k) that meets the floor is
   taken; if none meets it, the most balanced candidate.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field
from typing import Optional, Sequence, Union

import numpy as np

from vforest.format.model import Decomposition

from .errors import DecompositionError

ALGORITHMS = ("kmeans", "kmeans++", "minibatch")


@dataclass
class SweepPoint:
    k: int
    algorithm: str
    distortion: float
    balance: float
    seconds: float
    n_nonempty: int
    labels: Optional[np.ndarray] = field(default=None, repr=False, compare=False)  # kept for the reach check
    reach: Optional[dict] = None  # routing self-check of this partition (builder.routing_fit.attach_reach)

    def to_dict(self) -> dict:
        out = {
            "k": self.k,
            "algorithm": self.algorithm,
            "distortion": self.distortion,
            "balance": self.balance,
            "seconds": round(self.seconds, 4),
            "n_nonempty": self.n_nonempty,
        }
        if self.reach is not None:
            out["reach"] = self.reach
        return out


@dataclass
class DecompositionResult:
    decomposition: Decomposition
    labels: np.ndarray  # (n,) int64 cluster of each input row
    sweep: list[SweepPoint] = field(default_factory=list)  # filled when k was chosen automatically
    rule: str = ""  # how k was chosen, in words
    warnings: list[str] = field(default_factory=list)
    route_agreement: float = 1.0


def balance_of(sizes: np.ndarray) -> float:
    """n / (k * largest cluster): 1.0 when all clusters have the same size."""
    sizes = np.asarray(sizes, np.int64)
    if sizes.size == 0 or sizes.max() == 0:
        return 0.0
    return float(sizes.sum() / (sizes.size * sizes.max()))


def _check_input(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x)
    if x.ndim != 2 or x.shape[0] == 0 or x.shape[1] == 0:
        raise DecompositionError(f"decomposition needs a non-empty (n, dim) descriptor matrix, got shape {x.shape}")
    x = np.ascontiguousarray(x, dtype=np.float32)
    if not np.isfinite(x).all():
        raise DecompositionError("global descriptors contain NaN or inf; the CNN output is invalid for some image")
    return x


def _n_distinct(x: np.ndarray) -> int:
    return int(np.unique(x, axis=0).shape[0])


def fit(x: np.ndarray, k: int, algorithm: str = "kmeans++", *, seed: int = 0):
    """Fit one clustering; returns (centroids float32 (k,dim), labels int64 (n,), inertia float)."""
    if algorithm not in ALGORITHMS:
        raise DecompositionError(f"unknown decomposition algorithm {algorithm!r}; use one of {', '.join(ALGORITHMS)}")
    n = x.shape[0]
    if k < 1:
        raise DecompositionError(f"the number of clusters must be at least 1, got {k}")
    if k > n:
        raise DecompositionError(
            f"cannot split {n} image(s) into {k} clusters: k must be at most the number of images ({n}); "
            f"use --clusters {n} or fewer, or --clusters auto"
        )
    if k == 1:
        c = x.astype(np.float64).mean(axis=0, keepdims=True)
        inertia = float(((x.astype(np.float64) - c) ** 2).sum())
        return c.astype(np.float32), np.zeros(n, np.int64), inertia
    distinct = _n_distinct(x)
    if k > distinct:
        raise DecompositionError(
            f"cannot make {k} clusters: only {distinct} of the {n} global descriptors are distinct "
            f"(duplicate or blank images?); use --clusters {distinct} or fewer"
        )
    from sklearn.cluster import KMeans, MiniBatchKMeans
    from threadpoolctl import threadpool_limits

    # Small problems run single-threaded: OpenMP spin-waiting on a busy 2-core machine costs far
    # more than it saves (results do not depend on the thread count).
    limit = 1 if n * x.shape[1] * k < 50_000_000 else None
    with warnings.catch_warnings(), threadpool_limits(limits=limit):
        warnings.simplefilter("ignore")  # ConvergenceWarning etc.: we check the outcome ourselves
        if algorithm == "minibatch":
            model = MiniBatchKMeans(n_clusters=k, init="k-means++", n_init="auto", batch_size=1024, random_state=seed)
        else:
            init = "random" if algorithm == "kmeans" else "k-means++"
            model = KMeans(n_clusters=k, init=init, n_init="auto", random_state=seed)
        model.fit(x)
    labels = np.asarray(model.labels_, np.int64)
    centroids = np.asarray(model.cluster_centers_, np.float32)
    return centroids, labels, float(model.inertia_)


def _drop_empty(centroids: np.ndarray, labels: np.ndarray, x: np.ndarray):
    """Renumber clusters so none is empty; recompute centroids as means of the members."""
    k = centroids.shape[0]
    sizes = np.bincount(labels, minlength=k)
    keep = np.flatnonzero(sizes > 0)
    if keep.size == k:
        return centroids, labels, []
    remap = -np.ones(k, np.int64)
    remap[keep] = np.arange(keep.size)
    labels = remap[labels]
    centroids = np.stack([x[labels == j].astype(np.float64).mean(axis=0) for j in range(keep.size)]).astype(np.float32)
    return centroids, labels, [f"k-means left {k - keep.size} cluster(s) empty; they were dropped (k={keep.size})"]


def _route_agreement(x: np.ndarray, centroids: np.ndarray, labels: np.ndarray, distance: str) -> float:
    if distance == "l2" or centroids.shape[0] == 1:
        return 1.0
    dec = Decomposition("", centroids.shape[0], distance, centroids, np.zeros(0), 0.0, 0.0)
    return float((assign(dec, x) == labels).mean())


def sweep(
    x: np.ndarray,
    ks: Sequence[int],
    algorithms: Sequence[str] = ALGORITHMS,
    *,
    seed: int = 0,
    progress=None,
    keep_labels: bool = False,
) -> list[SweepPoint]:
    """Distortion and balance of every (algorithm, k) pair (the paper's Fig. 5); ``keep_labels`` keeps each
    partition on its point."""
    x = _check_input(x)
    points: list[SweepPoint] = []
    for algorithm in algorithms:
        for k in ks:
            t0 = time.perf_counter()
            _, labels, inertia = fit(x, int(k), algorithm, seed=seed)
            sizes = np.bincount(labels, minlength=int(k))
            points.append(
                SweepPoint(
                    k=int(k),
                    algorithm=algorithm,
                    distortion=inertia,
                    balance=balance_of(sizes[sizes > 0]) if (sizes > 0).any() else 0.0,
                    seconds=time.perf_counter() - t0,
                    n_nonempty=int((sizes > 0).sum()),
                    labels=labels if keep_labels else None,
                )
            )
            if progress is not None:
                progress.update(1)
    return points


def choose_k(points: Sequence[SweepPoint], *, balance_floor: float = 0.25) -> tuple[int, str]:
    """Elbow of distortion with a balance floor (see the module docstring). Returns (k, rule text)."""
    pts = sorted(points, key=lambda p: p.k)
    if not pts:
        raise DecompositionError("choose_k needs at least one sweep point")
    if len(pts) == 1:
        return pts[0].k, f"only candidate k={pts[0].k}"
    ks = np.array([p.k for p in pts], np.float64)
    d = np.array([p.distortion for p in pts], np.float64)
    kn = (ks - ks[0]) / (ks[-1] - ks[0])
    span = d.max() - d.min()
    dn = (d - d.min()) / span if span > 0 else np.zeros_like(d)
    chord = dn[0] + (dn[-1] - dn[0]) * kn
    gap = chord - dn
    elbow_i = int(np.argmax(gap))  # first maximum -> smaller k on ties
    elbow = pts[elbow_i]
    if elbow.balance >= balance_floor:
        return elbow.k, f"elbow of distortion at k={elbow.k} (balance {elbow.balance:.3f} >= floor {balance_floor})"
    ok = [p for p in pts if p.balance >= balance_floor]
    if ok:
        best = min(ok, key=lambda p: (abs(p.k - elbow.k), p.k))
        return best.k, (
            f"elbow at k={elbow.k} has balance {elbow.balance:.3f} < floor {balance_floor}; "
            f"nearest k meeting the floor: k={best.k} (balance {best.balance:.3f})"
        )
    best = max(pts, key=lambda p: (p.balance, -p.k))
    return best.k, (
        f"elbow at k={elbow.k} has balance {elbow.balance:.3f}; no k meets the floor {balance_floor}; "
        f"most balanced: k={best.k} (balance {best.balance:.3f})"
    )


def auto_range(n: int, *, k_min: int = 2, k_max: int = 50, k_step: int = 1, min_cluster_images: int = 20) -> list[int]:
    hi = min(k_max, n // max(1, min_cluster_images), n)
    lo = max(1, k_min)
    if hi < lo:
        return []
    return list(range(lo, hi + 1, max(1, k_step)))


def run_decomposition(
    x: np.ndarray,
    k: Union[int, str] = "auto",
    *,
    algorithm: str = "kmeans++",
    distance: str = "l2",
    seed: int = 0,
    k_min: int = 2,
    k_max: int = 50,
    k_step: int = 1,
    min_cluster_images: int = 20,
    balance_floor: float = 0.25,
    progress=None,
    places: Optional[Sequence[str]] = None,
    held_out: Optional[Sequence[int]] = None,
    auto_reach: Optional[float] = None,
) -> DecompositionResult:
    """Cluster the rows of ``x`` (n, dim) into k groups; k may be an int or ``"auto"``.

    ``"auto"`` with ``places`` and ``held_out`` (input indices) chooses k by measured reach and speed
    (:func:`vforest.builder.routing_fit.choose_k_by_reach`); without them, or when no held-out frame has another
    image of its place, by the elbow of distortion with the balance floor."""
    x = _check_input(x)
    if algorithm not in ALGORITHMS:
        raise DecompositionError(f"unknown decomposition algorithm {algorithm!r}; use one of {', '.join(ALGORITHMS)}")
    if distance not in ("l1", "l2"):
        raise DecompositionError(f"unknown routing distance {distance!r}; use 'l1' or 'l2'")
    n = x.shape[0]
    points: list[SweepPoint] = []
    if isinstance(k, str):
        if k != "auto":
            raise DecompositionError(f"clusters must be a positive integer or 'auto', got {k!r}")
        ks = auto_range(n, k_min=k_min, k_max=k_max, k_step=k_step, min_cluster_images=min_cluster_images)
        distinct = _n_distinct(x)
        ks = [kk for kk in ks if kk <= distinct]
        if not ks:
            k_final, rule = 1, (
                f"auto: {n} images < 2 x {min_cluster_images} images per cluster (or range {k_min}..{k_max} empty): "
                "flat baseline k=1"
            )
        else:
            by_reach = places is not None and held_out is not None and len(held_out) > 0
            points = sweep(x, ks, [algorithm], seed=seed, progress=progress, keep_labels=by_reach)
            chosen = None
            if by_reach:
                from .routing_fit import AUTO_REACH, attach_reach, choose_k_by_reach

                target = AUTO_REACH if auto_reach is None else float(auto_reach)
                attach_reach(points, x, places, held_out, distance=distance, target=target)
                chosen = choose_k_by_reach(points, target)
            k_final, rule = chosen if chosen is not None else choose_k(points, balance_floor=balance_floor)
            rule = f"auto over k={ks[0]}..{ks[-1]} step {max(1, k_step)}: " + rule
    else:
        k_final, rule = int(k), f"fixed k={int(k)}"
    centroids, labels, inertia = fit(x, k_final, algorithm, seed=seed)
    centroids, labels, notes = _drop_empty(centroids, labels, x)
    sizes = np.bincount(labels, minlength=centroids.shape[0]).astype(np.int64)
    dec = Decomposition(
        algorithm=algorithm,
        k=int(centroids.shape[0]),
        distance=distance,
        centroids=np.ascontiguousarray(centroids, np.float32),
        cluster_sizes=sizes,
        balance=balance_of(sizes),
        distortion=float(inertia),
        seed=int(seed),
    )
    return DecompositionResult(
        decomposition=dec,
        labels=labels,
        sweep=points,
        rule=rule,
        warnings=notes,
        route_agreement=_route_agreement(x, dec.centroids, labels, distance),
    )


def decompose(
    x: np.ndarray,
    k: Union[int, str] = "auto",
    *,
    algorithm: str = "kmeans++",
    distance: str = "l2",
    seed: int = 0,
    **kwargs,
) -> Decomposition:
    """Convenience wrapper: just the :class:`Decomposition` (see :func:`run_decomposition`)."""
    return run_decomposition(x, k, algorithm=algorithm, distance=distance, seed=seed, **kwargs).decomposition


def assign(decomposition: Decomposition, x: np.ndarray) -> np.ndarray:
    """Nearest centroid of each row of x under the decomposition's routing distance (the runtime's)."""
    from vforest.sdk.routing import distances_to

    x = _check_input(x)
    return distances_to(x, decomposition.centroids, decomposition.distance).argmin(axis=1).astype(np.int64)
