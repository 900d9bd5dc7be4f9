"""`vforest eval`: evaluate a bundle on a dataset (Recall@k, mAP, UKBench score, φ, latency).

    vforest eval --dataset ie_tower --bundle site.vfb [--protocol given|cross-clip]
                 [--visit L|auto] [--top-k 10] [--limit N] [--json out.json] [--trace eval.rrd]
    vforest eval --dataset walks.csv --levels site,deck,area --bundle site.vfb --protocol walk
                 [--filter-level deck] [--limit-walks N] [--json out.json]

Options a protocol does not use are refused, not ignored; output paths are checked before the run.

The bundle's images are matched to the dataset's gallery items by their source
path (``ImageRecord.source``, relative to the folder the bundle was built from;
for ie_tower that is ``data/``, e.g. ``processed_frames/floor1/x.jpg``).
Bundle images that match no gallery item are never counted as correct.

Relevance and exclusions are those of :mod:`vforest.builder.datasets`; metric
definitions are those of :mod:`vforest.builder.metrics`.  Because excluded
images (the query itself, its own clip in ``cross-clip``) must not count, each
query passes them to the SDK (``Index.query(exclude=...)``), so its ``top_k``
hits and its place vote are both taken over the allowed images only.

Timings: ``open_ms`` (Index.open, includes loading the ONNX model),
per-stage p50/p95 from :class:`vforest.sdk.result.StageTimings`, and
``search`` = routing + descent + scoring + merge (the part a forest makes
cheaper than flat BoW).  The bundle's build time is read from its build report
when the builder recorded one.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path
from typing import Any, Optional, Sequence

import numpy as np

from vforest.builder import metrics as M
from vforest.builder.datasets import BUILTIN, PROTOCOLS, Dataset, load_dataset, write_build_csv
from vforest.sdk.query import VISIT_HELP, visit_arg


class EvalError(ValueError):
    """The evaluation cannot run: bundle and dataset do not fit together, bad options."""


# ------------------------------------------------------------------------------------ scoring core
def score_rankings(
    dataset: Dataset,
    rankings: Sequence[Sequence[int]],
    *,
    top_k: int = 10,
    ks: Sequence[int] = (1, 5, 10),
    predicted_positions: Optional[Sequence] = None,
    d_max: Optional[float] = None,
    place_predictions: Optional[Sequence[Optional[str]]] = None,
    group_rankings: Optional[Sequence[Sequence[int]]] = None,
) -> dict:
    """Metrics of per-query rankings of *gallery indices* (best first; -1 = an image not in the gallery).

    Excluded gallery images are dropped from each ranking, then the first ``top_k``
    entries are scored.  Returns a JSON-friendly dict.

    UKBench (``ukbench_subset``): ``ukbench_held_out_score`` counts the same-group images among the first 4 of
    ``rankings`` (the query's own image left out, so at most 3).  ``ukbench_score`` is the standard score, the
    same count over ``group_rankings``: searches of a database that holds the query image (at most 4); it is
    reported only when they are given.
    """
    if len(rankings) != len(dataset.queries):
        raise EvalError(f"{len(rankings)} rankings for {len(dataset.queries)} queries")
    is_ukb = dataset.name == "ukbench_subset"
    if group_rankings is not None and len(group_rankings) != len(dataset.queries):
        raise EvalError(f"{len(group_rankings)} UKBench rankings for {len(dataset.queries)} queries")
    hits_all, n_rel, held_out_hits, group_hits = [], [], [], []
    top1: list[Optional[int]] = []
    for qi, (q, ranking) in enumerate(zip(dataset.queries, rankings)):
        rank = [int(j) for j in ranking]
        if is_ukb:
            held_out_hits.append([j >= 0 and dataset.same_group(q, dataset.gallery[j]) for j in rank[:4]])
            if group_rankings is not None:
                group_hits.append([int(j) >= 0 and dataset.same_group(q, dataset.gallery[int(j)])
                                   for j in list(group_rankings[qi])[:4]])
        excl = set(dataset.excluded(q))
        kept = [j for j in rank if j < 0 or j not in excl][:top_k]
        hits_all.append(np.array([j >= 0 and dataset.is_correct(q, dataset.gallery[j]) for j in kept], bool))
        n_rel.append(len(dataset.relevant(q)))
        if n_rel[-1] == 0:
            raise EvalError(f"query {q.source!r} has no correct gallery image; leave it out (drop_unanswerable)")
        top1.append(kept[0] if kept and kept[0] >= 0 else None)
    ks = [k for k in ks if k <= top_k] or [top_k]
    rec = M.recall_at_k(hits_all, ks)
    out: dict[str, Any] = {
        "n_queries": len(hits_all),
        "top_k": int(top_k),
        **{f"recall@{k}": v for k, v in rec.items()},
        f"mAP@{top_k}": M.mean_average_precision(hits_all, n_rel),
        "chance": {f"recall@{k}": M.chance_recall(n_rel, len(dataset.gallery), k) for k in ks},
        "right_at_1": [bool(h.size and h[0]) for h in hits_all],  # per query, for paired comparisons
    }
    if is_ukb:
        out["ukbench_held_out_score"] = M.ukbench_score(held_out_hits)
        if group_rankings is not None:
            out["ukbench_score"] = M.ukbench_score(group_hits)
    # place_predictions must come from rankings that already left the excluded images out (the SDK's
    # vote with Index.query(exclude=...)), else an excluded near-duplicate would decide the vote
    if place_predictions is not None:
        out["place_vote_accuracy"] = float(np.mean([p == q.place for p, q in zip(place_predictions, dataset.queries)]))
    if dataset.has_positions and d_max is not None:
        preds = predicted_positions
        if preds is None:
            preds = [dataset.gallery[j].position if j is not None else None for j in top1]
        out["position"] = M.position_acceptance(preds, [q.position for q in dataset.queries], d_max)
    return out


# ------------------------------------------------------------------------------------ confidence
BOOTSTRAP_RESAMPLES = 1000


def _coverage_curve(conf: np.ndarray, ok: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(coverage, precision, threshold) per distinct confidence, high to low; ties are answered together."""
    order = np.argsort(-conf, kind="stable")
    c_sorted, ok_sorted = conf[order], ok[order]
    answered = np.arange(1, conf.size + 1)
    last = np.r_[c_sorted[1:] != c_sorted[:-1], True]
    return answered[last] / conf.size, np.cumsum(ok_sorted)[last] / answered[last], c_sorted[last]


def _best_coverage(cov: np.ndarray, prec: np.ndarray, target: float) -> float:
    ok = prec >= target
    return float(cov[ok].max()) if ok.any() else 0.0


def precision_coverage(confidence: Sequence[float], correct: Sequence[bool], *, targets: Sequence[float] = (0.9, 0.95, 0.99),
                       bins: int = 10) -> dict:
    """Selective answering: answer only when confidence >= c.

    ``curve``: per distinct threshold (high to low), coverage (answered / all) and precision (right /
    answered).  ``coverage_at_precision[t]``: the largest coverage whose precision is >= t (0 when none);
    ``coverage_at_precision_ci[t]``: its 95 % interval over the queries, [2.5, 97.5] percentiles of
    :data:`BOOTSTRAP_RESAMPLES` seeded bootstrap resamples (the figure moves a lot with a few answers).
    ``reliability``: per confidence bin, mean confidence, accuracy and count; ``ece`` their weighted gap.
    An unanswered query (confidence None) counts as confidence 0.
    """
    conf = np.array([0.0 if c is None else float(c) for c in confidence], np.float64)
    ok = np.asarray(correct, bool)
    n = conf.size
    out: dict = {"n": int(n)}
    if n == 0:
        return out
    cov, prec, thr = _coverage_curve(conf, ok)
    out["curve"] = [{"threshold": float(t), "coverage": float(c), "precision": float(p)} for t, c, p in zip(thr, cov, prec)]
    out["coverage_at_precision"] = {f"{t:g}": _best_coverage(cov, prec, t) for t in targets}
    rng = np.random.default_rng(0)
    boot = np.zeros((BOOTSTRAP_RESAMPLES, len(targets)))
    for r in range(BOOTSTRAP_RESAMPLES):
        i = rng.integers(0, n, size=n)
        c_r, p_r, _ = _coverage_curve(conf[i], ok[i])
        boot[r] = [_best_coverage(c_r, p_r, t) for t in targets]
    out["coverage_at_precision_ci"] = {f"{t:g}": [float(np.percentile(boot[:, j], 2.5)), float(np.percentile(boot[:, j], 97.5))]
                                       for j, t in enumerate(targets)}
    out["threshold_at_precision"] = {f"{t:g}": float(thr[prec >= t][np.argmax(cov[prec >= t])]) if (prec >= t).any() else None
                                     for t in targets}
    edges = np.linspace(0.0, 1.0, bins + 1)
    which = np.clip(np.digitize(conf, edges) - 1, 0, bins - 1)
    rel, ece = [], 0.0
    for b in range(bins):
        m = which == b
        if m.any():
            rel.append({"lo": float(edges[b]), "hi": float(edges[b + 1]), "confidence": float(conf[m].mean()),
                        "accuracy": float(ok[m].mean()), "n": int(m.sum())})
            ece += m.mean() * abs(conf[m].mean() - ok[m].mean())
    out["reliability"] = rel
    out["ece"] = float(ece)
    out["accuracy"] = float(ok.mean())
    return out


# ------------------------------------------------------------------------------------ bundle eval
def _build_time_from_report(report_json: str) -> Optional[float]:
    try:
        rep = json.loads(report_json or "{}")
    except (TypeError, ValueError):
        return None
    if not isinstance(rep, dict):
        return None
    stages = rep.get("stages")
    if isinstance(stages, dict) and stages:
        secs = [v.get("seconds") for v in stages.values() if isinstance(v, dict)]
        if secs and all(isinstance(x, (int, float)) for x in secs):
            return float(sum(secs))
    for path in (("total_s",), ("build_s",), ("timings", "total_s"), ("timings_s", "total"), ("timings", "total"),
                 ("seconds", "total")):
        cur: Any = rep
        for p in path:
            cur = cur.get(p) if isinstance(cur, dict) else None
        if isinstance(cur, (int, float)):
            return float(cur)
    return None


def _build_stages(report_json: str) -> Optional[dict]:
    try:
        st = json.loads(report_json or "{}").get("stages")
    except (TypeError, ValueError, AttributeError):
        return None
    if not isinstance(st, dict):
        return None
    return {k: v.get("seconds") for k, v in st.items() if isinstance(v, dict)}


def evaluate_bundle(
    dataset: Dataset,
    bundle_path: str | os.PathLike,
    *,
    top_k: int = 10,
    visit: Optional[int] = None,
    budget_ms: Optional[float] = None,
    metric: str = "l1",
    model_path: Optional[str] = None,
    threads: int = 2,
    d_max: Optional[float] = None,
    tracer=None,
    progress: bool = False,
    build_report: Optional[str] = None,
    stop_confidence: Optional[float] = None,
) -> dict:
    """Query every dataset query against a bundle (``Index.query``) and score the rankings."""
    search = {"visit": visit, "budget_ms": budget_ms, "metric": metric, "stop_confidence": stop_confidence}
    return evaluate_searches(dataset, [(bundle_path, search)], top_k=top_k, model_path=model_path, threads=threads,
                             d_max=d_max, tracer=tracer, progress=progress, build_report=build_report)[0]


def evaluate_searches(
    dataset: Dataset,
    runs: Sequence[tuple[str | os.PathLike, dict]],
    *,
    top_k: int = 10,
    model_path: Optional[str] = None,
    threads: int = 2,
    d_max: Optional[float] = None,
    tracer=None,
    progress: bool = False,
    build_report: Optional[str] = None,
    describe_cache: Optional[dict] = None,
    cache_bytes: Optional[int] = None,
) -> list[dict]:
    """Score several ``(bundle, Index.search keywords)`` runs on the same queries; one result dict per run.

    Each bundle is opened once and each query described once per bundle (``Index.describe``); then
    every run searches it (``Index.search``), in an order rotated query by query, so timings of the
    runs see the same machine load.  This is the shipped query path: ``Index.query`` is
    ``search(describe(image))``.  ``describe_cache``: a dict shared between calls, so bundles that
    describe alike (:func:`describe_signature`) describe each query image once; cached features drop
    the decoded image.  ``tracer`` records the first run's queries.  ``cache_bytes``: each index's cluster cache
    (default: ``Index.open``'s).
    """
    from vforest.sdk import Index

    if isinstance(top_k, bool) or not isinstance(top_k, int) or top_k < 1:
        raise EvalError(f"--top-k must be a positive integer, got {top_k!r}")
    if not runs:
        raise EvalError("no search configuration to evaluate")
    paths = list(dict.fromkeys(os.fspath(b) for b, _ in runs))
    for b in paths:
        if not os.path.isfile(b):
            raise EvalError(f"bundle not found: {b}")
    opened: dict[str, dict] = {}
    try:
        for b in paths:
            t0 = time.perf_counter()
            index = Index.open(b, model_path=model_path, threads=threads,
                               **({} if cache_bytes is None else {"cache_bytes": int(cache_bytes)}))
            opened[b] = {"index": index, "open_ms": (time.perf_counter() - t0) * 1000.0}
            ds_b, to_gallery, place_of_label, n_matched, n_full = _match_bundle(dataset, index)
            opened[b].update(dataset=ds_b, to_gallery=to_gallery, place_of_label=place_of_label, n_matched=n_matched,
                             n_full=n_full, bundle_of_gallery={int(g): i for i, g in enumerate(to_gallery) if g >= 0},
                             signature=describe_signature(index) if describe_cache is not None else "",
                             query_of_path={qq.path: qq for qq in ds_b.queries},
                             holders=clusters_holding(index),
                             bundle_of_index=_inverse(to_gallery, len(ds_b.gallery)),
                             report=_read_build_report(b, build_report))
        states = [{"rankings": [], "votes": [], "stage_ms": {}, "visited": [], "global_only": 0, "reached": [],
                   "confidence": [], "verified": []}
                  for _ in runs]
        queries = dataset.queries
        for qi, q in enumerate(queries):
            if tracer is not None and hasattr(tracer, "truth"):
                tracer.truth = q.place
            features = {}
            for ri in [(qi + j) % len(runs) for j in range(len(runs))]:
                b, kw = os.fspath(runs[ri][0]), runs[ri][1]
                o = opened[b]
                qb = o["query_of_path"].get(q.path)
                if qb is None:  # no correct answer among the images this bundle holds: dropped for it
                    continue
                if b not in features:
                    features[b] = _describe(o["index"], q.path, describe_cache, o["signature"])
                ds_b = o["dataset"]
                excluded = [o["bundle_of_gallery"][j] for j in ds_b.excluded(qb) if j in o["bundle_of_gallery"]]
                res = o["index"].search(features[b], top_k=top_k, exclude=excluded or None,
                                        tracer=tracer if ri == 0 else None, **kw)
                st = states[ri]
                st["rankings"].append([int(o["to_gallery"][h.image_index]) for h in res.hits])
                if ds_b.name == "ukbench_subset":  # the standard UKBench protocol: the database holds the query (untimed)
                    full = o["index"].search(features[b], top_k=max(4, top_k), **kw)
                    st.setdefault("group_rankings", []).append([int(o["to_gallery"][h.image_index]) for h in full.hits])
                st["votes"].append(o["place_of_label"].get(res.place) if res.place is not None else None)
                st["confidence"].append(o["index"].answer_confidence(res) if res.place is not None else None)
                st["verified"].append(getattr(res, "verified", None))
                for name, v in res.timings_ms.items():
                    st["stage_ms"].setdefault(name, []).append(v)
                st["stage_ms"].setdefault("search", []).append(res.timings.search)
                st["visited"].append(len(res.clusters_visited))
                st["global_only"] += bool(res.used_global_only)
                # reach: a correct answer lies in a cluster the query visited
                right = [o["bundle_of_index"][j] for j in ds_b.relevant(qb) if o["bundle_of_index"][j] >= 0]
                st["reached"].append(bool(set().union(*(o["holders"][j] for j in right)) & set(res.clusters_visited)))
            if progress and (qi + 1) % 50 == 0:
                print(f"  {qi + 1}/{len(queries)} queries", file=sys.stderr, flush=True)
        outs = []
        for (b, kw), st in zip(runs, states):
            o = opened[os.fspath(b)]
            index = o["index"]
            report_src, report_text = o["report"]
            out = score_rankings(o["dataset"], st["rankings"], top_k=top_k, d_max=d_max, place_predictions=st["votes"],
                                 group_rankings=st.get("group_rankings"))
            answered = o["dataset"].queries
            out["precision_coverage"] = precision_coverage(st["confidence"], [v == qq.place for v, qq in zip(st["votes"], answered)])
            out["verified_fraction"] = float(np.mean([bool(v) for v in st["verified"]])) if st["verified"] else 0.0
            out.update({
                "dataset": o["dataset"].summary(),
                "bundle": {
                    "path": os.fspath(b),
                    "size_bytes": os.path.getsize(b),
                    "n_images": index.n_images,
                    "n_clusters": index.n_clusters,
                    "n_images_matched": o["n_matched"],
                    "model": f"{index.model.architecture} {index.model.weights} {index.model.pooling} "
                             f"{index.model.input_size}px {index.model.quantization}",
                    "random_init": bool(index.model.is_random_init),
                    "build_time_s": _build_time_from_report(report_text),
                    "build_stages": _build_stages(report_text),
                    "build_report": report_src,
                },
                "query": {**{"visit": None, "budget_ms": None, "metric": "l1"}, **kw, "threads": threads,
                          "mean_clusters_visited": float(np.mean(st["visited"])) if st["visited"] else 0.0,
                          "global_only_fraction": st["global_only"] / max(1, len(st["visited"])),
                          "reach": float(np.mean(st["reached"])) if st["reached"] else 0.0},
                "n_gallery_in_dataset": o["n_full"],
                "open_ms": o["open_ms"],
                "latency_ms": M.latency_summary(st["stage_ms"]),
            })
            outs.append(out)
        return outs
    finally:
        for o in opened.values():
            o["index"].close()


def clusters_holding(index) -> list[set]:
    """Per bundle image, the clusters that index it: its own, and those hosting it as a guest (format 1.5)."""
    b = index.bundle
    out = [{int(r.cluster)} for r in index.images]
    for c in range(b.n_clusters):
        if getattr(b.cluster_info(c), "guest_count", 0):
            for i in np.asarray(b.cluster(c).guests.images, np.int64).tolist():
                out[i].add(c)
    return out


def describe_signature(index) -> str:
    """Equal for two bundles exactly when ``Index.describe`` gives both the same features."""
    import hashlib

    b = index.bundle
    g = b.global_config
    h = hashlib.sha256()
    h.update(str(b.model.onnx_sha256).encode())
    h.update(repr((g.dim, g.l2_normalize, g.distance, b.local_config)).encode())
    for a in (g.whitening_mean, g.whitening_matrix):
        if a is not None:
            h.update(np.ascontiguousarray(a, np.float32).tobytes())
    return h.hexdigest()


def _describe(index, path: str, cache: Optional[dict], signature: str):
    if cache is None:
        return index.describe(path)
    key = (signature, path)
    got = cache.get(key)
    if got is None:
        import dataclasses

        got = cache[key] = dataclasses.replace(index.describe(path), image_bgr=None)
    return got


def _inverse(to_gallery: np.ndarray, n_gallery: int) -> np.ndarray:
    """gallery index -> bundle image index (-1 where the bundle lacks it)."""
    out = -np.ones(n_gallery, np.int64)
    for i, g in enumerate(to_gallery):
        if g >= 0:
            out[int(g)] = i
    return out


def _read_build_report(bundle_path: str, build_report: Optional[str]) -> tuple[Optional[str], str]:
    """Build timings are not inside the bundle (builds are byte-reproducible); they are in the builder's
    --report JSON: given, or found beside the bundle as <stem>.report.json."""
    report_src = os.fspath(build_report) if build_report else None
    if report_src is None:
        cand = os.path.splitext(bundle_path)[0] + ".report.json"
        report_src = cand if os.path.isfile(cand) else None
    if report_src is None:
        return None, "{}"
    try:
        with open(report_src, encoding="utf-8") as fh:
            return report_src, fh.read()
    except OSError as exc:
        raise EvalError(f"cannot read build report {report_src}: {exc}") from None


def _match_bundle(dataset: Dataset, index) -> tuple[Dataset, np.ndarray, dict, int, int]:
    """The bundle's images as dataset gallery indices, and its place labels as the dataset's."""
    from collections import Counter

    records = index.images
    to_gallery = dataset.map_bundle_sources([r.source for r in records])
    n_matched = int((to_gallery >= 0).sum())
    if n_matched == 0:
        raise EvalError(
            f"none of the bundle's {len(records)} image sources (e.g. {records[0].source if records else '-'!r}) "
            f"matches a gallery image of dataset {dataset.name!r} (e.g. {dataset.gallery[0].source!r}); "
            f"was the bundle built from {dataset.image_root}?")
    # relevance is relative to what the database holds: a bundle built from part of the gallery is
    # scored against that part (queries with no correct answer in it are dropped and counted)
    n_full = len(dataset.gallery)
    kept = sorted(set(int(j) for j in to_gallery if j >= 0))
    if len(kept) < n_full:
        renum = {old: new for new, old in enumerate(kept)}
        dataset = dataset.restrict_gallery(kept)
        to_gallery = np.array([renum.get(int(j), -1) for j in to_gallery], np.int64)
    dataset = drop_unanswerable(dataset)
    # the bundle's place labels may be spelled differently from the dataset's: translate each bundle
    # label to the dataset place most of its matched images have
    label_votes: dict[str, Counter] = {}
    for r, j in zip(records, to_gallery):
        if j >= 0:
            label_votes.setdefault(r.place, Counter())[dataset.gallery[int(j)].place] += 1
    place_of_label = {lab: c.most_common(1)[0][0] for lab, c in label_votes.items()}
    return dataset, to_gallery, place_of_label, n_matched, n_full


def drop_unanswerable(dataset: Dataset) -> Dataset:
    """``dataset`` without the queries that have no correct gallery image (e.g. a place the gallery lacks),
    counted in ``n_dropped_queries`` as ``Dataset.restrict_gallery`` counts them; EvalError when none is left."""
    import dataclasses

    kept = [q for q in dataset.queries if dataset.relevant(q)]
    if len(kept) == len(dataset.queries):
        return dataset
    if not kept:
        raise EvalError(f"dataset {dataset.name!r}: none of its {len(dataset.queries)} queries has a correct "
                        f"answer among the {len(dataset.gallery)} gallery images the bundle holds")
    truth = dataset._truth
    if truth is not None:
        truth = {new: truth.get(q.index, frozenset()) for new, q in enumerate(kept)}
    return dataclasses.replace(dataset, queries=[dataclasses.replace(q, index=i) for i, q in enumerate(kept)],
                               n_dropped_queries=dataset.n_dropped_queries + len(dataset.queries) - len(kept),
                               _truth=truth)


# ------------------------------------------------------------------------------------ CLI
class _TruthTracer:
    """Passes each query's true place to the viewer's QueryTracer (Index.query does not know it)."""

    def __init__(self, inner):
        self.inner = inner
        self.truth = None

    def log_query(self, image_bgr, result, **kw):
        kw.setdefault("ground_truth_place", self.truth)
        return self.inner.log_query(image_bgr, result, **kw)

    def close(self, success: bool = True):
        self.inner.close(success=success)


def format_table(res: dict) -> str:
    ds = res.get("dataset", {})
    lines = [f"dataset {ds.get('name')} ({ds.get('protocol')}): {res['n_queries']} queries, "
             f"{ds.get('n_gallery')} gallery images, {ds.get('n_dropped_queries', 0)} queries dropped"]
    b = res.get("bundle")
    if b:
        lines.append(f"bundle  {b['path']}: {b['n_images']} images in {b['n_clusters']} clusters, "
                     f"{b['size_bytes'] / 1e6:.2f} MB, {b['n_images_matched']} matched "
                     f"(of {res.get('n_gallery_in_dataset')} dataset gallery images); model {b['model']}"
                     + ("  [RANDOM-INIT weights]" if b.get("random_init") else ""))
    rows = []
    for k in (1, 5, 10):
        key = f"recall@{k}"
        if key in res:
            rows.append((f"Recall@{k}", f"{100 * res[key]:.1f} %", f"chance {100 * res['chance'][key]:.1f} %"))
    m = [k for k in res if k.startswith("mAP@")]
    for k in m:
        rows.append((k, f"{100 * res[k]:.1f} %", ""))
    if "ukbench_score" in res:
        rows.append(("UKBench score", f"{res['ukbench_score']:.2f} / 4", "(the database holds the query image)"))
    if "ukbench_held_out_score" in res:
        rows.append(("UKBench, query left out", f"{res['ukbench_held_out_score']:.2f} / 3", "(other views among the first 4)"))
    if "place_vote_accuracy" in res:
        rows.append(("place vote accuracy", f"{100 * res['place_vote_accuracy']:.1f} %", "(SDK's score-weighted place vote)"))
    if "position" in res:
        p = res["position"]
        rows.append((f"phi (d_max {p['d_max']:g})", f"{100 * p['phi']:.1f} %",
                     f"median error {p['median_error']:.2f}" if p.get("median_error") is not None else ""))
    q = res.get("query") or {}
    if b and b.get("n_clusters", 1) > 1 and "reach" in q:
        rows.append(("reach", f"{100 * q['reach']:.1f} %", f"answer in a visited cluster; {q['mean_clusters_visited']:.2f} "
                     f"of {b['n_clusters']} clusters visited on average (visit {q.get('visit') or 'default'})"))
    if "open_ms" in res:
        rows.append(("open", f"{res['open_ms']:.1f} ms", ""))
    if b and b.get("build_time_s") is not None:
        st = b.get("build_stages") or {}
        rows.append(("build time", f"{b['build_time_s']:.1f} s",
                     ", ".join(f"{k} {v:.0f}s" for k, v in st.items() if isinstance(v, (int, float)))))
    pc = res.get("precision_coverage") or {}
    if pc.get("coverage_at_precision"):
        cap = pc["coverage_at_precision"]
        ci = pc.get("coverage_at_precision_ci") or {}
        rows.append(("coverage at precision", ", ".join(
            f">= {100 * float(t):g} %: {100 * v:.1f} %" + (f" [{100 * ci[t][0]:.1f}, {100 * ci[t][1]:.1f}]" if t in ci else "")
            for t, v in cap.items()),
                     f"(answers with confidence >= c; ECE {pc['ece']:.3f})"))
    for stage, s in res.get("latency_ms", {}).items():
        rows.append((f"latency {stage}", f"p50 {s['p50']:.2f} ms", f"p95 {s['p95']:.2f} ms"))
    w = max(len(r[0]) for r in rows)
    lines += [f"  {a:<{w}}  {b_:>14}  {c}" for a, b_, c in rows]
    return "\n".join(lines)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="vforest eval", description=__doc__.split("\n\n")[0])
    p.add_argument("--dataset", required=True,
                   help="ie_tower | ukbench_subset | vprbench_corridor | path to a CSV (image,place,split[,x,y,z,clip])")
    p.add_argument("--bundle", default=None, help="the .vfb bundle to evaluate (built from the dataset's gallery)")
    p.add_argument("--write-build-csv", default=None, metavar="CSV",
                   help="write the builder's metadata CSV (image,place[,x,y,z]) for the gallery and exit")
    p.add_argument("--data-root", default=None, help="folder holding the datasets (default: $VFOREST_DATA, "
                                                      "else ../shared/datasets beside the project)")
    p.add_argument("--protocol", default="given", choices=PROTOCOLS + ("walk",),
                   help="given | cross-clip | walk (each held-out video as a walk, see vforest.builder.walk_eval)")
    p.add_argument("--levels", default=None, metavar="NAMES",
                   help="CSV datasets: the place levels (as for vforest build --levels)")
    p.add_argument("--filter-level", default=None, metavar="LEVEL",
                   help="walk protocol: the level given as a filter in its 'filter' mode (default: the coarsest "
                        "level with several values)")
    p.add_argument("--limit-walks", type=int, default=None, metavar="N", help="walk protocol: at most N walks (evenly spread)")
    p.add_argument("--visit", type=visit_arg, default=None, metavar="L|auto", help=VISIT_HELP)
    p.add_argument("--budget-ms", type=float, default=None, metavar="MS",
                   help="per-query deadline for search and verification (default: none)")
    p.add_argument("--stop-confidence", type=float, default=None, metavar="P",
                   help="'auto' visiting stops once the answer is verified at this calibrated confidence and visits "
                        "one cluster more when nothing is verified (default 0.9; 1.0: neither)")
    p.add_argument("--metric", default=None, choices=["l1", "l2"], help="BoW score (default l1)")
    p.add_argument("--top-k", type=int, default=None,
                   help="hits per query (default 10; walk protocol: 5, the SDK default its calibration used)")
    p.add_argument("--limit", type=int, default=None, help="evaluate at most N queries (evenly spread)")
    p.add_argument("--model", default=None, help="ONNX model, for bundles built without an embedded model")
    p.add_argument("--threads", type=int, default=None, help="threads per index (default 2)")
    p.add_argument("--build-report", default=None, metavar="REPORT.json",
                   help="the builder's --report JSON, for build times (default: <bundle stem>.report.json if present)")
    p.add_argument("--d-max", type=float, default=None, help="acceptance distance for φ (datasets with x,y,z)")
    p.add_argument("--json", default=None, help="write the full results as JSON here")
    p.add_argument("--trace", default=None, help="write a Rerun recording of the queries (.rrd)")
    p.add_argument("--quiet", action="store_true")
    return p


