"""Verified answers on ie_tower (given, cross-clip) and ukbench: R@1, place accuracy, UKBench score, precision
against coverage, reliability, and the milliseconds verification adds.  Everything goes through the SDK's
shipped query path: ``Index.describe`` once per query, then ``Index.search`` per configuration, the
configurations interleaved query by query (so machine load hits them alike).

    .venv/bin/python benchmarks/bench_verify.py --flat FLAT.vfb --forest FOREST.vfb --ukbench UK.vfb [--limit N]

Bundles: built by the builder from the datasets' gallery CSVs (``vforest eval --write-build-csv``), format >= 1.1
(geometric records + fitted fusion/confidence).  Writes ``benchmarks/results/verify.md``, ``verify_rows.json``
and the plots ``verify_reliability.png`` / ``verify_precision_coverage.png``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"


def _rows_for(index, dataset):
    """Bundle index of every gallery item, and per query the bundle indices to exclude."""
    recs = index.images
    to_gallery = dataset.map_bundle_sources([r.source for r in recs])
    bundle_of = {int(g): i for i, g in enumerate(to_gallery) if g >= 0}
    excl = [[bundle_of[j] for j in dataset.excluded(q) if j in bundle_of] for q in dataset.queries]
    return to_gallery, excl


def run_dataset(name, datasets, indexes, configs, limit=None, progress=True):
    """datasets: {protocol: Dataset} sharing query images; indexes: {bundle name: Index};
    configs: {config name: (bundle name, search kwargs)}.  Returns per (protocol, config) lists."""
    from vforest.builder.evaluation import precision_coverage, score_rankings

    protos = list(datasets)
    base = datasets[protos[0]]
    maps = {(p, b): _rows_for(ix, datasets[p]) for p in protos for b, ix in indexes.items()}
    key_of = {p: {q.key or q.path: qi for qi, q in enumerate(datasets[p].queries)} for p in protos}
    out = {(p, c): {"rank": {}, "place": {}, "conf": {}, "ms_search": {}, "ms_verify": {}, "verified": {}} for p in protos for c in configs}
    first = next(iter(indexes.values()))
    qlist = base.queries if limit is None else base.queries[:: max(1, len(base.queries) // limit)][:limit]
    t0 = time.time()
    for n, q in enumerate(qlist):
        feats = first.describe(q.path)
        for p in protos:
            qi = key_of[p].get(q.key or q.path)
            if qi is None:
                continue
            for c, (b, kw) in configs.items():
                to_gallery, excl = maps[(p, b)]
                res = indexes[b].search(feats, exclude=excl[qi] or None, **kw)
                o = out[(p, c)]
                o["rank"][qi] = [int(to_gallery[h.image_index]) for h in res.hits]
                o["place"][qi] = res.place
                o["conf"][qi] = res.confidence if res.place is not None else None
                t = res.timings_ms
                o["ms_search"][qi] = sum(v for s, v in t.items() if s not in ("decode_resize", "cnn", "local_features", "sift", "total"))
                o["ms_verify"][qi] = float(t.get("verify", 0.0))
                o["verified"][qi] = res.verified
        if progress and (n + 1) % 50 == 0:
            print(f"[{name}] {n + 1}/{len(qlist)} queries, {time.time() - t0:.0f}s", flush=True)
    summary = {}
    for (p, c), o in out.items():
        ds = datasets[p]
        qis = sorted(o["rank"])
        sub = type(ds)(**{**ds.__dict__, "queries": [ds.queries[i] for i in qis]})
        sc = score_rankings(sub, [o["rank"][i] for i in qis], top_k=10, place_predictions=[o["place"][i] for i in qis])
        right = [o["place"][i] == ds.queries[i].place for i in qis]
        pc = precision_coverage([o["conf"][i] for i in qis], right)
        summary[(p, c)] = {
            "n_queries": len(qis),
            "recall@1": sc["recall@1"], "recall@5": sc.get("recall@5"), "place_accuracy": sc["place_vote_accuracy"],
            "ukbench_score": sc.get("ukbench_score"),
            "coverage_at_precision": pc.get("coverage_at_precision"), "ece": pc.get("ece"),
            "curve": pc.get("curve"), "reliability": pc.get("reliability"),
            "search_ms_p50": float(np.median([o["ms_search"][i] for i in qis])),
            "verify_ms_p50": float(np.median([o["ms_verify"][i] for i in qis])),
            "verified_fraction": float(np.mean([bool(o["verified"][i]) for i in qis])),
        }
    return summary


def plots(summary, out_dir: Path, stamp: str):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = [k for k in summary if summary[k].get("curve") and "verify" in k[1]]
    fig, axes = plt.subplots(1, 2, figsize=(12, 5))
    for k in keys:
        s = summary[k]
        rel = s["reliability"]
        axes[0].plot([r["confidence"] for r in rel], [r["accuracy"] for r in rel], "o-", label=f"{k[0]} {k[1]} (ECE {s['ece']:.3f})")
        axes[1].plot([c["coverage"] for c in s["curve"]], [c["precision"] for c in s["curve"]], "-", label=f"{k[0]} {k[1]}")
    axes[0].plot([0, 1], [0, 1], "k--", lw=0.8)
    axes[0].set(xlabel="confidence (bin mean)", ylabel="accuracy of the answers in the bin", title="reliability", xlim=(0, 1), ylim=(0, 1))
    axes[1].axhline(0.95, color="grey", lw=0.8, ls=":")
    axes[1].set(xlabel="coverage (answered / all)", ylabel="precision (right / answered)", title="precision against coverage",
                xlim=(0, 1), ylim=(0, 1.02))
    for a in axes:
        a.legend(fontsize=7)
        a.grid(alpha=0.3)
    fig.suptitle(f"vforest verified answers, {stamp}", fontsize=9)
    fig.tight_layout()
    fig.savefig(out_dir / "verify_calibration.png", dpi=110)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--flat", required=True, help="ie_tower flat-BoW bundle (k = 1), format >= 1.1")
    ap.add_argument("--forest", default=None, help="ie_tower forest bundle")
    ap.add_argument("--ukbench", default=None, help="ukbench_subset bundle")
    ap.add_argument("--limit", type=int, default=None, help="at most N ie_tower queries (evenly spread)")
    ap.add_argument("--top-n", default="", help="extra verification depths to compare on flat, e.g. 5,20")
    ap.add_argument("--out", default=str(RESULTS))
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args(argv)
    from vforest.builder.datasets import load_dataset
    from vforest.sdk import Index

    load0 = os.getloadavg()
    started = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    summary = {}
    ie = {p: load_dataset("ie_tower", protocol=p) for p in ("given", "cross-clip")}
    indexes = {"flat": Index.open(args.flat, threads=args.threads)}
    configs = {"flat, no verification": ("flat", dict(top_k=10, verify=0)), "flat, verify": ("flat", dict(top_k=10))}
    for n in [int(x) for x in args.top_n.split(",") if x]:
        configs[f"flat, verify top {n}"] = ("flat", dict(top_k=10, verify=n))
    if args.forest:
        indexes["forest"] = Index.open(args.forest, threads=args.threads)
        configs["forest, no verification"] = ("forest", dict(top_k=10, verify=0))
        configs["forest, verify"] = ("forest", dict(top_k=10))
    info = {b: {"path": str(ix.bundle.path), "n_images": ix.n_images, "n_clusters": ix.n_clusters,
                "verification": json.loads(ix.bundle.verification.report_json) if ix.bundle.verification else None}
            for b, ix in indexes.items()}
    summary.update(run_dataset("ie_tower", ie, indexes, configs, args.limit))
    if args.ukbench:
        uk = {"given": load_dataset("ukbench_subset")}
        uix = {"uk": Index.open(args.ukbench, threads=args.threads)}
        info["uk"] = {"path": args.ukbench, "n_images": uix["uk"].n_images, "n_clusters": uix["uk"].n_clusters,
                      "verification": json.loads(uix["uk"].bundle.verification.report_json) if uix["uk"].bundle.verification else None}
        s = run_dataset("ukbench", uk, uix, {"ukbench, no verification": ("uk", dict(top_k=10, verify=0)),
                                              "ukbench, verify": ("uk", dict(top_k=10))})
        summary.update({("ukbench", c): v for (p, c), v in s.items()})
    load1 = os.getloadavg()
    out_dir = Path(args.out)
    rows = [{"dataset": k[0], "config": k[1], **v} for k, v in summary.items()]
    meta = {"measured": started, "loadavg_start": load0, "loadavg_end": load1, "cpus": os.cpu_count(),
            "platform": platform.platform(), "bundles": info}
    (out_dir / "verify_rows.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=1, default=float))
    plots(summary, out_dir, f"{started}, load {load0[0]:.1f}-{load1[0]:.1f}")
    lines = [f"# Verified answers (bench_verify.py, {started})", "",
             f"Load average {load0[0]:.1f} at start, {load1[0]:.1f} at end, {os.cpu_count()} cores, shared with other jobs: "
             "read the milliseconds as this run's only (configurations interleaved query by query).", "",
             "| dataset | configuration | queries | R@1 | place acc. | UKBench | coverage @ 95 % prec. | ECE | verified | search p50 ms | verify p50 ms |",
             "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        cap = (r.get("coverage_at_precision") or {}).get("0.95")
        lines.append(f"| {r['dataset']} | {r['config']} | {r['n_queries']} | {100 * r['recall@1']:.1f} | {100 * r['place_accuracy']:.1f} | "
                     f"{r['ukbench_score'] if r['ukbench_score'] is not None else '-'} | {'-' if cap is None else f'{100 * cap:.1f} %'} | "
                     f"{r['ece']:.3f} | {100 * r['verified_fraction']:.0f} % | {r['search_ms_p50']:.2f} | {r['verify_ms_p50']:.2f} |")
    lines += ["", "Bundles and their build-time fits:", "", "```", json.dumps(info, indent=1), "```", "",
              "Plots: [verify_calibration.png](verify_calibration.png) (reliability diagram and precision against coverage, "
              "configurations with verification)."]
    (out_dir / "verify.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines[:len(rows) + 6]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
