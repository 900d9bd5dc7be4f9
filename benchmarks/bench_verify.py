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


def plots(summary, out_dir: Path, stamp: str):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = [k for k in summary if summary[k].get("curve") and "no verification" not in k[1]]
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


def _row(dataset: str, config: str, r: dict) -> dict:
    pc = r.get("precision_coverage") or {}
    lat = r.get("latency_ms", {})
    return {
        "dataset": dataset, "config": config, "n_queries": r["n_queries"], "recall@1": r["recall@1"],
        "recall@5": r.get("recall@5"), "place_accuracy": r.get("place_vote_accuracy"), "ukbench_score": r.get("ukbench_score"),
        "coverage_at_precision": pc.get("coverage_at_precision"), "threshold_at_precision": pc.get("threshold_at_precision"),
        "ece": pc.get("ece"), "curve": pc.get("curve"), "reliability": pc.get("reliability"),
        "verified_fraction": r.get("verified_fraction"),
        "search_ms_p50": lat.get("search", {}).get("p50"), "verify_ms_p50": lat.get("verify", {}).get("p50"),
        "verify_ms_p95": lat.get("verify", {}).get("p95"), "total_ms_p50": lat.get("total", {}).get("p50"),
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--flat", default=None, help="ie_tower flat-BoW bundle (k = 1), format >= 1.1")
    ap.add_argument("--forest", default=None, help="ie_tower forest bundle (visited at the SDK's default)")
    ap.add_argument("--ukbench", default=None, help="ukbench_subset bundle")
    ap.add_argument("--limit", type=int, default=None, help="at most N ie_tower queries (evenly spread)")
    ap.add_argument("--top-n", default="", help="extra verification depths to compare on flat, e.g. 5,20")
    ap.add_argument("--out", default=str(RESULTS))
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args(argv)
    from vforest.builder.datasets import load_dataset
    from vforest.builder.evaluation import evaluate_searches
    from vforest.format import open_bundle

    load0 = os.getloadavg()
    started = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    runs = []
    if args.flat:
        runs = [("flat, no verification", args.flat, dict(verify=0)), ("flat, verify (bundle default N)", args.flat, {})]
        runs += [(f"flat, verify top {n}", args.flat, dict(verify=n)) for n in (int(x) for x in args.top_n.split(",") if x)]
    if args.forest:
        runs += [("forest, no verification", args.forest, dict(verify=0)), ("forest, verify (bundle default N)", args.forest, {})]
    rows, cache = [], {}
    for proto in ("given", "cross-clip") if runs else ():
        ds = load_dataset("ie_tower", protocol=proto).limit(args.limit)
        res = evaluate_searches(ds, [(b, kw) for _, b, kw in runs], top_k=10, threads=args.threads, describe_cache=cache,
                                progress=True)
        rows += [_row(f"ie_tower {proto}", name, r) for (name, _, _), r in zip(runs, res)]
        print(f"[bench_verify] ie_tower {proto} done, load {os.getloadavg()[0]:.1f}", flush=True)
    if args.ukbench:
        ds = load_dataset("ukbench_subset")
        uk_runs = [("no verification", dict(verify=0)), ("verify (bundle default N)", {})]
        res = evaluate_searches(ds, [(args.ukbench, kw) for _, kw in uk_runs], top_k=10, threads=args.threads)
        rows += [_row("ukbench_subset", name, r) for (name, _), r in zip(uk_runs, res)]
    load1 = os.getloadavg()
    info = {}
    for name, path in (("flat", args.flat), ("forest", args.forest), ("ukbench", args.ukbench)):
        if path:
            with open_bundle(path) as b:
                vm = b.verification
                info[name] = {"path": path, "n_images": b.n_images, "n_clusters": b.n_clusters,
                              "geometry_bytes_per_image": round(sum(s.length for s in b.sections if s.name.startswith("geometry/")) / b.n_images, 1),
                              "bundle_bytes_per_image": round(os.path.getsize(path) / b.n_images, 1),
                              "verification_fit": json.loads(vm.report_json) if vm is not None else None}
    out_dir = Path(args.out)
    meta = {"measured": started, "loadavg_start": load0, "loadavg_end": load1, "cpus": os.cpu_count(),
            "platform": platform.platform(), "bundles": info, "limit": args.limit}
    (out_dir / "verify_rows.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=1, default=float))
    plots({(r["dataset"], r["config"]): r for r in rows}, out_dir, f"{started}, load {load0[0]:.1f}-{load1[0]:.1f}")
    fmt = lambda v, k=100, d=1: "-" if v is None else f"{k * v:.{d}f}"  # noqa: E731
    lines = [f"# Verified answers (benchmarks/bench_verify.py, {started})", "",
             f"Load average {load0[0]:.1f} at start, {load1[0]:.1f} at end on {os.cpu_count()} cores shared with other jobs: "
             "milliseconds are this run's only, the configurations interleaved query by query (describe once, every "
             "configuration searches the same features, in rotated order).  Accuracy is exact.", "",
             "| dataset | configuration | queries | R@1 | place acc. | UKBench | coverage at >= 95 % precision | ECE | verified | search p50 ms | verify p50 / p95 ms |",
             "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        cap = (r.get("coverage_at_precision") or {}).get("0.95")
        lines.append(f"| {r['dataset']} | {r['config']} | {r['n_queries']} | {fmt(r['recall@1'])} | {fmt(r['place_accuracy'])} | "
                     f"{fmt(r['ukbench_score'], 1, 2)} | {fmt(cap)} % | {fmt(r['ece'], 1, 3)} | {fmt(r['verified_fraction'], 100, 0)} % | "
                     f"{fmt(r['search_ms_p50'], 1, 2)} | {fmt(r['verify_ms_p50'], 1, 2)} / {fmt(r['verify_ms_p95'], 1, 2)} |")
    lines += ["", "R@1: top hit shows the query's place; place acc.: the SDK's answer (fused vote when the bundle has a fitted "
              "model); coverage: share of queries answered when answering only at confidence >= the lowest threshold that "
              "keeps precision >= 95 %; ECE: expected calibration error of the confidence over 10 bins.", "",
              "Bundles and their build-time fits:", "", "```json", json.dumps(info, indent=1), "```", "",
              "Plots: [verify_calibration.png](verify_calibration.png): reliability diagram and precision against coverage "
              "for the configurations with verification."]
    (out_dir / "verify.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines[:len(rows) + 6]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
