"""Metrics against hand-computed examples."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vforest.builder import metrics as M


def test_recall_at_k_hand_example():
    hits = [
        [False, True, False],  # first hit at rank 2
        [True, False, False],  # rank 1
        [False, False, False],  # none
        [False, False, True],  # rank 3
    ]
    r = M.recall_at_k(hits, ks=(1, 2, 3, 10))
    assert r[1] == pytest.approx(1 / 4)
    assert r[2] == pytest.approx(2 / 4)
    assert r[3] == pytest.approx(3 / 4)
    assert r[10] == pytest.approx(3 / 4)  # short lists count with what they have


def test_average_precision_hand_example():
    # hits at ranks 1, 3 and 6 of 6, R = 3: AP = (1/1 + 2/3 + 3/6) / 3
    ap = M.average_precision([1, 0, 1, 0, 0, 1], 3)
    assert ap == pytest.approx((1 + 2 / 3 + 0.5) / 3)
    # R larger than the list: normalised by min(R, N) = N
    assert M.average_precision([1, 1], 10) == pytest.approx(1.0)
    assert M.average_precision([0, 1], 10) == pytest.approx(0.5 / 2)
    assert M.average_precision([0, 0, 0], 2) == 0.0
    assert M.mean_average_precision([[1, 0, 1, 0, 0, 1], [0, 0, 0]], [3, 2]) == pytest.approx(
        (1 + 2 / 3 + 0.5) / 3 / 2
    )


def test_average_precision_rejects_inconsistent():
    with pytest.raises(M.MetricError, match=r"average_precision: the query has no relevant gallery image \(R = 0\)"):
        M.average_precision([1, 0], 0)
    with pytest.raises(M.MetricError, match="average_precision: 3 hits but only R = 2 relevant images"):
        M.average_precision([1, 1, 1], 2)
    with pytest.raises(M.MetricError, match="mAP: 1 ranked lists but 2 relevant counts"):
        M.mean_average_precision([[1]], [1, 2])
    with pytest.raises(M.MetricError, match="recall_at_k needs at least one query"):
        M.recall_at_k([])
    assert issubclass(M.MetricError, ValueError)  # our errors are ValueErrors


def test_ukbench_score_hand_example():
    # query 1: itself + 2 group members in top 4 -> 3; query 2: itself only -> 1; perfect -> 4
    s = M.ukbench_score([[1, 0, 1, 1, 1], [1, 0, 0, 0], [1, 1, 1, 1]])
    assert s == pytest.approx((3 + 1 + 4) / 3)


def _ukbench_like(n_groups: int = 3):
    from vforest.builder.datasets import Dataset, Item

    gallery = [Item(i, f"/x/ukbench{i:05d}.jpg", f"ukbench{i:05d}.jpg", f"group{i // 4:05d}", "gallery", group=i // 4,
                    key=f"ukbench{i:05d}.jpg") for i in range(4 * n_groups)]
    queries = [Item(g.index, g.path, g.source, g.place, "query", group=g.group, key=g.key) for g in gallery]
    return Dataset("ukbench_subset", "given", "/x", gallery, queries, "same group")


def test_ukbench_scores_tell_the_query_left_out_from_the_standard_protocol():
    from vforest.builder.evaluation import EvalError, score_rankings

    ds = _ukbench_like()
    n = len(ds.queries)
    # held out: each query's other three views first, then the rest; standard: itself first, then the same order
    held = [[j for j in range(4 * (i // 4), 4 * (i // 4) + 4) if j != i] + [j for j in range(n) if j // 4 != i // 4]
            for i in range(n)]
    full = [[i] + r for i, r in zip(range(n), held)]
    out = score_rankings(ds, held, top_k=5, group_rankings=full)
    assert out["ukbench_held_out_score"] == pytest.approx(3.0)  # at most 3: the query is not in the ranking
    assert out["ukbench_score"] == pytest.approx(4.0)
    assert out["recall@1"] == pytest.approx(1.0)
    # a query that misses its own image in the standard protocol loses that point
    full[0] = held[0][:3] + [5, 0]
    assert score_rankings(ds, held, top_k=5, group_rankings=full)["ukbench_score"] == pytest.approx((3 + 4 * (n - 1)) / n)
    # without the standard-protocol rankings there is no standard score to report
    assert "ukbench_score" not in score_rankings(ds, held, top_k=5)
    with pytest.raises(EvalError):
        score_rankings(ds, held, top_k=5, group_rankings=full[:-1])


def test_position_acceptance_hand_example():
    truth = [(0, 0, 0), (10, 0, 0), (0, 0, 0)]
    pred = [(3, 4, 0), (10, 0, 1), None]  # errors 5, 1, none
    out = M.position_acceptance(pred, truth, d_max=2.0)
    assert out["phi"] == pytest.approx(1 / 3)
    assert out["median_error"] == pytest.approx(3.0)
    assert M.position_acceptance(pred, truth, d_max=5.0)["phi"] == pytest.approx(2 / 3)
    err = M.position_errors(pred, truth)
    assert err[0] == pytest.approx(5.0) and math.isinf(err[2])
    with pytest.raises(M.MetricError):
        M.position_acceptance(pred, truth, d_max=-1)
    with pytest.raises(M.MetricError):
        M.position_acceptance(pred[:2], truth, d_max=1)


def test_latency_summary():
    s = M.latency_summary({"search": [1, 2, 3, 4, 5, 6, 7, 8, 9, 10], "empty": []})
    assert s["search"]["p50"] == pytest.approx(5.5)
    assert s["search"]["p95"] == pytest.approx(9.55)
    assert s["search"]["n"] == 10
    assert "empty" not in s


def test_chance_recall_matches_simulation():
    rng = np.random.default_rng(0)
    g, r, k = 50, 3, 5
    sim = np.mean([(rng.permutation(g)[:k] < r).any() for _ in range(20000)])
    assert M.chance_recall([r], g, k) == pytest.approx(sim, abs=0.01)
    assert M.chance_recall([1], 10, 1) == pytest.approx(0.1)
