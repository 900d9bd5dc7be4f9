"""Fit verification, fusion and confidence from the gallery itself (held-out gallery frames against the rest).

Each held-out gallery image is queried against the bundle with itself excluded, through the SDK's own
search (its stored features stand in for a photo).  Its top-N merged candidates are verified with both
geometric models; a candidate is a positive when it shows the same place.  Then:

1. per model, a logistic fusion of :data:`vforest.sdk.fusion.FUSION_FEATURES`; the model (homography or
   fundamental matrix) is chosen by its fused answers out of fold (2-fold by query): the homography, unless the
   fundamental matrix is right for more frames beyond chance (it costs several times more per candidate);
2. a logistic confidence on :data:`vforest.sdk.fusion.CONFIDENCE_FEATURES` of the out-of-fold answers, so
   it is calibrated on answers the fusion did not see.

Reported (build report, ``verification``): samples, coefficients, the self-test's R@1 unfused / fused, and
the out-of-fold reliability (expected calibration error) of the confidence.  scikit-learn (builder only).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Optional, Sequence

import numpy as np

from vforest.format.model import VerificationModel
from vforest.sdk.fusion import (
    CONFIDENCE_FEATURES,
    FUSION_FEATURES,
    FusionModel,
    answer_features,
    candidate_features,
    fuse,
)

from .metrics import wins_beyond_chance

MIN_CLASS_SAMPLES = 10


@dataclass
class SelfTestQuery:
    """One held-out gallery image's search, before fusion."""

    place: str
    candidate_places: list[str]  # rank order (merged)
    merged: np.ndarray  # merged scores, rank order
    global_sim: np.ndarray  # cosine similarity of the global descriptors, rank order
    inliers: dict[str, np.ndarray] = field(default_factory=dict)  # model -> (n_verified,) inliers
    n_verified: int = 0
    evidence: float = 1.0


def _fit_logistic(x: np.ndarray, y: np.ndarray, c: float = 1.0) -> np.ndarray:
    from sklearn.linear_model import LogisticRegression

    mu = x.mean(axis=0)
    sd = x.std(axis=0)
    sd[sd < 1e-9] = 1.0
    lr = LogisticRegression(C=c, max_iter=2000)
    lr.fit((x - mu) / sd, y)
    w = lr.coef_[0] / sd
    b = float(lr.intercept_[0] - (lr.coef_[0] * mu / sd).sum())
    return np.concatenate([[b], w])


def _candidate_xy(qs: Sequence[SelfTestQuery], model: str) -> tuple[np.ndarray, np.ndarray]:
    xs, ys = [], []
    for q in qs:
        k = q.n_verified
        if k == 0:
            continue
        xs.append(candidate_features(q.merged[:k], q.global_sim[:k], q.inliers[model][:k], q.evidence))
        ys.append(np.array([p == q.place for p in q.candidate_places[:k]]))
    if not xs:
        return np.zeros((0, len(FUSION_FEATURES))), np.zeros(0, bool)
    return np.concatenate(xs), np.concatenate(ys)


def _answers(qs: Sequence[SelfTestQuery], model: str, coef: np.ndarray):
    """(features, right) of the answered queries, and right per query (an unanswered query is not right)."""
    fm = FusionModel(coef, None)
    feats, right, per_query = [], [], np.zeros(len(qs), bool)
    for i, q in enumerate(qs):
        a = fuse(q.candidate_places, q.merged, q.global_sim, q.inliers[model], q.n_verified, q.evidence, fm)
        if a.place is None:
            continue
        feats.append(answer_features(a.place_probability, a.runner_up_probability, a.best_inliers, q.evidence,
                                     a.rival_inliers))
        right.append(a.place == q.place)
        per_query[i] = right[-1]
    return np.asarray(feats).reshape(-1, len(CONFIDENCE_FEATURES)), np.asarray(right, bool), per_query


