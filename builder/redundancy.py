"""Boundary redundancy: an image is also indexed, as a guest, in the clusters of its nearest gallery neighbours.

A query reaches its answer when the cluster it visits holds an image of its place.  It visits the cluster of its
best-ranked image, and that image is often a neighbour of the answer filed in another cluster.  So each image
joins, as a guest (format 1.5, SPEC.md §3.7), the clusters that hold any of its ``m`` nearest neighbours under the
router's own fused similarity (SPANN's closure assignment, with the router's neighbours in place of centroids).

``m`` is fitted per gallery: the routing self-check's reach@1 is measured for every candidate ``m`` (the routes do
not change, only what each cluster holds) against the guests it adds, and the knee of that curve is taken
(Kneedle: the point farthest above the chord of the normalised curve).  The curve is stored in the build report.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np

from vforest.format.model import ClusterGuests, ClusterIndex
from vforest.sdk.routing import ImageRouter

# neighbours per image tried by the fit (0 = no redundancy)
CANDIDATE_NEIGHBOURS = (0, 1, 2, 3, 5, 8)
MIN_GAIN = 0.005  # below this reach@1 gain over no redundancy, none is added


def nearest_neighbours(router: ImageRouter, m: int) -> np.ndarray:
    """(n, m) each image's ``m`` best-ranked other images under the router, best first (its stored rows as the
    query, itself excluded, ties to the lower index).  Costs one routing per image: O(n^2)."""
    n = int(router.starts[-1])
    m = max(0, min(int(m), n - 1))
    out = np.zeros((n, m), np.int64)
    if m == 0:
        return out
    for i in range(n):
        s, _ = router.image_scores(router.rows_of(i))
        s = np.asarray(s, np.float64)
        s[i] = -np.inf
        top = np.argpartition(-s, m - 1)[:m] if m < n else np.arange(n)
        out[i] = top[np.lexsort((top, -s[top]))][:m]
    return out


def guest_lists(neighbours: np.ndarray, m: int, image_cluster: np.ndarray, n_clusters: int) -> list[np.ndarray]:
    """Per cluster, the images (ascending) it hosts: those outside it with one of their first ``m`` neighbours in it."""
    image_cluster = np.asarray(image_cluster, np.int64)
    n = image_cluster.size
    if m <= 0 or n == 0:
        return [np.zeros(0, np.int64) for _ in range(n_clusters)]
    host = image_cluster[neighbours[:, :m]]  # (n, m) clusters of each image's neighbours
    img = np.repeat(np.arange(n, dtype=np.int64), host.shape[1])
    host = host.reshape(-1)
    keep = host != image_cluster[img]
    pairs = np.unique(host[keep] * n + img[keep])
    hosts, imgs = pairs // n, pairs % n
    return [imgs[hosts == c] for c in range(n_clusters)]


def hosts_of(guests: Sequence[np.ndarray], n_images: int) -> list[np.ndarray]:
    """Per image, the clusters that host it as a guest."""
    pairs = [(int(i), c) for c, g in enumerate(guests) for i in np.asarray(g).tolist()]
    out: list[list[int]] = [[] for _ in range(n_images)]
    for i, c in pairs:
        out[i].append(c)
    return [np.asarray(h, np.int64) for h in out]


@dataclass
class RedundancyFit:
    neighbours: int  # the chosen m
    rule: str
    curve: list  # per candidate m: guests, guests per image, self-check reach@1


def knee(points: Sequence[tuple[float, float]]) -> int:
    """Index of the knee of an increasing (cost, gain) curve: the point farthest above the chord from the first
    to the last point after both axes are scaled to [0, 1] (Kneedle, Satopää et al. 2011)."""
    x = np.array([p[0] for p in points], np.float64)
    y = np.array([p[1] for p in points], np.float64)
    if x.size <= 2 or x[-1] <= x[0] or y.max() <= y[0]:
        return 0
    xn = (x - x[0]) / (x[-1] - x[0])
    yn = (y - y[0]) / (y.max() - y[0])
    return int(np.argmax(yn - xn))


def fit_redundancy(reach_at_1, neighbours: np.ndarray, image_cluster: np.ndarray, n_clusters: int,
                   candidates: Sequence[int] = CANDIDATE_NEIGHBOURS,
                   fixed: Optional[int] = None) -> tuple[RedundancyFit, list[np.ndarray]]:
    """The knee of reach@1 against guests added.  ``reach_at_1(hosts)`` measures the self-check's reach@1 when
    image i is also held by the clusters ``hosts[i]`` (None: no frame to measure it on, so no redundancy).
    ``fixed``: take that many neighbours instead (``vforest build --redundancy M``), measured against none.
    Returns the fit and the chosen guest lists."""
    n = len(image_cluster)
    if fixed is not None:
        candidates = (0, int(fixed)) if fixed else (0,)
    if reach_at_1(hosts_of([np.zeros(0, np.int64)] * n_clusters, n)) is None:
        m = int(fixed or 0)
        why = f"set: {m} neighbour(s)" if fixed else "no redundancy"
        return (RedundancyFit(m, f"{why}: no held-out frame has another image of its place to measure reach on", []),
                guest_lists(neighbours, m, image_cluster, n_clusters))
    curve, lists = [], []
    for m in candidates:
        g = guest_lists(neighbours, m, image_cluster, n_clusters)
        total = int(sum(len(x) for x in g))
        curve.append({"neighbours": int(m), "guests": total, "guests_per_image": total / max(n, 1),
                      "reach_at_1": float(reach_at_1(hosts_of(g, n)))})
        lists.append(g)
    if fixed is not None:
        j, how = len(curve) - 1, "set"
    else:
        j, how = knee([(c["guests"], c["reach_at_1"]) for c in curve]), "knee of reach@1 against guests"
        if curve[j]["reach_at_1"] - curve[0]["reach_at_1"] < MIN_GAIN:
            j = 0
    c, base = curve[j], curve[0]["reach_at_1"]
    if j == 0 and fixed is None:
        rule = (f"no redundancy: the best candidate gains {max(x['reach_at_1'] for x in curve) - base:.3f} reach@1 "
                f"(self-check {base:.3f})")
    else:
        rule = (f"{how}: {c['neighbours']} neighbour(s), {c['guests_per_image']:.2f} guests per image, self-check "
                f"reach@1 {base:.3f} -> {c['reach_at_1']:.3f}")
    return RedundancyFit(int(c["neighbours"]), rule, curve), lists[j]


def guest_index(host: ClusterIndex, guests: np.ndarray, descriptors: Sequence[np.ndarray],
                keypoints: Optional[Sequence[np.ndarray]], units_per_pixel: int) -> Optional[ClusterGuests]:
    """The host cluster's record of its guests: their words in the host's tree, tf-idf weighted by the host's idf
    (so a guest scores as a member would), and their geometry in the host's words.  None when there are none."""
    from .vocabulary import build_cluster_index

    guests = np.asarray(guests, np.int64)
    if guests.size == 0:
        return None
    index = build_cluster_index(host.tree, [descriptors[i] for i in guests], 0, idf=host.idf,
                                keypoints=None if keypoints is None else [keypoints[i] for i in guests],
                                units_per_pixel=units_per_pixel)
    return ClusterGuests(images=guests.astype(np.uint32), inverted=index.inverted, image_norms_l1=index.image_norms_l1,
                         image_norms_l2=index.image_norms_l2, geometry=index.geometry)
