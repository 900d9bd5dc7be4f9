"""Fit the router from the gallery itself: the local aggregate, the fitted auto rule ("auto" visiting), the self-check.

Held-out gallery frames are routed with themselves excluded, through the runtime's own router
(:class:`vforest.sdk.routing.ImageRouter`); a frame is *reached* at rank r when the r-th cluster of its route
holds another image of its place.  From their routes:

* ``reach_at_1``: how often the first cluster holds the answer (the self-check, stored and printed);
* ``auto_images``: the fewest best-ranked images whose clusters hold the answer for :data:`AUTO_REACH` of the
  frames that have one ("auto" visits those clusters), and ``auto_max_visit``, the most clusters that took;
* the reach and mean clusters visited that this rule gives on the same frames.

The frames keep their neighbours in the gallery (leave-one-out), so on a query set from new walks or a new
camera the measured reach is lower: the self-check is an estimate, and the build says when it is weak.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Callable, Optional, Sequence

import numpy as np

from vforest.format.model import LocalAggregate, Routing
from vforest.format.validate import MAX_AUTO_IMAGES
from vforest.sdk.query import DEFAULT_VISIT
from vforest.sdk.routing import ImageRouter, auto_visit_count, kth_best

# "auto" visits enough clusters to reach the answer for this share of held-out frames: a speed/accuracy choice
# (BuildConfig.auto_reach, `vforest build --auto-reach`); unreached queries cost at most this share of answers
AUTO_REACH = 0.97
TOP_IMAGES = 2048  # best image scores kept per held-out frame (auto_images is fitted below this)
WEAK_REACH = 0.80  # below this self-check reach@1 the build warns
# --clusters auto considers only the k whose "auto" rule visits at most this many clusters per query on average
# (when any does): each visit costs a whole tree descent, which images searched does not count
MAX_MEAN_VISIT = 2.0


@dataclass
class RouteSample:
    """One held-out frame's route: cluster scores in route order, the rank of the first right cluster, and its
    best image scores."""

    ordered_scores: np.ndarray  # (m,) float32
    right_rank: Optional[int]  # None: no other image of its place in any cluster
    top_images: np.ndarray = None  # (<= TOP_IMAGES,) float32, best first
    clusters: np.ndarray = None  # (m,) the route's cluster ids, in route order
    place_images: np.ndarray = None  # the other images of its place (bundle order)

    def visits(self, auto_images: int, max_visit: int) -> int:
        return auto_visit_count(self.ordered_scores, kth_best(self.top_images, auto_images), max_visit)

    def images_needed(self) -> Optional[int]:
        """The fewest best-ranked images whose clusters include the right one (None: not reachable)."""
        if self.right_rank is None:
            return None
        return int(np.count_nonzero(self.top_images >= self.ordered_scores[self.right_rank])) or 1


def _right_rank(order: np.ndarray, place_images: np.ndarray, image_cluster: np.ndarray,
                hosts: Optional[Sequence[np.ndarray]]) -> Optional[int]:
    """Rank in ``order`` of the first cluster holding (as a member, or as a guest by ``hosts``) one of ``place_images``."""
    right = {int(image_cluster[j]) for j in place_images}
    if hosts is not None:
        right.update(int(c) for j in place_images for c in hosts[int(j)])
    return next((k for k, c in enumerate(order) if int(c) in right), None)


def route_samples(router: ImageRouter, places: Sequence[str], held_out: Sequence[int],
                  exclusions: Optional[Callable[[int], np.ndarray]] = None) -> list[RouteSample]:
    """Route each held-out frame (its own stored signals stand in for a photo) with itself excluded, or with the
    images ``exclusions(i)`` names (e.g. its whole walk, as a photo from a new walk); clusters hold their members
    only (:func:`with_hosts` adds guests)."""
    image_cluster = np.repeat(np.arange(len(router.starts) - 1), np.diff(router.starts))
    by_place: dict[str, list[int]] = {}
    for j, p in enumerate(places):
        by_place.setdefault(p, []).append(j)
    out = []
    mask = np.ones(len(places), bool)
    for i in held_out:
        i = int(i)
        gone = np.asarray([i] if exclusions is None else exclusions(i), np.int64)
        mask[gone] = False
        r = router.route(router.rows_of(i), mask)
        others = np.array([j for j in by_place[places[i]] if mask[j]], np.int64)
        mask[gone] = True
        top = -np.sort(-r.image_scores[np.isfinite(r.image_scores)])[:TOP_IMAGES]
        order = np.asarray(r.order)
        out.append(RouteSample(r.cluster_scores[r.order], _right_rank(order, others, image_cluster, None),
                               top.astype(np.float32), order, others))
    return out


def with_hosts(samples: Sequence[RouteSample], starts: np.ndarray, hosts: Sequence[np.ndarray]) -> list[RouteSample]:
    """The same routes when images are also held by ``hosts`` (routes do not change; what clusters hold does)."""
    image_cluster = np.repeat(np.arange(len(starts) - 1), np.diff(starts))
    return [RouteSample(s.ordered_scores, _right_rank(s.clusters, s.place_images, image_cluster, hosts), s.top_images,
                        s.clusters, s.place_images) for s in samples]


def fit_auto(samples: Sequence[RouteSample], n_clusters: int, target: float = AUTO_REACH) -> tuple[int, int]:
    """(auto_images, auto_max_visit): the fewest best-ranked images whose clusters reach ``target`` of the
    reachable frames, and the most clusters any frame then visits.  With no reachable frame there is nothing to
    fit: "auto" then visits the clusters a bundle without fitted routing visits (:data:`DEFAULT_VISIT`)."""
    need = np.array([s.images_needed() for s in samples if s.right_rank is not None], np.int64)
    if n_clusters <= 1:
        return 1, 1
    if need.size == 0:
        return MAX_AUTO_IMAGES, min(DEFAULT_VISIT, n_clusters)
    covered = max(1, int(np.ceil(target * need.size - 1e-9)))  # frames the choice must reach
    m = int(np.sort(need)[covered - 1])
    return m, int(max(s.visits(m, n_clusters) for s in samples))


def self_check(samples: Sequence[RouteSample], auto_images: int, max_visit: int) -> dict:
    """reach@1, and the reach and mean clusters of "auto" visiting, over the frames that have an answer."""
    ok = [s for s in samples if s.right_rank is not None]
    if not ok:
        return {"queries": 0, "reason": "no held-out gallery frame has another image of its place"}
    visits = [s.visits(auto_images, max_visit) for s in ok]
    return {
        "queries": len(ok),
        "reach_at_1": float(np.mean([s.right_rank == 0 for s in ok])),
        "reach_at_2": float(np.mean([s.right_rank <= 1 for s in ok])),
        "reach_auto": float(np.mean([s.right_rank < v for s, v in zip(ok, visits)])),
        "mean_visit_auto": float(np.mean(visits)),
    }


def partition_layout(labels: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A partition laid out as a bundle lays out its images (by cluster, then input order): ``order`` (bundle
    position -> input index), ``pos`` (input index -> bundle position), cluster ``sizes`` and ``starts`` (k + 1,)."""
    labels = np.asarray(labels, np.int64)
    k = int(labels.max()) + 1 if labels.size else 1
    order = np.lexsort((np.arange(labels.size), labels))
    pos = np.empty_like(order)
    pos[order] = np.arange(order.size)
    sizes = np.bincount(labels, minlength=k)
    return order, pos, sizes, np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)