def _choose_model(usable: dict, models: Sequence[str]) -> tuple[str, str]:
    """The first usable model of ``models`` (the cheapest to fit: homography), unless another one's fused answers
    are right for more held-out frames beyond chance (:func:`wins_beyond_chance`, paired over the same frames).
    A fundamental-matrix fit costs several times a homography's per candidate, so a tie keeps the homography."""
    order = [m for m in models if m in usable]
    chosen = order[0]
    for alt in order[1:]:
        if wins_beyond_chance(usable[chosen]["oof_right_by_query"], usable[alt]["oof_right_by_query"]):
            chosen = alt
    rates = ", ".join(f"{m} {usable[m]['r1_fused_oof']:.3f}" for m in order)
    return chosen, (f"{chosen}: held-out fused R@1 {rates} over {usable[order[0]]['oof_right_by_query'].size} frames "
                    f"({order[0]} unless another model wins beyond chance)")


def _folds(n: int) -> list[np.ndarray]:
    idx = np.arange(n)
    return [idx[idx % 2 == 0], idx[idx % 2 == 1]]


def expected_calibration_error(conf: np.ndarray, right: np.ndarray, bins: int = 10) -> float:
    conf, right = np.asarray(conf, float), np.asarray(right, float)
    if conf.size == 0:
        return float("nan")
    edges = np.linspace(0, 1, bins + 1)
    which = np.clip(np.digitize(conf, edges) - 1, 0, bins - 1)
    err = 0.0
    for b in range(bins):
        m = which == b
        if m.any():
            err += m.mean() * abs(conf[m].mean() - right[m].mean())
    return float(err)


def fit_verification(
    qs: Sequence[SelfTestQuery], *, top_n: int, threshold_px: float, models: Sequence[str] = ("homography", "fundamental")
) -> tuple[Optional[VerificationModel], dict]:
    """The fitted :class:`VerificationModel` (None when the gallery gives too few positives or negatives) and
    the report dict."""
    qs = [q for q in qs if q.candidate_places]
    report: dict = {"self_test_queries": len(qs), "top_n": int(top_n), "threshold_px": float(threshold_px)}
    if not qs:
        report["fitted"] = False
        report["reason"] = "no held-out gallery query returned candidates"
        return None, report
    report["r1_merged"] = float(np.mean([q.candidate_places[0] == q.place for q in qs]))
    folds = _folds(len(qs))
    per_model: dict[str, dict] = {}
    for model in models:
        x, y = _candidate_xy(qs, model)
        n_pos, n_neg = int(y.sum()), int((~y).sum())
        entry: dict = {"samples": int(y.size), "positives": n_pos, "negatives": n_neg}
        per_model[model] = entry
        if min(n_pos, n_neg) < MIN_CLASS_SAMPLES:
            entry["skipped"] = f"too few positives / negatives ({n_pos} / {n_neg}; need {MIN_CLASS_SAMPLES} each)"
            continue
        oof_feats, oof_right, by_query = [], [], np.zeros(len(qs), bool)
        for k, test in enumerate(folds):
            train = folds[1 - k]
            xt, yt = _candidate_xy([qs[i] for i in train], model)
            if min(int(yt.sum()), int((~yt).sum())) < 2:
                xt, yt = x, y
            coef = _fit_logistic(xt, yt)
            f, r, per_query = _answers([qs[i] for i in test], model, coef)
            oof_feats.append(f)
            oof_right.append(r)
            by_query[test] = per_query
        entry["oof_feats"] = np.concatenate(oof_feats)
        entry["oof_right"] = np.concatenate(oof_right)
        entry["oof_right_by_query"] = by_query
        entry["r1_fused_oof"] = float(entry["oof_right"].mean()) if entry["oof_right"].size else 0.0
        entry["coefficients"] = _fit_logistic(x, y)
        entry["r1_inliers_only"] = float(np.mean([
            q.candidate_places[int(np.argmax(q.inliers[model][:q.n_verified]))] == q.place for q in qs if q.n_verified
        ]))
    usable = {m: e for m, e in per_model.items() if "coefficients" in e}
    report["models"] = {m: {k: v for k, v in e.items() if k not in ("oof_feats", "oof_right", "oof_right_by_query", "coefficients")}
                        for m, e in per_model.items()}
    if not usable:
        report["fitted"] = False
        report["reason"] = "; ".join(f"{m}: {e.get('skipped')}" for m, e in per_model.items())
        return None, report
    chosen, rule = _choose_model(usable, models)
    report["geometric_model_rule"] = rule
    e = usable[chosen]
    af, ar = e["oof_feats"], e["oof_right"]
    conf_coef: Optional[np.ndarray] = None
    if min(int(ar.sum()), int((~ar).sum())) >= MIN_CLASS_SAMPLES:
        # reliability of the confidence itself, out of fold over the answers
        oof_conf = np.zeros(ar.size)
        afolds = _folds(ar.size)
        for k, test in enumerate(afolds):
            train = afolds[1 - k]
            if min(int(ar[train].sum()), int((~ar[train]).sum())) < 2:
                train = np.arange(ar.size)
            c = _fit_logistic(af[train], ar[train])
            oof_conf[test] = 1.0 / (1.0 + np.exp(-(c[0] + af[test] @ c[1:])))
        report["confidence_ece_oof"] = expected_calibration_error(oof_conf, ar)
        report["confidence_answers"] = int(ar.size)
        conf_coef = _fit_logistic(af, ar)
    else:
        report["confidence_skipped"] = f"too few right / wrong self-test answers ({int(ar.sum())} / {int((~ar).sum())})"
    report["fitted"] = True
    report["geometric_model"] = chosen
    report["fusion_coefficients"] = dict(zip(("intercept",) + FUSION_FEATURES, [round(float(v), 5) for v in e["coefficients"]]))
    if conf_coef is not None:
        report["confidence_coefficients"] = dict(zip(("intercept",) + CONFIDENCE_FEATURES, [round(float(v), 5) for v in conf_coef]))
    vm = VerificationModel(
        geometric_model=chosen,
        threshold_px=float(threshold_px),
        top_n=int(top_n),
        fusion_features=FUSION_FEATURES,
        fusion_coefficients=tuple(float(v) for v in e["coefficients"]),
        confidence_features=CONFIDENCE_FEATURES if conf_coef is not None else (),
        confidence_coefficients=tuple(float(v) for v in conf_coef) if conf_coef is not None else (),
        report_json=json.dumps(report, sort_keys=True, separators=(",", ":")),
    )
    return vm, report


