"""`vforest eval --protocol walk`: each held-out video is a walk, in frame order, against a gallery
without that video.

For every video that holds query frames, all its frames (gallery and query split) are queried in
frame order through the SDK (``Index.describe`` + ``Index.search``), with the video's own images
excluded from the ranking (``exclude=``) and from the walk model (``PlaceFilter.from_index(...,
exclude_walks=[video])``).  Each frame is searched

* ``none``: without any hint;
* ``filter``: with the true value of the coarsest informative level as a filter
  (``where={"floor": truth}``) and the same value as the walk model's prior, as an app that knows
  the deck from the work order would.

The two searches of a frame run back to back in alternating order, so their timings are
interleaved query by query.  Reported per mode and level: per-frame R@1 raw (the result's level
answer) and smoothed (the walk model's), the frames until the walk first holds a correct settled
answer, how often a settled answer is wrong, and the calibration (reliability table, expected
calibration error) of the single-frame per-level probabilities.
"""

from __future__ import annotations

import os
import sys
import time
from collections import defaultdict
from typing import Optional, Sequence

import numpy as np

from vforest.builder.datasets import Dataset, Item


class WalkEvalError(ValueError):
    """The walk protocol cannot run on this dataset / bundle."""


def dataset_walks(dataset: Dataset, limit_walks: Optional[int] = None) -> list[tuple[str, list[Item]]]:
    """(video, frames in frame order) for every video that holds a query frame; at most ``limit_walks`` of them,
    evenly spread over the sorted video names."""
    if limit_walks is not None and (isinstance(limit_walks, bool) or not isinstance(limit_walks, int) or limit_walks < 1):
        raise WalkEvalError(f"--limit-walks must be a positive integer, got {limit_walks!r}")
    frames: dict[str, list[Item]] = defaultdict(list)
    with_query = set()
    for it in list(dataset.gallery) + list(dataset.queries):
        if it.clip is None:
            raise WalkEvalError(f"dataset {dataset.name!r} has no clip (video) ids; the walk protocol needs them")
        frames[it.clip].append(it)
        if it.split == "query":
            with_query.add(it.clip)
    walks = [(c, sorted(frames[c], key=lambda it: it.source)) for c in sorted(with_query)]
    if limit_walks is not None and limit_walks < len(walks):
        walks = [walks[i] for i in np.unique(np.linspace(0, len(walks) - 1, limit_walks).round().astype(int))]
    return walks


def _calibration(probs: list[float], correct: list[bool], bins: int = 10) -> dict:
    p = np.asarray(probs, np.float64)
    y = np.asarray(correct, np.float64)
    if p.size == 0:
        return {"ece": None, "bins": []}
    edges = np.linspace(0.0, 1.0, bins + 1)
    idx = np.clip(np.digitize(p, edges[1:-1]), 0, bins - 1)
    rows, ece = [], 0.0
    for b in range(bins):
        m = idx == b
        if not m.any():
            continue
        conf, acc = float(p[m].mean()), float(y[m].mean())
        ece += m.mean() * abs(conf - acc)
        rows.append({"range": [float(edges[b]), float(edges[b + 1])], "n": int(m.sum()), "mean_p": conf, "accuracy": acc})
    return {"ece": float(ece), "mean_p": float(p.mean()), "accuracy": float(y.mean()), "bins": rows}


def _mean(values) -> Optional[float]:
    """The mean, or None over no values (numpy would warn and give NaN)."""
    return float(np.mean(values)) if len(values) else None


def _median(values) -> Optional[float]:
    return float(np.median(values)) if len(values) else None


def _ratio(num: Optional[float], den: Optional[float]) -> Optional[float]:
    return None if num is None or den is None else float(num / max(den, 1e-9))


def check_levels(dataset: Dataset, walks: Sequence[tuple[str, list[Item]]], names: Sequence[str]) -> None:
    """Every frame must carry a value for each of the bundle's levels; checked before any search."""
    for _, frames in walks:
        for it in frames:
            if len(it.levels) != len(names):
                raise WalkEvalError(f"{it.source}: dataset levels {it.levels} do not match the bundle's {names} "
                                    f"(CSV datasets: pass --levels {','.join(names)})")