def partition_reach(x: np.ndarray, labels: np.ndarray, places: Sequence[str], held_out: Sequence[int], *,
                    distance: str = "l2", target: float = AUTO_REACH) -> dict:
    """The routing self-check of one partition of the gallery, with the CNN descriptor alone (the local aggregate is
    trained later, on the chosen partition): reach@1, the fitted "auto" rule, and the clusters and images a query
    searches under it.  ``x``, ``labels``, ``places`` in input order; ``held_out`` input indices."""
    order, pos, sizes, starts = partition_layout(labels)
    k = sizes.size
    router = ImageRouter(starts, [(np.asarray(x, np.float32)[order], "l1" if distance == "l1" else "l2")])
    samples = route_samples(router, [places[int(i)] for i in order], [int(pos[int(i)]) for i in held_out])
    auto_images, max_visit = fit_auto(samples, k, target=target)
    check = self_check(samples, auto_images, max_visit)
    ok = [s for s in samples if s.right_rank is not None]
    if ok:
        searched = [int(sizes[s.clusters[:s.visits(auto_images, max_visit)]].sum()) for s in ok]
        check["mean_images_auto"] = float(np.mean(searched))
    check["auto_images"] = int(auto_images)
    return check


def attach_reach(points, x: np.ndarray, places: Sequence[str], held_out: Sequence[int], *, distance: str = "l2",
                 target: float = AUTO_REACH) -> None:
    """Each sweep point's :func:`partition_reach` from the partition it kept (``sweep(..., keep_labels=True)``),
    which is then dropped."""
    for p in points:
        p.reach = partition_reach(x, p.labels, places, held_out, distance=distance, target=target)
        p.labels = None