def sample_held_out(places: Sequence[str], max_queries: int, seed: int) -> np.ndarray:
    """Bundle indices of the held-out gallery frames: a seeded sample, only images whose place has another image."""
    places = list(places)
    counts: dict[str, int] = {}
    for p in places:
        counts[p] = counts.get(p, 0) + 1
    ok = np.array([i for i, p in enumerate(places) if counts[p] > 1], np.int64)
    if ok.size <= max_queries:
        return ok
    rng = np.random.default_rng([int(seed), 11])
    return np.sort(rng.choice(ok, size=max_queries, replace=False))


def run_self_test(index, features_of, held_out: Sequence[int], places: Sequence[str], *, top_n: int,
                  threshold_px: float, models: Sequence[str] = ("homography", "fundamental"),
                  exclusions=None) -> list[SelfTestQuery]:
    """Query each held-out image (``features_of(i) -> QueryFeatures``) with itself excluded (or the images
    ``exclusions(i)`` lists), once per geometric model, through ``Index.search``; collect what the fit needs."""
    from vforest.sdk.fusion import evidence_of
    from vforest.sdk.scoring import global_similarity
    from vforest.sdk.verify import VerifyConfig

    out = []
    max_features = int(index.bundle.local_config.max_features)
    for i in held_out:
        f = features_of(int(i))
        excl = [int(i)] if exclusions is None else list(exclusions(int(i)))
        per_model = {}
        cand = None
        for m in models:
            res = index.search(f, top_k=top_n, exclude=excl, verify_config=VerifyConfig(top_n=top_n, model=m, threshold_px=threshold_px),
                               fuse=False)
            if cand is None:
                cand = res
            per_model[m] = np.array([h.inliers or 0 for h in res.hits[:top_n]], np.float64)
        if cand is None or not cand.hits:
            continue
        idx = np.array([h.image_index for h in cand.hits], np.int64)
        out.append(SelfTestQuery(
            place=places[int(i)],
            candidate_places=[h.place for h in cand.hits],
            merged=np.array([h.score for h in cand.hits], np.float64),
            global_sim=global_similarity(f.global_descriptor, index.bundle.image_descriptors, idx),
            inliers=per_model,
            n_verified=min(top_n, len(cand.hits)) if cand.verification is not None else 0,
            evidence=evidence_of(len(f.keypoints), max_features),
        ))
    return out