def summarize_modes(names: Sequence[str], rec: dict, first_ok: dict, timing: dict, total_ms: dict) -> dict:
    """Per mode: the per-level rates, walks settled correct, search timings; None where nothing was measured."""
    out = {}
    for m in rec:
        r = rec[m]
        per = {}
        for key in ["place"] + list(names):
            per[key] = {
                "raw_r1": _mean(r[f"raw_{key}"]),
                "smoothed_r1": _mean(r[f"smooth_{key}"]),
                "settled_fraction": _mean(r[f"settled_{key}"]),
                "settled_wrong_fraction": _mean(r[f"settled_wrong_{key}"]),
            }
        for name in names:
            per[name]["calibration"] = _calibration(r[f"raw_p_{name}"], r[f"raw_{name}"])
        got = [w["first_correct_settled"] for w in first_ok[m] if w["first_correct_settled"] is not None]
        out[m] = {
            "per_level": per,
            "top_hit_place_r1": _mean(r["top_hit_place"]),
            "walks_settled_correct": len(got),
            "frames_to_correct_settled": {"median": _median(got), "mean": _mean(got)},
            "walks": first_ok[m],
            "search_ms": {"p50": _median(timing[m]), "mean": _mean(timing[m])},
            "result_total_ms_p50": _median(total_ms[m]),
        }
    return out


def summarize_timing(timing: dict, describe_ms: Sequence[float]) -> dict:
    """Filtered over unfiltered search time; None where either side has no samples."""
    t_none, t_filter, d = _mean(timing["none"]), _mean(timing["filter"]), _mean(describe_ms)
    return {
        "search_ratio_of_medians": _ratio(_median(timing["filter"]), _median(timing["none"])),
        "search_ratio_of_means": _ratio(t_filter, t_none),
        "with_describe_ratio_of_means": (None if None in (t_none, t_filter, d) else _ratio(t_filter + d, t_none + d)),
        "describe_ms_mean": d,
    }


def evaluate_walks(dataset: Dataset, bundle_path: str | os.PathLike, *, top_k: int = 5, visit: Optional[int] = None,
                   filter_level: Optional[str] = None, limit_walks: Optional[int] = None, model_path=None,
                   threads: int = 2, progress: bool = False) -> dict:
    """Run the walk protocol (see the module doc); returns a JSON-friendly dict."""
    from vforest.sdk import Index, PlaceFilter

    walks = dataset_walks(dataset, limit_walks)
    index = Index.open(bundle_path, model_path=model_path, threads=threads)
    try:
        ph = index.hierarchy
        if ph is None:
            raise WalkEvalError(f"{bundle_path}: the bundle has no place levels (build it with --levels)")
        names = list(ph.level_names)
        if filter_level is None:  # the coarsest level with more than one value (the deck)
            filter_level = next((n for n, v in zip(names, ph.values) if len(v) > 1), names[0])
        if filter_level not in names:
            raise WalkEvalError(f"--filter-level {filter_level!r} is not a level of the bundle ({', '.join(names)})")
        flv = names.index(filter_level)
        check_levels(dataset, walks, names)
        sources = [r.source for r in index.images]
        to_gallery = dataset.map_bundle_sources(sources)
        bundle_of_clip: dict[str, list[int]] = defaultdict(list)
        for b, g in enumerate(to_gallery):
            if g >= 0 and dataset.gallery[int(g)].clip is not None:
                bundle_of_clip[dataset.gallery[int(g)].clip].append(b)
        modes = ("none", "filter")
        rec = {m: defaultdict(list) for m in modes}  # per-frame records
        first_ok = {m: [] for m in modes}
        timing = {m: [] for m in modes}
        total_ms = {m: [] for m in modes}
        describe_ms = []
        n_frames = 0
        for wi, (clip, frames) in enumerate(walks):
            excl = bundle_of_clip.get(clip, [])
            filters = {m: PlaceFilter.from_index(index, exclude_walks=[clip]) for m in modes}
            first = {m: None for m in modes}
            for fi, it in enumerate(frames):
                truth = it.levels
                t0 = time.perf_counter()
                feats = index.describe(it.path)
                describe_ms.append((time.perf_counter() - t0) * 1000.0)
                order = modes if (n_frames % 2 == 0) else tuple(reversed(modes))
                results = {}
                for m in order:
                    kw = dict(top_k=top_k, visit=visit, exclude=excl or None)
                    if m == "filter":
                        kw["where"] = {filter_level: truth[flv]}
                    t0 = time.perf_counter()
                    results[m] = index.search(feats, **kw)
                    timing[m].append((time.perf_counter() - t0) * 1000.0)  # the search stages only
                    total_ms[m].append(results[m].timings.total)
                for m in modes:
                    res = results[m]
                    pri = {filter_level: {truth[flv]: 1.0}} if m == "filter" else None
                    est = filters[m].update_from_result(res, priors=pri)
                    raw_levels = res.levels
                    r = rec[m]
                    for lv, name in enumerate(names):
                        raw_ok = raw_levels[lv].value == truth[lv]
                        r[f"raw_{name}"].append(raw_ok)
                        r[f"raw_p_{name}"].append(raw_levels[lv].probability)
                        r[f"smooth_{name}"].append(est.levels[lv].value == truth[lv])
                        r[f"settled_{name}"].append(est.settled[lv])
                        r[f"settled_wrong_{name}"].append(est.settled[lv] and est.levels[lv].value != truth[lv])
                    place_truth = "/".join(truth)
                    r["raw_place"].append(all(raw_levels[lv].value == truth[lv] for lv in range(len(names))))
                    smooth_place = all(est.levels[lv].value == truth[lv] for lv in range(len(names)))
                    r["smooth_place"].append(smooth_place)
                    settled = all(est.settled)
                    r["settled_place"].append(settled)
                    r["settled_wrong_place"].append(settled and not smooth_place)
                    r["top_hit_place"].append(bool(res.hits) and res.hits[0].place == place_truth)
                    if first[m] is None and settled and smooth_place:
                        first[m] = fi + 1
                n_frames += 1
            for m in modes:
                first_ok[m].append({"walk": clip, "frames": len(frames), "first_correct_settled": first[m]})
            if progress:
                print(f"  walk {wi + 1}/{len(walks)} {clip}: {len(frames)} frames", file=sys.stderr, flush=True)
        out = {"dataset": dataset.name, "bundle": os.fspath(bundle_path), "levels": names,
               "filter_level": filter_level, "n_walks": len(walks), "n_frames": n_frames, "top_k": top_k,
               "visit": visit, "reliability": dict(zip(names, [float(x) for x in ph.reliability])),
               "walk_evidence_exponent": ph.walk_evidence_exponent}
        out["modes"] = summarize_modes(names, rec, first_ok, timing, total_ms)
        out["filtered_over_unfiltered"] = summarize_timing(timing, describe_ms)
        return out
    finally:
        index.close()


