"""Fit the router from the gallery itself: the local aggregate, the "auto" visiting margin, and the self-check.

Held-out gallery frames are routed with themselves excluded, through the runtime's own router
(:class:`vforest.sdk.routing.ImageRouter`); a frame is *reached* at rank r when the r-th cluster of its route
holds another image of its place.  From their routes:

* ``reach_at_1``: how often the first cluster holds the answer (the self-check, stored and printed);
* ``auto_margin``: the smallest margin (fused-score units) under which "auto" visiting reaches the answer for
  :data:`AUTO_REACH` of the frames that have one, and ``auto_max_visit``, the most clusters that took;
* the reach and mean clusters visited that this margin gives on the same frames.

The frames keep their neighbours in the gallery (leave-one-out), so on a query set from new walks or a new
camera the measured reach is lower: the self-check is an estimate, and the build says when it is weak.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np

from vforest.format.model import LocalAggregate, Routing
from vforest.sdk.routing import ImageRouter, auto_visit_count, nearest_first

AUTO_REACH = 0.99  # "auto" visits enough clusters to reach the answer for this share of held-out frames
WEAK_REACH = 0.80  # below this self-check reach@1 the build warns


@dataclass
class RouteSample:
    """One held-out frame's route: cluster scores in route order and the rank of the first right cluster."""

    ordered_scores: np.ndarray  # (m,) float32
    right_rank: Optional[int]  # None: no other image of its place in any cluster


def route_samples(router: ImageRouter, signals: Sequence[np.ndarray], places: Sequence[str], held_out: Sequence[int]) -> list[RouteSample]:
    """Route each held-out frame (its own stored signals stand in for a photo) with itself excluded."""
    image_cluster = np.repeat(np.arange(len(router.starts) - 1), np.diff(router.starts))
    by_place: dict[str, list[int]] = {}
    for j, p in enumerate(places):
        by_place.setdefault(p, []).append(j)
    out = []
    mask = np.ones(len(places), bool)
    for i in held_out:
        i = int(i)
        scores, _ = router.image_scores([np.asarray(s[i], np.float32) for s in signals])
        mask[i] = False
        cs = router.cluster_scores(scores, mask)
        mask[i] = True
        order = nearest_first(-cs)
        order = order[np.isfinite(cs[order])]
        right = {int(image_cluster[j]) for j in by_place[places[i]] if j != i}
        rank = next((r for r, c in enumerate(order) if int(c) in right), None)
        out.append(RouteSample(cs[order], rank))
    return out


def fit_auto(samples: Sequence[RouteSample], n_clusters: int, target: float = AUTO_REACH) -> tuple[float, int]:
    """(auto_margin, auto_max_visit): the smallest margin that reaches ``target`` of the reachable frames."""
    gaps = np.array([float(s.ordered_scores[0] - s.ordered_scores[s.right_rank]) for s in samples
                     if s.right_rank is not None], np.float64)
    if gaps.size == 0 or n_clusters <= 1:
        return 0.0, 1
    need_n = max(1, int(np.ceil(target * gaps.size - 1e-9)))  # frames whose gap the margin must cover
    margin = float(np.sort(gaps)[need_n - 1])
    need = [auto_visit_count(s.ordered_scores, margin, n_clusters) for s in samples]
    return margin, int(max(need))


def self_check(samples: Sequence[RouteSample], margin: float, max_visit: int) -> dict:
    """reach@1, and the reach and mean clusters of "auto" visiting, over the frames that have an answer."""
    ok = [s for s in samples if s.right_rank is not None]
    if not ok:
        return {"queries": 0}
    visits = [auto_visit_count(s.ordered_scores, margin, max_visit) for s in ok]
    return {
        "queries": len(ok),
        "reach_at_1": float(np.mean([s.right_rank == 0 for s in ok])),
        "reach_at_2": float(np.mean([s.right_rank <= 1 for s in ok])),
        "reach_auto": float(np.mean([s.right_rank < v for s, v in zip(ok, visits)])),
        "mean_visit_auto": float(np.mean(visits)),
    }


def weak_routing_warning(check: dict, n_clusters: int) -> Optional[str]:
    """The plain-words warning the build prints when routing is weak (None when it is not)."""
    r = check.get("reach_at_1")
    if r is None or n_clusters <= 1 or r >= WEAK_REACH:
        return None
    return (f"routing found the right cluster for {100 * r:.0f} % of self-test frames: use fewer clusters "
            f"(--clusters) or visit more (--visit)")


def fit_routing(image_descriptors: np.ndarray, local: Sequence[np.ndarray], layout: str, starts: np.ndarray,
                places: Sequence[str], *, seed: int, held_out: Sequence[int], with_aggregate: bool = True,
                distance: str = "l2") -> tuple[Routing, dict]:
    """The bundle's :class:`Routing` (images router; aggregate trained on ``local`` when ``with_aggregate``) and
    the report: aggregate size, fitted margin, self-check."""
    agg: Optional[LocalAggregate] = None
    report: dict = {"router": "images", "held_out": len(held_out)}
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
    samples = route_samples(router, signals, places, held_out)
    margin, max_visit = fit_auto(samples, k)
    check = self_check(samples, margin, max_visit)
    report.update(auto_margin=margin, auto_max_visit=max_visit, self_check=check)
    routing = Routing(router="images", aggregate=agg, auto_margin=margin, auto_max_visit=max(1, min(max_visit, k)),
                      self_check_json=json.dumps(check, sort_keys=True, separators=(",", ":")))
    return routing, report
