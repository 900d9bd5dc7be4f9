"""Query latency, search-stage speed-up over flat BoW, memory and Recall@1 on ie_tower.

    python benchmarks/bench_query.py --bundle forest.vfb --flat-bundle flat.vfb
    python benchmarks/bench_query.py --model effnet-int8.onnx [--clusters-k auto] [--gallery-stride 1]

* Queries: ie_tower ``split == "query"`` (504 frames); a query is correct at rank 1 when
  the top hit shares its place (label, area).
* The forest bundle (k clusters) and the flat-BoW bundle (k = 1, the same branching and
  depth, i.e. the same words per tree) are taken from ``--bundle`` / ``--flat-bundle``, or
  built from the ie_tower gallery with the builder (in a child process, so the query
  process holds only the SDK) into ``--workdir``.
* Per query, on ``--threads`` onnxruntime threads: per-stage and end-to-end latency
  (p50/p95), the search stage = routing + descent + scoring + merge; the forest is
  queried with ``--visit`` clusters (l-nearest), the flat bundle with ``--clusters 1``.
* Resident memory (VmRSS) right after ``Index.open`` and after the queries (the forest is
  measured first, in a fresh process state).
* Targets reported against: end-to-end p95 <= 120 ms (int8 CNN at 224 px, SIFT at 640 px,
  2 threads); search stage >= 3x faster than flat BoW at equal or better Recall@1;
  memory after 500 queries < 200 MB.

Writes ``benchmarks/results/query.json`` (``--out``).  Needs ../shared/datasets/ie_tower.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_DATA = Path(os.environ.get("VFOREST_DATA", ROOT.parent / "shared" / "datasets")) / "ie_tower"
STAGES = ("decode_resize", "cnn", "local_features", "routing", "descent", "scoring", "merge", "total")
TARGETS = {"e2e_p95_ms": 120.0, "search_speedup_vs_flat": 3.0, "rss_after_500_mb": 200.0}


def rss_mb() -> float:
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def read_ie_tower(data: Path):
    csv_path = data / "data" / "metadata" / "dataset.csv"
    if not csv_path.is_file():
        sys.exit(f"ie_tower not found at {data} (expected {csv_path}); set --data or VFOREST_DATA")
    gallery, queries = [], []
    with open(csv_path, newline="") as fh:
        for r in csv.DictReader(fh):
            item = (r["image_path"].strip(), f"{r['label'].strip()}/{r['area'].strip()}")
            (queries if r["split"].strip() == "query" else gallery).append(item)
    return data / "data", gallery, queries


def build(workdir: Path, data: Path, model: Path, *, k, branching: int, depth: int, stride: int, workers: int,
          name: str) -> Path:
    """Build a bundle from the ie_tower gallery in a child process (the builder needs torch-free deps only
    for building, but keeps it out of this process's memory)."""
    workdir.mkdir(parents=True, exist_ok=True)
    out = workdir / f"{name}.vfb"
    if out.exists():
        print(f"[bench] reusing {out}", flush=True)
        return out
    image_root, gallery, _ = read_ie_tower(data)
    meta = workdir / f"gallery_stride{stride}.csv"
    with open(meta, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["image", "place"])
        for src, place in gallery[::stride]:
            w.writerow([src, place])
    cmd = [sys.executable, "-m", "vforest.sdk.cli", "build", str(image_root), "--metadata", str(meta), "--model",
           str(model), "-o", str(out), "--clusters", str(k), "--branching", str(branching), "--depth", str(depth),
           "--workers", str(workers), "--zstd-level", "3", "--report", str(workdir / f"{name}.report.json")]
    print("[bench] " + " ".join(cmd), flush=True)
    t0 = time.time()
    subprocess.run(cmd, check=True)
    print(f"[bench] built {out} in {time.time() - t0:.0f} s", flush=True)
    return out


def pct(values, q) -> float:
    return float(np.percentile(np.asarray(values, np.float64), q)) if len(values) else float("nan")


def run_queries(bundle: Path, queries, image_root: Path, *, threads: int, visit: int, warmup: int, label: str,
                model_path=None, cache_mb: int = 64):
    from vforest.sdk import Index

    rss0 = rss_mb()
    t0 = time.perf_counter()
    index = Index.open(bundle, threads=threads, model_path=model_path, cache_bytes=int(cache_mb) << 20)
    open_ms = (time.perf_counter() - t0) * 1000.0
    rss_open = rss_mb()
    visit = min(visit, index.n_clusters)
    for src, _ in queries[:warmup]:
        index.query(str(image_root / src), top_k=5, visit=visit)
    per_stage = {s: [] for s in STAGES}
    search, correct, global_only, n = [], 0, 0, 0
    t_start = time.time()
    for i, (src, place) in enumerate(queries):
        r = index.query(str(image_root / src), top_k=5, visit=visit)
        for s in STAGES:
            per_stage[s].append(r.timings[s])
        search.append(r.timings.search)
        correct += bool(r.hits) and r.hits[0].place == place
        global_only += r.used_global_only
        n += 1
        if (i + 1) % 100 == 0:
            print(f"[bench:{label}] {i + 1}/{len(queries)} R@1 {correct / n:.3f} p50 total "
                  f"{pct(per_stage['total'], 50):.1f} ms ({time.time() - t_start:.0f} s)", flush=True)
    rss_after = rss_mb()
    info = {
        "bundle": str(bundle),
        "bundle_mb": round(bundle.stat().st_size / 2**20, 2),
        "n_images": index.n_images,
        "k": index.n_clusters,
        "clusters_visited": visit,
        "words_per_tree": [index.bundle.cluster_info(c).n_words for c in range(index.n_clusters)][:50],
        "open_ms": round(open_ms, 2),
        "n_queries": n,
        "recall_at_1": correct / max(n, 1),
        "global_only_queries": global_only,
        "latency_ms": {s: {"p50": round(pct(v, 50), 3), "p95": round(pct(v, 95), 3), "mean": round(float(np.mean(v)), 3)}
                       for s, v in per_stage.items()},
        "search_ms": {"p50": round(pct(search, 50), 3), "p95": round(pct(search, 95), 3),
                      "mean": round(float(np.mean(search)), 3)},
        "rss_mb": {"before_open": round(rss0, 1), "after_open": round(rss_open, 1),
                   f"after_{n + warmup}_queries": round(rss_after, 1)},
        "cost_model": index.cost_model(),
        "cluster_cache": index.cache_stats(),
    }
    index.close()
    return info


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bundle", type=Path, help="prebuilt forest bundle (k > 1)")
    ap.add_argument("--flat-bundle", type=Path, help="prebuilt flat-BoW bundle (k = 1, same words per tree)")
    ap.add_argument("--model", type=Path, help="ONNX model (int8, 224 px) to build bundles with / for bundles without one")
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA, help="ie_tower folder")
    ap.add_argument("--workdir", type=Path, default=Path("/tmp/vforest_bench"))
    ap.add_argument("--clusters-k", default="auto", help="k of the forest build (default auto)")
    ap.add_argument("--branching", type=int, default=10)
    ap.add_argument("--depth", type=int, default=4)
    ap.add_argument("--gallery-stride", type=int, default=1, help="build from every S-th gallery image (quick runs)")
    ap.add_argument("--workers", type=int, default=2, help="build processes")
    ap.add_argument("--visit", default="2", help="clusters visited per forest query (l); a comma list runs each, "
                                                 "the first is the headline")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--cache-mb", type=int, default=64, help="Index cache of decoded clusters (the SDK default is 64)")
    ap.add_argument("--queries", type=int, default=504, help="at most this many queries (default all 504)")
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--skip-flat", action="store_true", help="only the forest")
    ap.add_argument("--note", default="", help="free text stored in the JSON (e.g. how prebuilt bundles were made)")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "query.json")
    args = ap.parse_args(argv)

    image_root, gallery, queries = read_ie_tower(args.data)
    queries = queries[: args.queries]
    forest = args.bundle
    flat = args.flat_bundle
    if forest is None or (flat is None and not args.skip_flat):
        if args.model is None:
            ap.error("give --bundle and --flat-bundle, or --model to build them")
    if forest is None:
        forest = build(args.workdir, args.data, args.model, k=args.clusters_k, branching=args.branching,
                       depth=args.depth, stride=args.gallery_stride, workers=args.workers,
                       name=f"forest_k{args.clusters_k}_B{args.branching}L{args.depth}_s{args.gallery_stride}")
    if flat is None and not args.skip_flat:
        flat = build(args.workdir, args.data, args.model, k=1, branching=args.branching, depth=args.depth,
                     stride=args.gallery_stride, workers=args.workers,
                     name=f"flat_B{args.branching}L{args.depth}_s{args.gallery_stride}")

    result = {
        "benchmark": "bench_query",
        "dataset": "ie_tower",
        "n_queries": len(queries),
        "gallery_stride": args.gallery_stride if args.bundle is None else None,
        "threads": args.threads,
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version(),
                    "loadavg_start": os.getloadavg()},
        "targets": TARGETS,
        "note": args.note,
        "cache_mb": args.cache_mb,
    }
    visits = [int(v) for v in str(args.visit).split(",") if v.strip()]
    for l in visits:
        result[f"forest_l{l}"] = run_queries(forest, queries, image_root, threads=args.threads, visit=l,
                                             warmup=args.warmup, label=f"forest l={l}",
                                             model_path=args.model if args.bundle else None, cache_mb=args.cache_mb)
    result["forest"] = result[f"forest_l{visits[0]}"]
    if flat is not None:
        result["flat"] = run_queries(flat, queries, image_root, threads=args.threads, visit=1, warmup=args.warmup,
                                     label="flat", model_path=args.model if args.flat_bundle else None,
                                     cache_mb=args.cache_mb)
    f = result["forest"]
    summary = {
        "e2e_p95_ms": f["latency_ms"]["total"]["p95"],
        "e2e_p95_meets_target": f["latency_ms"]["total"]["p95"] <= TARGETS["e2e_p95_ms"],
        "rss_after_queries_mb": list(f["rss_mb"].values())[-1],
        "rss_meets_target": list(f["rss_mb"].values())[-1] < TARGETS["rss_after_500_mb"],
        "forest_recall_at_1": f["recall_at_1"],
    }
    if "flat" in result:
        fl = result["flat"]
        summary["flat_recall_at_1"] = fl["recall_at_1"]
        summary["search_speedup_p50"] = fl["search_ms"]["p50"] / max(f["search_ms"]["p50"], 1e-9)
        summary["search_speedup_mean"] = fl["search_ms"]["mean"] / max(f["search_ms"]["mean"], 1e-9)
        summary["speedup_meets_target"] = (summary["search_speedup_p50"] >= TARGETS["search_speedup_vs_flat"]
                                           and f["recall_at_1"] >= fl["recall_at_1"])
        summary["per_l"] = {
            f"l={l}": {"recall_at_1": result[f"forest_l{l}"]["recall_at_1"],
                       "search_p50_ms": result[f"forest_l{l}"]["search_ms"]["p50"],
                       "search_speedup_p50": fl["search_ms"]["p50"] / max(result[f"forest_l{l}"]["search_ms"]["p50"], 1e-9),
                       "e2e_p95_ms": result[f"forest_l{l}"]["latency_ms"]["total"]["p95"]}
            for l in visits
        }
    result["summary"] = summary
    result["machine"]["loadavg_end"] = os.getloadavg()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(summary, indent=2))
    print(f"[bench] wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
