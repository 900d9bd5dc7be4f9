"""What one cluster visit costs, in images searched.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/bench_visit_cost.py rootsift=FLAT.vfb orb=FLAT_ORB.vfb \
        [--dataset ie_tower] [--queries 126] [--rounds 3]

A query's search stage costs a tree descent per visited cluster, plus scoring and merging that grow with the
images the visited clusters hold.  On a flat bundle (k = 1, the builder's tree shape) this measures, through
``Index.search`` (verification off, so only the search stage runs), the descent's milliseconds and the
scoring + merge milliseconds per image of the gallery.  Their ratio, ``images_per_visit``, is how many images
one more visit costs as much as: the constant a ``--clusters auto`` rule that charges each visit its descent
would need (``eval_k_choice.py`` measures the k such a rule picks against the shipped rule's).  Bundles are
interleaved query by query, each query described once per bundle.

Writes ``benchmarks/results/visit_cost.{json,md}`` with the date and the load average.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))


def main(argv=None) -> int:
    from vforest.builder.datasets import load_dataset
    from vforest.sdk import Index

    import eval_routing as E

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("bundles", nargs="+", help="NAME=PATH of flat (k = 1) bundles")
    ap.add_argument("--dataset", default="ie_tower")
    ap.add_argument("--queries", type=int, default=126, help="every n-th query so that this many are used")
    ap.add_argument("--rounds", type=int, default=3, help="passes over the queries; the first is a warm-up")
    ap.add_argument("--out", type=Path, default=HERE / "results")
    args = ap.parse_args(argv)
    named = [b.split("=", 1) for b in args.bundles]
    if any(len(b) != 2 for b in named):
        ap.error("bundles are NAME=PATH")
    started, load0 = dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"), os.getloadavg()
    ds = load_dataset(args.dataset, E.data_root(), protocol="given")
    step = max(1, len(ds.queries) // max(1, args.queries))
    queries = ds.queries[::step][:args.queries]
    indexes = {}
    for name, path in named:
        ix = Index.open(path, threads=2, cache_bytes=1 << 30)
        if ix.bundle.n_clusters != 1:
            ap.error(f"{name}: {path} has {ix.bundle.n_clusters} clusters; give a flat (k = 1) bundle")
        indexes[name] = ix
    feats = {name: [ix.describe(q.path) for q in queries] for name, ix in indexes.items()}
    stage = {name: {"descent": [], "scoring_merge": []} for name in indexes}
    names = list(indexes)
    for rnd in range(max(2, args.rounds)):
        for qi in range(len(queries)):
            for j in range(len(names)):
                name = names[(qi + j) % len(names)]
                t = indexes[name].search(feats[name][qi], verify=0).timings_ms
                if rnd:
                    stage[name]["descent"].append(t.get("descent", 0.0))
                    stage[name]["scoring_merge"].append(t.get("scoring", 0.0) + t.get("merge", 0.0))
    rows = []
    for name, ix in indexes.items():
        lc = ix.bundle.local_config
        tree = ix.bundle.cluster(0).tree
        n = int(ix.bundle.n_images)
        d50 = float(np.median(stage[name]["descent"]))
        s50 = float(np.median(stage[name]["scoring_merge"]))
        per_image_us = 1000.0 * s50 / n
        rows.append({"bundle": name, "path": ix.path, "features": lc.kind, "layout": lc.descriptor_layout,
                     "branching": int(tree.branching), "depth": int(tree.depth), "images": n,
                     "samples": len(stage[name]["descent"]), "descent_ms_p50": round(d50, 3),
                     "scoring_merge_ms_p50": round(s50, 3), "per_image_us": round(per_image_us, 3),
                     "images_per_visit": round(d50 / (s50 / n), 0)})
    out = {"started": started, "finished": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
           "load_start": load0, "load_end": os.getloadavg(), "cpus": os.cpu_count(), "dataset": args.dataset,
           "queries": len(queries), "rounds": args.rounds,
           "command": "python benchmarks/bench_visit_cost.py " + " ".join(argv if argv is not None else sys.argv[1:]),
           "rows": rows}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "visit_cost.json").write_text(json.dumps(out, indent=1) + "\n")
    cols = ["bundle", "features", "layout", "branching", "depth", "images", "samples", "descent_ms_p50",
            "scoring_merge_ms_p50", "per_image_us", "images_per_visit"]
    lines = ["# What one cluster visit costs, in images searched (benchmarks/bench_visit_cost.py)", "",
             f"Measured {out['started']} .. {out['finished']} on {out['cpus']} cores; load average "
             f"{[round(x, 2) for x in load0]} at the start, {[round(x, 2) for x in out['load_end']]} at the end. "
             f"Command: `{out['command']}`. {args.dataset} given split, {len(queries)} queries, the bundles "
             "interleaved query by query, verification off, the first round a warm-up. p50 in ms.", "",
             "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(str(r[c]) for c in cols) + " |" for r in rows]
    (args.out / "visit_cost.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
