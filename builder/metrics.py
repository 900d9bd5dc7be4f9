"""Retrieval and localisation metrics, pure numpy.

All ranking metrics take, per query, a boolean array ``hits`` over the ranked
result list *after* excluded gallery images have been removed (see
``builder/datasets.py``): ``hits[r]`` is True when the result at rank ``r+1``
is a correct answer.

Exact definitions
-----------------
Recall@k
    Fraction of queries with at least one correct answer among the first k
    results.  A query whose list is shorter than k counts with what it has.

Average precision (per query) and mAP (the paper's eq. 13)
    For a ranked list of length N with hits h_1..h_N and R relevant gallery
    images in total::

        AP = (1 / min(R, N)) * sum_{r=1..N} P(r) * h_r,    P(r) = (1/r) * sum_{i<=r} h_i

    i.e. the mean of the precision at the rank of each correct answer that was
    retrieved, normalised by the number of correct answers the list *could*
    hold.  With N = gallery size this is the usual (full) AP; with a top-N list
    it is AP@N, which reaches 1.0 when the first min(R, N) results are all
    correct.  ``mean_average_precision`` averages AP over queries; a query with
    R = 0 is an error (the dataset adapters drop such queries).

UKBench score
    On the unfiltered ranking (the query image itself stays in the list): the
    number of images of the query's group among the first 4 results, averaged
    over queries.  Range 0..4 (4 = perfect; for UKBench the query itself is
    normally at rank 1).

Position measure φ (the paper's eqs. 14-16)
    The predicted position of a query is the position of its top-1 result
    (or a position given by the caller).  The localisation error is the
    Euclidean distance ``e = ||p_pred - p_true||``; the query is *accepted*
    when ``e <= d_max``.  φ = accepted / all queries (a query without a
    prediction is not accepted).

Latency
    Per stage: p50 / p95 (numpy "linear" percentile), mean and count, in ms.
"""

from __future__ import annotations

import math
from typing import Iterable, Mapping, Optional, Sequence

import numpy as np


class MetricError(ValueError):
    """Inputs to a metric are inconsistent (lengths, empty sets, non-finite values)."""


def _as_hits(h) -> np.ndarray:
    a = np.asarray(h, dtype=bool).reshape(-1)
    return a


def recall_at_k(hits: Sequence, ks: Iterable[int] = (1, 5, 10)) -> dict[int, float]:
    """Recall@k for every k: fraction of queries with a hit in the first k results."""
    hits = [_as_hits(h) for h in hits]
    if not hits:
        raise MetricError("recall_at_k needs at least one query")
    out = {}
    for k in ks:
        k = int(k)
        if k < 1:
            raise MetricError(f"k must be >= 1, got {k}")
        out[k] = float(np.mean([bool(h[:k].any()) for h in hits]))
    return out


def average_precision(hits, n_relevant: int) -> float:
    """AP of one ranked list (see module docstring); ``n_relevant`` = R, correct answers in the gallery."""
    h = _as_hits(hits)
    if n_relevant <= 0:
        raise MetricError("average_precision: the query has no relevant gallery image (R = 0)")
    if int(h.sum()) > n_relevant:
        raise MetricError(f"average_precision: {int(h.sum())} hits but only R = {n_relevant} relevant images")
    if h.size == 0:
        return 0.0
    ranks = np.arange(1, h.size + 1, dtype=np.float64)
    precision = np.cumsum(h) / ranks
    denom = min(int(n_relevant), h.size)
    return float((precision * h).sum() / denom)


def mean_average_precision(hits: Sequence, n_relevant: Sequence[int]) -> float:
    if len(hits) != len(n_relevant):
        raise MetricError(f"mAP: {len(hits)} ranked lists but {len(n_relevant)} relevant counts")
    if not len(hits):
        raise MetricError("mAP needs at least one query")
    for i, r in enumerate(n_relevant):
        if r <= 0:
            raise MetricError(f"mAP: query {i} has no relevant gallery image (R = 0); drop such queries first")
    return float(np.mean([average_precision(h, r) for h, r in zip(hits, n_relevant)]))