# options that only one protocol (or only evaluation, not --write-build-csv) uses
_WALK_ONLY = ("filter_level", "limit_walks")
_GIVEN_ONLY = ("trace", "limit", "budget_ms", "stop_confidence", "metric", "d_max", "build_report", "write_build_csv")
_EVAL_ONLY = ("bundle", "json", "trace", "visit", "budget_ms", "stop_confidence", "metric", "top_k", "limit", "d_max",
              "build_report", "model", "threads") + _WALK_ONLY


def _flag(dest: str) -> str:
    return "--" + dest.replace("_", "-")


def _refuse_given(args, dests: Sequence[str], why: str) -> None:
    for d in dests:
        if getattr(args, d) is not None:
            raise EvalError(f"{_flag(d)} {why}")


def _check_values(args) -> None:
    """Values out of range, refused whatever the protocol (one line each, before any work)."""
    from vforest.sdk.query import OptionsError, check_search_flags

    for dest in ("limit", "limit_walks", "threads"):
        if getattr(args, dest) is not None and getattr(args, dest) < 1:
            raise EvalError(f"{_flag(dest)} must be >= 1, got {getattr(args, dest)}")
    try:  # the SDK's own checks of what the queries take
        check_search_flags(top_k=args.top_k, visit=args.visit, budget_ms=args.budget_ms)
    except OptionsError as exc:
        raise EvalError(str(exc)) from None
    if args.stop_confidence is not None and not (math.isfinite(args.stop_confidence) and 0.0 < args.stop_confidence <= 1.0):
        raise EvalError(f"--stop-confidence must be a number in (0, 1], got {args.stop_confidence:g}")
    if args.d_max is not None and not (math.isfinite(args.d_max) and args.d_max >= 0):
        raise EvalError(f"--d-max must be a finite distance >= 0, got {args.d_max:g}")
    if args.trace is not None and Path(args.trace).suffix.lower() != ".rrd":
        raise EvalError(f"--trace writes a Rerun recording: give a .rrd path, got {args.trace!r}")


