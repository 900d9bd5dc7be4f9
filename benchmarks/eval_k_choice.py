"""Forests of one gallery at different k against flat BoW: what ``--clusters auto``'s choice costs and gains.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/eval_k_choice.py NAME=BUNDLE.vfb [NAME=BUNDLE.vfb ...] \
        [--dataset ie_tower] [--out-name eval_k_choice]

Every bundle goes through ``evaluate_searches`` (``Index.describe`` once per query, then ``Index.search`` with the
SDK's defaults), the bundles interleaved query by query so the machine's drift hits all alike; ie_tower on its
given and cross-clip protocols, any other dataset on its given one.  Per bundle: R@1, coverage at 95 % precision (and its 95 % bootstrap interval over the queries), ECE, the
share answered at ``min_confidence=0.9`` and its precision, R@1 paired against the first bundle named (queries right
only with it / only with the first, and whether that differs beyond chance),
clusters visited, reach, and p50 of the search stage and of each of its parts (routing, descent, scoring, merge)
and of verification.  Each index keeps all its decoded clusters (256 MB cache), so the search stage compares work,
not cache misses.

Writes ``benchmarks/results/{out-name}.{json,md}`` with the date and the load average.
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
CACHE_BYTES = 256 << 20
STAGES = ("search", "routing", "descent", "scoring", "merge", "verify")


def _at_confidence(pc: dict, c: float) -> dict:
    """Share of queries answered at confidence >= c (``min_confidence=c``) and the precision of those answers."""
    above = [p for p in pc.get("curve", []) if p["threshold"] >= c]
    if not above:
        return {f"answered_at_{c:g}": 0.0, f"precision_at_{c:g}": None}
    last = above[-1]
    return {f"answered_at_{c:g}": round(100 * last["coverage"], 1), f"precision_at_{c:g}": round(100 * last["precision"], 1)}


def _paired(base, other) -> dict:
    """R@1 against the first bundle on the same queries: b (c) right only with this bundle (only with the first),
    and whether either side wins beyond chance (``b - c > 2 sqrt(b + c)``, the builder's test)."""
    from vforest.builder.metrics import wins_beyond_chance

    if len(base) != len(other):
        return {"vs_first_b_c": None, "vs_first_beyond_chance": None}
    a, d = np.asarray(base, bool), np.asarray(other, bool)
    b, c = int((d & ~a).sum()), int((~d & a).sum())
    return {"vs_first_b_c": f"{b}/{c}", "vs_first_beyond_chance": wins_beyond_chance(a, d) or wins_beyond_chance(d, a)}


def main(argv=None) -> int:
    from eval_routing import data_root
    from vforest.builder.datasets import load_dataset
    from vforest.builder.evaluation import evaluate_searches

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("bundles", nargs="+", help="NAME=PATH")
    ap.add_argument("--dataset", default="ie_tower")
    ap.add_argument("--out-name", default="eval_k_choice")
    args = ap.parse_args(argv)
    named = [b.split("=", 1) for b in args.bundles]
    if any(len(b) != 2 for b in named):
        ap.error("bundles are NAME=PATH")
    started, load0 = dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"), os.getloadavg()
    rows, cache = [], {}
    for protocol in (("given", "cross-clip") if args.dataset == "ie_tower" else ("given",)):
        ds = load_dataset(args.dataset, data_root(), protocol=protocol)
        outs = evaluate_searches(ds, [(path, {}) for _, path in named], top_k=5, describe_cache=cache,
                                 cache_bytes=CACHE_BYTES)
        first = outs[0]["right_at_1"]
        for (name, path), out in zip(named, outs):
            lat = out["latency_ms"]
            row = {"protocol": protocol, "bundle": name, "k": out["bundle"]["n_clusters"],
                   "mb": round(out["bundle"]["size_bytes"] / 1e6, 1), "queries": out["n_queries"],
                   "recall_at_1": round(100 * out["recall@1"], 1),
                   "coverage_at_95": round(100 * out["precision_coverage"]["coverage_at_precision"]["0.95"], 1),
                   "coverage_at_95_ci": "-".join(f"{100 * v:.1f}" for v in out["precision_coverage"]["coverage_at_precision_ci"]["0.95"]),
                   "ece": round(out["precision_coverage"]["ece"], 3),
                   **_at_confidence(out["precision_coverage"], 0.9),
                   "clusters_visited": round(out["query"]["mean_clusters_visited"], 2),
                   "reach": round(100 * out["query"]["reach"], 1),
                   **_paired(first, out["right_at_1"])}
            for stage in STAGES:
                row[f"{stage}_ms_p50"] = round(lat[stage]["p50"], 2) if stage in lat else None
            rows.append(row)
            print(row, flush=True)
    out = {"started": started, "finished": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
           "load_start": load0, "load_end": os.getloadavg(), "cpus": os.cpu_count(), "dataset": args.dataset,
           "command": "python benchmarks/eval_k_choice.py " + " ".join(args.bundles), "rows": rows}
    res = HERE / "results"
    (res / f"{args.out_name}.json").write_text(json.dumps(out, indent=1) + "\n")
    cols = list(rows[0])
    lines = [f"# {args.dataset}: forests at different k against flat BoW (benchmarks/eval_k_choice.py)", "",
             f"Measured {out['started']} .. {out['finished']} on {out['cpus']} cores; load average "
             f"{[round(x, 2) for x in load0]} at the start, {[round(x, 2) for x in out['load_end']]} at the end. "
             f"Command: `{out['command']}`. Bundles interleaved query by query; each query described once; SDK "
             "defaults (\"auto\" visiting steered by verification); p50 in ms; search = routing + descent + scoring "
             "+ merge (+ the stop's checks).", "",
             "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join("-" if r[c] is None else str(r[c]) for c in cols) + " |" for r in rows]
    (res / f"{args.out_name}.md").write_text("\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