def ukbench_score(group_hits: Sequence, n: int = 4) -> float:
    """Mean number of same-group hits among the first ``n`` of each ranking (the standard UKBench score when the
    rankings search a database that holds the query image, which then counts too)."""
    if not len(group_hits):
        raise MetricError("ukbench_score needs at least one query")
    return float(np.mean([int(_as_hits(h)[:n].sum()) for h in group_hits]))


def position_errors(predicted: Sequence[Optional[Sequence[float]]], truth: Sequence[Sequence[float]]) -> np.ndarray:
    """(n,) float64 Euclidean errors; ``inf`` where there is no prediction."""
    if len(predicted) != len(truth):
        raise MetricError(f"position_errors: {len(predicted)} predictions for {len(truth)} queries")
    t = np.asarray(truth, dtype=np.float64)
    if t.ndim != 2 or not np.isfinite(t).all():
        raise MetricError("true positions must be a finite (n, d) array")
    err = np.full(len(t), np.inf)
    for i, p in enumerate(predicted):
        if p is None:
            continue
        p = np.asarray(p, dtype=np.float64)
        if p.shape != t[i].shape or not np.isfinite(p).all():
            raise MetricError(f"predicted position {i} has shape {p.shape} or non-finite values")
        err[i] = float(np.linalg.norm(p - t[i]))
    return err


def position_acceptance(predicted, truth, d_max: float) -> dict:
    """φ: fraction of queries whose predicted position is within ``d_max`` of the truth."""
    if not np.isfinite(d_max) or d_max < 0:
        raise MetricError(f"d_max must be a finite non-negative distance, got {d_max}")
    err = position_errors(predicted, truth)
    if err.size == 0:
        raise MetricError("position_acceptance needs at least one query")
    finite = err[np.isfinite(err)]
    return {
        "d_max": float(d_max),
        "phi": float(np.mean(err <= d_max)),
        "n": int(err.size),
        "median_error": float(np.median(finite)) if finite.size else None,
    }


def latency_summary(samples_ms: Mapping[str, Sequence[float]]) -> dict[str, dict[str, float]]:
    """{stage: {p50, p95, mean, n}} in milliseconds."""
    out = {}
    for stage, vals in samples_ms.items():
        v = np.asarray(list(vals), dtype=np.float64)
        v = v[np.isfinite(v)]
        if v.size == 0:
            continue
        out[stage] = {
            "p50": float(np.percentile(v, 50)),
            "p95": float(np.percentile(v, 95)),
            "mean": float(v.mean()),
            "n": int(v.size),
        }
    return out


def chance_recall(n_relevant: Sequence[int], n_gallery: int, k: int) -> float:
    """Expected Recall@k of a uniformly random ranking (hypergeometric: 1 - C(G-R, k) / C(G, k))."""
    out = []
    for r in n_relevant:
        p_miss = 1.0
        for i in range(k):
            p_miss *= max(0.0, (n_gallery - r - i) / (n_gallery - i))
        out.append(1.0 - p_miss)
    return float(np.mean(out))


def wins_beyond_chance(right_base: np.ndarray, right_alt: np.ndarray) -> bool:
    """Paired sign test over the same queries: ``b - c > 2 sqrt(b + c)``, b (c) the queries right only with the
    alternative (only with the base).  Build-time choices take a costlier alternative only when this holds."""
    a, d = np.asarray(right_base, bool), np.asarray(right_alt, bool)
    if a.shape != d.shape:
        raise ValueError(f"paired results differ in shape: {a.shape} and {d.shape}")
    b, c = int((d & ~a).sum()), int((~d & a).sum())
    return b - c > 2.0 * math.sqrt(b + c)
