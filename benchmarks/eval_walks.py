"""ie_tower walks: each query video held out of the gallery, through the SDK's query path.

    nice -n 10 .venv/bin/python benchmarks/eval_walks.py --bundle /tmp/vforest_cache/i15_ie_levels.vfb \
        [--attach-to /tmp/vforest_cache/i15_ie_base.vfb] [--limit-walks N] [--out benchmarks/results]

The bundle is built from the ie_tower gallery CSV with ``--levels floor,area``
(``vforest eval --dataset ie_tower --write-build-csv g.csv`` writes the floor, area and clip
columns).  ``--attach-to BASE`` instead takes a bundle built from the same gallery without
levels and adds the hierarchy with the builder's own functions (``make_hierarchy`` with the
default transit pattern, then ``calibrate_bundle``: the same steps ``vforest build --levels``
runs after writing), which saves re-extracting 2,373 images on a shared machine.
Results go to ``eval_walks.md`` / ``eval_walks.json`` with the date and the load average.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def attach_levels(base: str, out: str, dataset, *, queries: int, seed: int = 0) -> dict:
    from vforest.builder.hierarchy import DEFAULT_TRANSIT_PATTERN, calibrate_bundle, compile_transit_pattern, make_hierarchy
    from vforest.format import open_bundle, write_bundle

    pattern = compile_transit_pattern(DEFAULT_TRANSIT_PATTERN)
    with open_bundle(base) as b:
        content = b.to_content()
    items = [dataset.gallery[int(j)] for j in dataset.map_bundle_sources([r.source for r in content.images])]
    content.hierarchy = make_hierarchy(dataset.level_names, [it.levels for it in items],
                                       [bool(pattern.search(it.levels[-1])) for it in items],
                                       [it.clip for it in items], [it.source for it in items])
    write_bundle(out, content)
    t0 = time.perf_counter()
    _, rep = calibrate_bundle(out, [it.path for it in items], max_queries=queries, seed=seed)
    rep["seconds"] = time.perf_counter() - t0
    rep["transit_areas"] = sorted({it.levels[-1] for it in items if pattern.search(it.levels[-1])})
    return rep


def ceilings(dataset, limit_walks=None) -> dict:
    """Per level (and the place), the fraction of walk frames whose value is in another video of the gallery:
    with the whole video held out, no search can answer the others."""
    from collections import defaultdict

    from vforest.builder.walk_eval import dataset_walks

    walks = dataset_walks(dataset, limit_walks)
    names = list(dataset.level_names)
    keys = {"place": lambda lv: tuple(lv), **{n: (lambda j: lambda lv: lv[j])(j) for j, n in enumerate(names)}}
    clips = {k: defaultdict(set) for k in keys}
    for it in dataset.gallery:
        for k, f in keys.items():
            clips[k][f(it.levels)].add(it.clip)
    hit = {k: 0 for k in keys}
    n = 0
    for clip, frames in walks:
        for it in frames:
            n += 1
            for k, f in keys.items():
                hit[k] += bool(clips[k][f(it.levels)] - {clip})
    return {k: hit[k] / max(n, 1) for k in keys}


def markdown(res: dict, command: str) -> str:
    """The results file: what was run, when, under which load, each target met or missed."""
    m = res["measured"]
    none, filt = res["modes"]["none"]["per_level"], res["modes"]["filter"]["per_level"]
    fr = res["filtered_over_unfiltered"]
    settled_wrong = max(none["place"]["settled_wrong_fraction"], filt["place"]["settled_wrong_fraction"])

    def verdict(ok: bool) -> str:
        return "met" if ok else "**missed**"

    from vforest.format import open_bundle

    with open_bundle(res["bundle"]) as b:
        c0 = b.cluster_info(0)
        shape = (f"{b.n_images:,} frames; k = {b.n_clusters} clusters, B{c0.branching} L{c0.depth} trees, "
                 f"{b.local_config.kind} features, router {b.routing.router if b.routing else 'centroids'}, "
                 f"verification {'on' if b.verification is not None else 'off'}")
    lines = [
        "# ie_tower walks: hierarchical places, filtered search, the walk model (issue 15)",
        "",
        f"Measured {m['started']} on the shared {m['cpu_count']}-core machine, load average "
        f"{m['loadavg_before'][0]:.1f} before / {m['loadavg_after'][0]:.1f} after (other engineers' jobs ran too; "
        "timings are noisy, accuracy is exact). Every figure comes from `Index.describe` + `Index.search` "
        "(the SDK's shipped query path) and `PlaceFilter.from_index`.",
        "",
        f"Command: `{command}`",
        "",
        f"* Bundle: {res['bundle']} (ie_tower gallery, {shape}; levels {', '.join(res['levels'])}; "
        f"EfficientNet-Lite0 int8); the SDK's default visit and top_k {res['top_k']}.",
        f"* Walks: {res['n_walks']} videos that hold query frames, every frame of each (gallery and query split, "
        f"{res['n_frames']} frames), in frame order; the video's own images are excluded from the ranking and from "
        "the walk model's learned transitions.",
        f"* Per-level reliability fitted at build time on held-out gallery frames: {res['reliability']}; the walk "
        f"model's evidence exponent fitted on held-out gallery walk segments: {res['walk_evidence_exponent']}.",
    ]
    if res.get("calibration"):
        c = res["calibration"]
        lines.append(f"* Calibration queries: {c['queries']} held-out gallery frames, their own video excluded; their "
                     f"top-1 per level {c['held_out_top1']}; transit areas (default pattern) {c['transit_areas']}.")
    lines += ["", "## Per-frame R@1 per level, raw (single frame) and smoothed (walk model)", "",
              "| mode | level | raw R@1 | smoothed R@1 | settled | settled and wrong |", "|---|---|---|---|---|---|"]
    for mode, label in (("none", "no hint"), ("filter", f"{res['filter_level']} given as filter")):
        for k in ["place"] + list(res["levels"]):
            p = res["modes"][mode]["per_level"][k]
            lines.append(f"| {label} | {k} | {100 * p['raw_r1']:.1f} % | {100 * p['smoothed_r1']:.1f} % | "
                         f"{100 * p['settled_fraction']:.1f} % | {100 * p['settled_wrong_fraction']:.1f} % |")
    if res.get("ceilings"):
        c = res["ceilings"]
        lines += ["", "Ceiling (the frame's value is in another video of the gallery; no search can answer the others): "
                  + ", ".join(f"{k} {100 * v:.1f} %" for k, v in c.items()) + "."]
    lines += ["", "## Frames to a correct settled answer (place: every level settled and right)", ""]
    for mode in ("none", "filter"):
        r = res["modes"][mode]
        f = r["frames_to_correct_settled"]
        lines.append(f"* {mode}: {r['walks_settled_correct']} of {res['n_walks']} walks reach one; median "
                     f"{f['median']} frames, mean {f['mean']}" if f["median"] is not None else
                     f"* {mode}: no walk reaches a correct settled place")
    lines += ["", "## Calibration of the single-frame per-level probabilities (held-out videos)", "",
              "| mode | level | mean p of the answer | accuracy | ECE |", "|---|---|---|---|---|"]
    for mode in ("none", "filter"):
        for k in res["levels"]:
            c = res["modes"][mode]["per_level"][k]["calibration"]
            lines.append(f"| {mode} | {k} | {c['mean_p']:.3f} | {c['accuracy']:.3f} | {c['ece']:.3f} |")
    area = res["levels"][-1]
    lines += ["", "## Targets", "", "| target | measured | |", "|---|---|---|",
              f"| {area} R@1 >= 90 % per frame, smoothed (no hint) | {100 * none[area]['smoothed_r1']:.1f} % | "
              f"{verdict(none[area]['smoothed_r1'] >= 0.90)} |",
              f"| place R@1 >= 80 % smoothed, {res['filter_level']} as filter | {100 * filt['place']['smoothed_r1']:.1f} % | "
              f"{verdict(filt['place']['smoothed_r1'] >= 0.80)} |",
              f"| place R@1 >= 35 % smoothed, no hint | {100 * none['place']['smoothed_r1']:.1f} % | "
              f"{verdict(none['place']['smoothed_r1'] >= 0.35)} |",
              f"| settled-and-wrong <= 5 % of frames (place, worse mode) | {100 * settled_wrong:.1f} % | "
              f"{verdict(settled_wrong <= 0.05)} |",
              f"| filtered query <= 1.2x unfiltered (search stages, interleaved per query, mean) | "
              f"{fr['search_ratio_of_means']:.2f}x (medians {fr['search_ratio_of_medians']:.2f}x; with describe "
              f"{fr['with_describe_ratio_of_means']:.2f}x) | {verdict(fr['search_ratio_of_means'] <= 1.2)} |",
              "", "Search p50: no hint {:.2f} ms, filtered {:.2f} ms; describe mean {:.1f} ms.".format(
                  res["modes"]["none"]["search_ms"]["p50"], res["modes"]["filter"]["search_ms"]["p50"],
                  fr["describe_ms_mean"]), ""]
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bundle", required=True)
    ap.add_argument("--attach-to", default=None, metavar="BASE.vfb")
    ap.add_argument("--calibration-queries", type=int, default=240)
    ap.add_argument("--limit-walks", type=int, default=None)
    ap.add_argument("--visit", type=int, default=None)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results"))
    args = ap.parse_args(argv)

    from vforest.builder.datasets import load_dataset
    from vforest.builder.walk_eval import evaluate_walks, format_walk_table

    ds = load_dataset("ie_tower", protocol="given")
    started = datetime.datetime.now().isoformat(timespec="minutes")
    load_before = os.getloadavg()
    calib = None
    if args.attach_to:
        calib = attach_levels(args.attach_to, args.bundle, ds, queries=args.calibration_queries)
        print("calibration:", json.dumps(calib), flush=True)
    t0 = time.perf_counter()
    res = evaluate_walks(ds, args.bundle, visit=args.visit, limit_walks=args.limit_walks, progress=True)
    res["seconds"] = time.perf_counter() - t0
    res["measured"] = {"started": started, "loadavg_before": load_before, "loadavg_after": os.getloadavg(),
                       "cpu_count": os.cpu_count()}
    res["calibration"] = calib
    res["ceilings"] = ceilings(ds, args.limit_walks)
    table = format_walk_table(res)
    print(table)
    out = Path(args.out)
    (out / "eval_walks.json").write_text(json.dumps(res, indent=2, sort_keys=True))
    (out / "eval_walks.md").write_text(markdown(res, "nice -n 10 .venv/bin/python benchmarks/eval_walks.py "
                                                + " ".join(argv if argv is not None else sys.argv[1:])) + "\n")
    print(f"wrote {out / 'eval_walks.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