def choose_k_by_reach(points, target: float = AUTO_REACH, max_mean_visit: float = MAX_MEAN_VISIT) -> Optional[tuple[int, str]]:
    """Among the sweep points whose fitted "auto" rule (which reaches ``target`` of the held-out frames at every k)
    visits at most ``max_mean_visit`` clusters per query on average (all points when none does), the one searching
    the fewest images per query; within 5 % of that, the one visiting fewest clusters (each visit costs a tree
    descent), then the smaller k.  None when no point has a reach check."""
    ok = [p for p in points if p.reach and p.reach.get("queries") and "mean_images_auto" in p.reach]
    if not ok:
        return None
    ok = [p for p in ok if p.reach["mean_visit_auto"] <= max_mean_visit] or ok
    least = min(p.reach["mean_images_auto"] for p in ok)
    near = [p for p in ok if p.reach["mean_images_auto"] <= 1.05 * least]
    best = min(near, key=lambda p: (p.reach["mean_visit_auto"], p.k))
    r = best.reach
    return best.k, (f"fewest images searched at {100 * target:.0f} % reach and <= {max_mean_visit:g} clusters visited: k={best.k} (self-check reach@1 "
                    f"{r['reach_at_1']:.3f}, auto {r['mean_visit_auto']:.2f} clusters and {r['mean_images_auto']:.0f} "
                    f"images per query, CNN router over {r['queries']} held-out frames)")


def weak_routing_warning(check: dict, n_clusters: int) -> Optional[str]:
    """The plain-words warning the build prints when routing is weak (None when it is not): for the held-out
    frames, else for the same frames with their whole walk left out (photos from a walk the gallery lacks)."""
    if n_clusters <= 1:
        return None
    r = check.get("reach_at_1")
    if r is not None and r < WEAK_REACH:
        return (f"routing found the right cluster for {100 * r:.0f} % of self-check frames: use fewer clusters "
                f"(--clusters) or visit more (--visit)")
    w = check.get("new_walk_reach_at_1")
    if w is not None and w < WEAK_REACH:
        return (f"for photos from walks not in the gallery, routing found the right cluster for {100 * w:.0f} % of "
                f"self-check frames (their walk left out): use fewer clusters (--clusters) or visit more (--visit)")
    return None


def new_walk_check(router: ImageRouter, places: Sequence[str], held_out: Sequence[int], walks: Sequence[Optional[str]],
                   auto_images: int, max_visit: int, starts: np.ndarray, hosts=None) -> dict:
    """The self-check again, each held-out frame routed with its whole walk left out (bundle order; ``walks`` None
    where unknown; frames without walk mates are skipped): what photos from a new walk see.  Keys prefixed
    ``new_walk_``; empty when no frame has walk mates."""
    from .hierarchy import walk_mates, with_walk_mates

    mates = walk_mates(walks)
    frames = with_walk_mates(held_out, mates)
    if not frames:
        return {}
    samples = route_samples(router, places, frames, exclusions=lambda i: mates[i])
    if hosts is not None:
        samples = with_hosts(samples, starts, hosts)
    check = self_check(samples, auto_images, max_visit)
    if not check.get("queries"):
        return {}
    return {"new_walk_" + k: v for k, v in check.items() if k in ("queries", "reach_at_1", "reach_auto", "mean_visit_auto")}