def _fmt(value: Optional[float], spec: str, suffix: str = "", width: int = 0) -> str:
    """``value`` formatted, or '-' where nothing was measured (None, or a NaN from an old result)."""
    if value is None or not np.isfinite(value):
        return f"{'-':>{width}}"
    return f"{format(value, spec)}{suffix}".rjust(width)


def _pct(value: Optional[float], width: int) -> str:
    return _fmt(None if value is None else 100 * value, ".1f", "%", width)


def format_walk_table(res: dict) -> str:
    names = ["place"] + list(res["levels"])
    rel = ", ".join(f"{k} {_fmt(v, '.3f')}" for k, v in (res.get("reliability") or {}).items())
    lines = [f"walk protocol: {res['dataset']}, {res['n_walks']} walks, {res['n_frames']} frames; bundle {res['bundle']}",
             f"  per-level reliability (build-time calibration): {rel or '-'}; walk evidence exponent "
             f"{_fmt(res.get('walk_evidence_exponent', 1.0), 'g')}"]
    for m, r in res["modes"].items():
        label = "no hint" if m == "none" else f"{res['filter_level']} given as filter"
        lines.append(f"  [{label}]")
        lines.append(f"    {'level':<10} {'raw R@1':>8} {'smoothed':>9} {'settled':>8} {'settled&wrong':>14}")
        for k in names:
            p = r["per_level"][k]
            lines.append(f"    {k:<10} {_pct(p['raw_r1'], 8)} {_pct(p['smoothed_r1'], 9)} "
                         f"{_pct(p['settled_fraction'], 8)} {_pct(p['settled_wrong_fraction'], 14)}")
        f = r["frames_to_correct_settled"]
        lines.append(f"    walks reaching a correct settled place: {r['walks_settled_correct']}/{res['n_walks']}"
                     + (f", after {f['median']:.0f} frames (median)" if f["median"] is not None else ""))
        for k in res["levels"]:
            c = r["per_level"][k]["calibration"]
            if c["ece"] is not None:
                lines.append(f"    calibration {k}: mean p {c['mean_p']:.3f} vs accuracy {c['accuracy']:.3f}, ECE {c['ece']:.3f}")
        lines.append(f"    search p50 {_fmt(r['search_ms']['p50'], '.2f', ' ms')}")
    fr = res["filtered_over_unfiltered"]
    lines.append(f"  filtered / unfiltered search time: {_fmt(fr['search_ratio_of_means'], '.2f', 'x')} (means), "
                 f"{_fmt(fr['search_ratio_of_medians'], '.2f', 'x')} (medians); "
                 f"with describe {_fmt(fr['with_describe_ratio_of_means'], '.2f', 'x')}")
    return "\n".join(lines)


def write_json(res: dict, path: str) -> None:
    """Strict JSON (null where nothing was measured), written atomically."""
    from vforest.format.atomic import write_atomic
    from vforest.format.text import strict_json

    write_atomic(path, strict_json(res, indent=2, sort_keys=True))
