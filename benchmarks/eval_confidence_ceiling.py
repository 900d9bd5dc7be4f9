"""How far the answer confidence's features can go: coverage at 95 % precision with the bundle's own fit, and with
a fit on the query set itself (an upper bound no build can reach, since a build never sees its queries).

    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/eval_confidence_ceiling.py BUNDLE.vfb \
        [--dataset ie_tower] [--out-name eval_confidence_ceiling]

Each query is described once (``Index.describe``) and searched once through ``Index.search`` with the SDK's
defaults, as ``vforest eval`` does; the result's ``confidence_features`` are the inputs its confidence came from.
Rows per protocol:

* ``bundle``: the bundle's fitted confidence (what ``vforest eval`` reports);
* ``fitted on these queries``: a logistic on the same features fitted on half of the queries and applied to the
  other half, both ways, over 20 seeded splits (mean and standard deviation).  The features are unchanged; only the
  fit sees data like the queries.  If this row misses a coverage target too, the features, not the fit, are what
  limit it.

Accuracy only (no timings).  Writes ``benchmarks/results/{out-name}.{json,md}`` with the date and the load average.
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
SPLITS = 20
TARGETS = (0.9, 0.95)


def collect(index, dataset) -> list:
    """Per query: (the answer's confidence features or None, right, the confidence ``min_confidence`` compares)."""
    from vforest.builder.evaluation import _match_bundle
    from vforest.sdk.fusion import CONFIDENCE_FEATURES

    ds, to_gallery, place_of_label, _, _ = _match_bundle(dataset, index)
    bundle_of_gallery = {int(g): i for i, g in enumerate(to_gallery) if g >= 0}
    rows = []
    for q in ds.queries:
        excl = [bundle_of_gallery[j] for j in ds.excluded(q) if j in bundle_of_gallery]
        r = index.search(index.describe(q.path), top_k=10, exclude=excl or None)
        right = r.place is not None and place_of_label.get(r.place) == q.place
        f = np.array([r.confidence_features[n] for n in CONFIDENCE_FEATURES]) if r.confidence_features else None
        rows.append((f, right, index.answer_confidence(r) if r.place is not None else 0.0))
    return rows


def coverage(conf, right) -> dict:
    from vforest.builder.evaluation import precision_coverage

    pc = precision_coverage(list(conf), list(right), targets=TARGETS)
    return {f"{t:g}": round(100 * pc["coverage_at_precision"][f"{t:g}"], 1) for t in TARGETS} | {"ece": round(pc["ece"], 3)}


def fitted_on_queries(rows) -> dict:
    """Coverage when a logistic on the answer features is fitted on half the queries and applied to the rest."""
    from vforest.builder.fit_verification import _fit_logistic

    idx = np.array([i for i, (f, _, _) in enumerate(rows) if f is not None])
    x = np.array([rows[i][0] for i in idx])
    y = np.array([rows[i][1] for i in idx], bool)
    right = np.array([r for _, r, _ in rows], bool)
    runs = {f"{t:g}": [] for t in TARGETS}
    for s in range(SPLITS):
        perm = np.random.default_rng(s).permutation(idx.size)
        halves = (perm[: idx.size // 2], perm[idx.size // 2:])
        conf = np.zeros(len(rows))
        for a, b in (halves, halves[::-1]):
            c = _fit_logistic(x[a], y[a])
            conf[idx[b]] = 1.0 / (1.0 + np.exp(-(c[0] + x[b] @ c[1:])))
        for t, v in coverage(conf, right).items():
            if t in runs:
                runs[t].append(v)
    return {t: [round(float(np.mean(v)), 1), round(float(np.std(v)), 1)] for t, v in runs.items()}


def main(argv=None) -> int:
    from eval_routing import data_root
    from vforest.builder.datasets import load_dataset
    from vforest.sdk import Index

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("bundle")
    ap.add_argument("--dataset", default="ie_tower")
    ap.add_argument("--out-name", default="eval_confidence_ceiling")
    args = ap.parse_args(argv)
    protocols = ("given", "cross-clip") if args.dataset == "ie_tower" else ("given",)
    started, load0 = dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"), os.getloadavg()
    out = {"bundle": args.bundle, "dataset": args.dataset, "started": started, "load_start": [round(v, 2) for v in load0],
           "protocols": {}}
    with Index.open(args.bundle, threads=1) as index:
        for protocol in protocols:
            ds = load_dataset(args.dataset, data_root(), protocol=protocol)
            rows = collect(index, ds)
            right = [r for _, r, _ in rows]
            out["protocols"][protocol] = {
                "queries": len(rows), "answer_right": round(100 * float(np.mean(right)), 1),
                "with_features": sum(f is not None for f, _, _ in rows),
                "bundle": coverage([c for _, _, c in rows], right), "fitted_on_queries": fitted_on_queries(rows)}
            print(protocol, json.dumps(out["protocols"][protocol]), flush=True)
    out["finished"] = dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds")
    out["load_end"] = [round(v, 2) for v in os.getloadavg()]
    res = HERE / "results"
    (res / f"{args.out_name}.json").write_text(json.dumps(out, indent=1) + "\n")
    lines = [f"# Answer confidence: the bundle's fit against a fit on the queries themselves (benchmarks/eval_confidence_ceiling.py)", "",
             f"Measured {out['started']} .. {out['finished']} on {os.cpu_count()} cores; load average {out['load_start']} at the "
             f"start, {out['load_end']} at the end (accuracy only). Command: `python benchmarks/eval_confidence_ceiling.py "
             f"{args.bundle} --dataset {args.dataset}`.", "",
             "| protocol | queries | answer right | confidence | coverage at 90 % precision | coverage at 95 % precision | ECE |",
             "|---|---|---|---|---|---|---|"]
    for protocol, p in out["protocols"].items():
        b, f = p["bundle"], p["fitted_on_queries"]
        lines.append(f"| {protocol} | {p['queries']} | {p['answer_right']} | the bundle's fit | {b['0.9']} | {b['0.95']} | {b['ece']} |")
        lines.append(f"| {protocol} | {p['queries']} | {p['answer_right']} | fitted on these queries ({SPLITS} half splits) | "
                     f"{f['0.9'][0]} ± {f['0.9'][1]} | {f['0.95'][0]} ± {f['0.95'][1]} | - |")
    lines += ["", "Queries whose answer was fused (the others have no features and count as unanswered in both rows): "
              + ", ".join(f"{k} {v['with_features']} of {v['queries']}" for k, v in out["protocols"].items()) + "."]
    (res / f"{args.out_name}.md").write_text("\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