def fit_routing(image_descriptors: np.ndarray, local: Sequence[np.ndarray], layout: str, starts: np.ndarray,
                places: Sequence[str], *, seed: int, held_out: Sequence[int], with_aggregate: bool = True,
                distance: str = "l2", auto_reach: float = AUTO_REACH, redundancy="auto",
                walks: Optional[Sequence[Optional[str]]] = None) -> tuple[Routing, dict, list[np.ndarray]]:
    """The bundle's :class:`Routing` (images router; aggregate trained on ``local`` when ``with_aggregate``), the
    report (aggregate size, redundancy curve, fitted auto rule, self-check) and each cluster's guests (bundle order;
    ``redundancy``: "auto" fits the neighbours per image (:mod:`.redundancy`), an int sets them, 0 adds none).
    With ``walks`` (bundle order) the self-check also routes the held-out frames with their walk left out
    (:func:`new_walk_check`); the fitted auto rule stays the one from frames with only themselves left out."""
    agg: Optional[LocalAggregate] = None
    report: dict = {"router": "images", "held_out": len(held_out), "auto_reach_target": float(auto_reach)}
    signals = [np.asarray(image_descriptors, np.float32)]
    kinds = ["l1" if distance == "l1" else "l2"]
    if with_aggregate and any(len(d) for d in local):
        from .aggregate import train_local_aggregate

        agg = train_local_aggregate(list(local), layout, seed=seed)
        signals.append(np.asarray(agg.image_descriptors, np.float32))
        kinds.append("cos")
        report["aggregate"] = {"kind": agg.kind, "words": int(agg.codebook.shape[0]), "dim": agg.dim}
    router = ImageRouter(starts, list(zip(signals, kinds)))
    k = len(starts) - 1
    samples = route_samples(router, places, held_out)
    guests: list[np.ndarray] = [np.zeros(0, np.int64) for _ in range(k)]
    hosts = None  # per image, the clusters that hold it as a guest
    if redundancy != 0 and k > 1:
        from .redundancy import CANDIDATE_NEIGHBOURS, fit_redundancy, hosts_of, nearest_neighbours

        image_cluster = np.repeat(np.arange(k), np.diff(starts))

        def reach_at_1(hosts):
            ok = [s for s in with_hosts(samples, starts, hosts) if s.right_rank is not None]
            return float(np.mean([s.right_rank == 0 for s in ok])) if ok else None

        m_max = max(CANDIDATE_NEIGHBOURS) if redundancy == "auto" else int(redundancy)
        fit, guests = fit_redundancy(reach_at_1, nearest_neighbours(router, m_max), image_cluster, k,
                                     fixed=None if redundancy == "auto" else int(redundancy))
        report["redundancy"] = {"neighbours": fit.neighbours, "rule": fit.rule, "curve": fit.curve,
                                "guests": int(sum(len(g) for g in guests))}
        plain_max_visit = fit_auto(samples, k, target=auto_reach)[1]
        hosts = hosts_of(guests, int(starts[-1]))
        samples = with_hosts(samples, starts, hosts)
    auto_images, max_visit = fit_auto(samples, k, target=auto_reach)
    if guests and any(len(g) for g in guests):
        # guests let "auto" reach the target in fewer clusters; the cap keeps the room the clusters alone need, so
        # verification can still send an unverified query one cluster further (SPEC.md §3.5)
        max_visit = max(max_visit, plain_max_visit)
    check = self_check(samples, auto_images, max_visit)
    if walks is not None and k > 1:
        check.update(new_walk_check(router, places, held_out, walks, auto_images, max_visit, starts, hosts))
    # without a reachable held-out frame fit_auto has nothing to fit: "auto" then visits the nearest clusters
    fitted = k > 1 and any(s.right_rank is not None for s in samples)
    report.update(auto_images=auto_images, auto_max_visit=max_visit, auto_fitted=fitted, self_check=check)
    routing = Routing(router="images", aggregate=agg, auto_images=auto_images, auto_max_visit=max(1, min(max_visit, k)),
                      self_check_json=json.dumps(check, sort_keys=True, separators=(",", ":")))
    return routing, report, guests