def _check_outputs(args) -> None:
    """Every output path must be writable before the run (check_output_path)."""
    from vforest.format.atomic import OutputPathError, check_output_path

    for dest in ("json", "trace", "write_build_csv"):
        path = getattr(args, dest)
        if path is None:
            continue
        if not path:
            raise EvalError(f"{_flag(dest)} needs a file path")
        try:
            check_output_path(path)
        except OutputPathError as exc:
            raise EvalError(f"{_flag(dest)}: {exc}") from None


def _levels_define_places(csv_path: str) -> bool:
    """True when --levels makes places: the CSV has no place column or a row with an empty place
    (load_csv_dataset then takes the place from the levels)."""
    from vforest.builder.datasets import _read_csv

    rows = _read_csv(Path(csv_path))
    return any(not (r.get("place") or "").strip() for r in rows)


def main(argv: Optional[list[str]] = None) -> int:
    args = _parser().parse_args(argv)
    _check_values(args)
    if args.levels is not None and args.dataset in BUILTIN:
        raise EvalError(f"--levels is for CSV datasets; {args.dataset} has its own levels")
    if args.data_root is not None and args.dataset not in BUILTIN and (
            args.dataset.lower().endswith(".csv") or os.path.isfile(args.dataset)):
        raise EvalError(f"--data-root locates the built-in datasets ({', '.join(BUILTIN)}); "
                        f"{args.dataset!r} is read from its own path")
    if args.write_build_csv is not None:
        _refuse_given(args, _EVAL_ONLY, "does not apply to --write-build-csv (it writes the gallery CSV and exits)")
        if args.protocol != "given":
            raise EvalError(f"--protocol {args.protocol} does not apply to --write-build-csv (the gallery is the same)")
    elif args.protocol == "walk":
        _refuse_given(args, _GIVEN_ONLY, "does not apply to --protocol walk")
    else:
        _refuse_given(args, _WALK_ONLY, "applies to --protocol walk only")
    _check_outputs(args)
    if args.top_k is None:
        args.top_k = 5 if args.protocol == "walk" else 10
    if args.threads is None:
        args.threads = 2
    if args.protocol == "walk":
        return _main_walk(args)
    ds = load_dataset(args.dataset, args.data_root, protocol=args.protocol, levels=args.levels).limit(args.limit)
    if args.write_build_csv:
        n = write_build_csv(ds, args.write_build_csv)
        print(f"wrote {args.write_build_csv}: {n} gallery images; build with\n"
              f"  vforest build {ds.image_root} --metadata {args.write_build_csv} --model MODEL.onnx -o site.vfb")
        return 0
    if not args.bundle:
        raise EvalError("--bundle is required (or --write-build-csv)")
    if args.levels is not None and not _levels_define_places(args.dataset):
        raise EvalError("--levels changes nothing here: the CSV's place column gives every place (it applies to "
                        "--protocol walk, --write-build-csv, or a CSV without places)")
    d_max = args.d_max
    if d_max is not None and not ds.has_positions:
        raise EvalError(f"--d-max needs positions (x,y,z for every image); dataset {ds.name!r} has none")
    if ds.has_positions and d_max is None:
        d_max = 2.0
    tracer = None
    if args.trace:
        try:
            from vforest.viewer.query_trace import QueryTracer
        except ImportError as exc:
            raise EvalError(f"--trace needs the viewer extra (pip install 'vforest[viewer]'): {exc}") from None
        tracer = _TruthTracer(QueryTracer(args.trace, image_root=ds.image_root, top_k=min(args.top_k, 10)))
    ok = False  # the trace replaces its target only when the run got through
    try:
        res = evaluate_bundle(ds, args.bundle, top_k=args.top_k, visit=args.visit,
                              budget_ms=args.budget_ms, metric=args.metric or "l1", model_path=args.model,
                              threads=args.threads, d_max=d_max, tracer=tracer, progress=not args.quiet,
                              build_report=args.build_report, stop_confidence=args.stop_confidence)
        ok = True
    finally:
        if tracer is not None:
            tracer.close(success=ok)
    if args.trace:
        res["trace"] = os.path.abspath(args.trace)
    print(format_table(res))
    if args.json is not None:
        from vforest.format.atomic import write_atomic
        from vforest.format.text import strict_json

        write_atomic(args.json, strict_json(res, indent=2, sort_keys=True))
        print(f"wrote {args.json}")
    return 0


def _main_walk(args) -> int:
    from vforest.builder.walk_eval import evaluate_walks, format_walk_table, write_json

    if not args.bundle:
        raise EvalError("--bundle is required for --protocol walk")
    ds = load_dataset(args.dataset, args.data_root, protocol="given", levels=args.levels)
    res = evaluate_walks(ds, args.bundle, top_k=args.top_k, visit=args.visit, filter_level=args.filter_level,
                         limit_walks=args.limit_walks, model_path=args.model, threads=args.threads,
                         progress=not args.quiet)
    print(format_walk_table(res))
    if args.json is not None:
        write_json(res, args.json)
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
