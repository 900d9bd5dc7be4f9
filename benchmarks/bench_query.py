"""End-to-end query latency per stage and Recall@1 on ie_tower, every local-feature kind in one run.

    nice -n 10 python benchmarks/bench_query.py --model effnet-int8.onnx [--features rootsift,orb]
    python benchmarks/bench_query.py --bundle orb=forest.vfb --bundle orb:flat=flat.vfb ...
    python benchmarks/bench_query.py --features rootsift --bundle rootsift=k25.vfb --bundle rootsift:flat=k1.vfb \
        --bundle rootsift:k21=k21.vfb    (a name other than KIND[:flat] adds a configuration)
    ... --bundle orb:route-only=forest.vfb --query-option orb:route-only:stop_confidence=1.0
        (keyword arguments of Index.query for one configuration)
    ... --bundle orb:b60=orb.vfb --bundle rootsift:b60=rootsift.vfb --query-option orb:b60:budget_ms=60 \
        --query-option rootsift:b60:budget_ms=60    (equal latency budget: results/query_budget.md)

* Queries: ie_tower ``split == "query"`` (504 frames); a query is correct at rank 1 when the top
  hit shares its place (label, area).
* Configurations: for each feature kind (``--features``), the forest bundle (k = ``--clusters-k``,
  queried with the SDK's default visiting) and the flat-BoW bundle (k = 1, same branching and depth:
  the baseline).  Bundles come from ``--bundle KIND[:flat]=PATH`` or are built from the ie_tower
  gallery with ``vforest build --features KIND`` (a child process; forest and flat of one kind share
  a feature cache) into ``--workdir``.
* Interleaved: every query image goes through every configuration in turn (the order rotates from
  one query to the next), so the machine's drift hits all configurations alike.
* Per configuration: every stage's p50/p95 (as ``QueryResult.timings`` names them), the search
  stage, end to end, and R@1.  Targets (issue 14): ORB end to end p95 <= 60 ms with R@1 >= the
  RootSIFT forest's in the same run.  A configuration with ``budget_ms`` also reports the share of answers
  that came late, the share whose search the deadline cut short, and R@1 counting a late answer as
  wrong ("in time"); the summary names the most accurate in time at each budget.

Writes ``benchmarks/results/query_features.json`` (``--out``) and a Markdown table next to it, with
the date and the load average.  Needs ../shared/datasets/ie_tower (or VFOREST_DATA).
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
KINDS = ("rootsift", "orb")
TARGETS = {"orb_e2e_p95_ms": 60.0, "orb_recall_at_1_vs_rootsift": ">="}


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


def build(workdir: Path, data: Path, model: Path, *, kind: str, k, branching: int, depth: int, workers: int,
          name: str) -> Path:
    """Build a bundle from the ie_tower gallery in a child process (the query process holds only the SDK)."""
    workdir.mkdir(parents=True, exist_ok=True)
    out = workdir / f"{name}.vfb"
    if out.exists():
        print(f"[bench] reusing {out}", flush=True)
        return out
    image_root, gallery, _ = read_ie_tower(data)
    meta = workdir / "gallery.csv"
    with open(meta, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["image", "place"])
        for src, place in gallery:
            w.writerow([src, place])
    cmd = [sys.executable, "-m", "vforest.sdk.cli", "build", str(image_root), "--metadata", str(meta), "--model",
           str(model), "-o", str(out), "--features", kind, "--clusters", str(k), "--branching", str(branching),
           "--depth", str(depth), "--workers", str(workers), "--zstd-level", "3", "--quiet",
           "--feature-cache", str(workdir / f"features_{kind}"), "--report", str(workdir / f"{name}.report.json")]
    print("[bench] " + " ".join(cmd), flush=True)
    t0 = time.time()
    subprocess.run(cmd, check=True)
    print(f"[bench] built {out} in {time.time() - t0:.0f} s", flush=True)
    return out


def parse_query_options(specs, ap) -> dict:
    """``NAME:KEY=VALUE`` items -> {NAME: {KEY: VALUE}}; NAME may itself contain ':'."""
    out: dict = {}
    for spec in specs:
        head, eq, value = spec.partition("=")
        name, colon, key = head.rpartition(":")
        if not (eq and colon and name and key):
            ap.error(f"--query-option {spec!r}: expected NAME:KEY=VALUE")
        try:
            parsed = json.loads(value)
        except ValueError:
            parsed = value
        out.setdefault(name, {})[key] = parsed
    return out


def pct(values, q) -> float:
    return float(np.percentile(np.asarray(values, np.float64), q)) if len(values) else float("nan")


def _timings(r) -> dict:
    t = r.timings
    keys = t.keys() if hasattr(t, "keys") else [k for k in vars(t) if not k.startswith("_")]
    out = {k: float(t[k]) for k in keys}
    if "search" not in out and hasattr(t, "search"):
        out["search"] = float(t.search)
    return out


def run_interleaved(configs: dict, queries, image_root: Path, *, threads: int, warmup: int, model_path=None,
                    checkpoint=None, cache_bytes: int | None = None, query_options: dict | None = None) -> dict:
    """Every query through every configuration (rotating order); per configuration: stages, R@1.

    ``checkpoint(rows)`` is called every 10 queries with the rows so far (a run cut short keeps them)."""
    from vforest.sdk import Index

    names = list(configs)
    opts = query_options or {}
    indexes = {}
    for n in names:
        t0 = time.perf_counter()
        indexes[n] = Index.open(configs[n], threads=threads, model_path=model_path,
                                **({} if cache_bytes is None else {"cache_bytes": cache_bytes}))
        print(f"[bench] opened {n}: {configs[n]} in {(time.perf_counter() - t0) * 1000:.0f} ms, "
              f"k={indexes[n].n_clusters}, {indexes[n].bundle.local_config.kind}", flush=True)
    for src, _ in queries[:warmup]:
        for n in names:
            indexes[n].query(str(image_root / src), top_k=5, **opts.get(n, {}))
    stages = {n: {} for n in names}
    correct = {n: 0 for n in names}
    visited = {n: [] for n in names}
    budget = {n: {"late": 0, "cut": 0, "right_in_time": 0} for n in names}  # counted for budgeted configurations
    t_start = time.time()
    for i, (src, place) in enumerate(queries):
        for j in range(len(names)):
            n = names[(i + j) % len(names)]
            r = indexes[n].query(str(image_root / src), top_k=5, **opts.get(n, {}))
            for k, v in _timings(r).items():
                stages[n].setdefault(k, []).append(v)
            right = bool(r.hits) and r.hits[0].place == place
            correct[n] += right
            visited[n].append(len(r.clusters_visited))
            limit = opts.get(n, {}).get("budget_ms")
            if limit is not None:
                late = r.timings["total"] > float(limit)
                budget[n]["late"] += late
                budget[n]["cut"] += bool(r.budget_exhausted)
                budget[n]["right_in_time"] += right and not late
        if checkpoint is not None and (i + 1) % 10 == 0:
            checkpoint(_rows(names, indexes, configs, stages, correct, visited, i + 1, budget, opts))
        if (i + 1) % 50 == 0:
            print(f"[bench] {i + 1}/{len(queries)} ({time.time() - t_start:.0f} s, load {os.getloadavg()[0]:.1f}) " + "  ".join(
                f"{n}: R@1 {correct[n] / (i + 1):.3f} p50 {pct(stages[n]['total'], 50):.0f} ms" for n in names), flush=True)
    out = _rows(names, indexes, configs, stages, correct, visited, len(queries), budget, opts)
    for ix in indexes.values():
        ix.close()
    return out


def _rows(names, indexes, configs, stages, correct, visited, n_done: int, budget=None, opts=None) -> dict:
    out = {}
    for n in names:
        limit = (opts or {}).get(n, {}).get("budget_ms")
        ix = indexes[n]
        out[n] = {
            "bundle": str(configs[n]),
            "bundle_mb": round(Path(configs[n]).stat().st_size / 2**20, 2),
            "local_config": vars(ix.bundle.local_config),
            "n_images": ix.n_images,
            "k": ix.n_clusters,
            "words_per_tree_median": float(np.median([ix.bundle.cluster_info(c).n_words for c in range(ix.n_clusters)])),
            "clusters_visited_mean": round(float(np.mean(visited[n])), 3),
            "n_queries": n_done,
            "recall_at_1": round(correct[n] / max(n_done, 1), 4),
            "latency_ms": {k: {"p50": round(pct(v, 50), 3), "p95": round(pct(v, 95), 3)} for k, v in stages[n].items()},
        }
        if limit is not None:
            b = budget[n]
            out[n]["budget"] = {  # "late": the answer came after budget_ms; "cut": the deadline shortened the search
                "budget_ms": float(limit), "late_share": round(b["late"] / max(n_done, 1), 4),
                "search_cut_share": round(b["cut"] / max(n_done, 1), 4),
                "recall_at_1_in_time": round(b["right_in_time"] / max(n_done, 1), 4)}
    return out


def markdown(result: dict) -> str:
    rows = result["configs"]
    stage_names = []
    for r in rows.values():
        for k in r["latency_ms"]:
            if k not in stage_names:
                stage_names.append(k)
    m = result["machine"]
    lines = [f"# End-to-end query latency per feature kind (ie_tower given split, {result['n_queries']} queries)", "",
             f"Measured {result['started']} .. {result['finished']}; load average {m['loadavg_start'][0]:.1f} at the start, "
             f"{m['loadavg_end'][0]:.1f} at the end, on {m['cpus']} cores shared with other jobs; {result['threads']} threads. "
             "All configurations interleaved query by query. p50 / p95 in ms.", "",
             "| configuration | R@1 | " + " | ".join(stage_names) + " |",
             "| --- | --- | " + " | ".join("---" for _ in stage_names) + " |"]
    for n, r in rows.items():
        cells = [f"{r['latency_ms'][s]['p50']:.1f} / {r['latency_ms'][s]['p95']:.1f}" if s in r["latency_ms"] else "-" for s in stage_names]
        lines.append(f"| {n} | {r['recall_at_1']:.3f} | " + " | ".join(cells) + " |")
    budgeted = {n: r["budget"] for n, r in rows.items() if "budget" in r}
    if budgeted:
        lines += ["", "Budgeted configurations (`budget_ms`): the share of answers that came after the budget, the share "
                  "whose search the deadline shortened, and R@1 counting a late answer as wrong.", "",
                  "| configuration | budget_ms | R@1 | late | search cut short | R@1 in time |", "| --- | --- | --- | --- | --- | --- |"]
        for n, b in budgeted.items():
            lines.append(f"| {n} | {b['budget_ms']:g} | {rows[n]['recall_at_1']:.3f} | {100 * b['late_share']:.1f} % | "
                         f"{100 * b['search_cut_share']:.1f} % | {b['recall_at_1_in_time']:.3f} |")
    lines += ["", "Targets: " + "; ".join(f"{k}: {v}" for k, v in result["summary"].items()), ""]
    return "\n".join(lines)


def main(argv=None) -> int:
    import datetime as dt

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--features", default="rootsift,orb", help="comma list of feature kinds (default rootsift,orb)")
    ap.add_argument("--bundle", action="append", default=[], metavar="KIND[:flat]=PATH", help="prebuilt bundle of a kind")
    ap.add_argument("--model", type=Path, help="ONNX model (int8, 224 px) to build bundles with / for bundles without one")
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA, help="ie_tower folder")
    ap.add_argument("--workdir", type=Path, default=Path("/tmp/vforest_bench"))
    ap.add_argument("--clusters-k", default="auto", help="k of the forest builds (default auto)")
    ap.add_argument("--branching", type=int, default=10)
    ap.add_argument("--depth", type=int, default=4)
    ap.add_argument("--workers", type=int, default=2, help="build processes")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--queries", type=int, default=504, help="at most this many queries (default all 504)")
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--note", default="", help="free text stored in the JSON")
    ap.add_argument("--cache-mb", type=int, default=None, help="each index's cluster cache (default: the SDK's)")
    ap.add_argument("--query-option", action="append", default=[], metavar="NAME:KEY=VALUE",
                    help="a keyword argument of Index.query for configuration NAME (VALUE read as JSON, else text)")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "query_features.json")
    args = ap.parse_args(argv)

    image_root, _, queries = read_ie_tower(args.data)
    queries = queries[: args.queries]
    kinds = [k.strip() for k in args.features.split(",") if k.strip()]
    for k in kinds:
        if k not in KINDS:
            ap.error(f"unknown feature kind {k!r}; known: {', '.join(KINDS)}")
    given = {}
    for spec in args.bundle:
        name, _, path = spec.partition("=")
        given[name if ":" in name else f"{name}:forest"] = Path(path)
    configs = {}
    for k in kinds:
        for shape in ("forest", "flat"):
            name = f"{k}:{shape}"
            if name in given:
                configs[name] = given[name]
                continue
            if args.model is None:
                ap.error(f"no bundle for {name}: give --bundle {name}=PATH or --model to build it")
            kk = args.clusters_k if shape == "forest" else 1
            configs[name] = build(args.workdir, args.data, args.model, kind=k, k=kk, branching=args.branching,
                                  depth=args.depth, workers=args.workers,
                                  name=f"{k}_{shape}_k{kk}_B{args.branching}L{args.depth}")
    for name, path in given.items():  # any other named bundle is one more configuration
        configs.setdefault(name, path)
    started = dt.datetime.now().isoformat(timespec="seconds")
    load0 = os.getloadavg()

    def write(rows, done: bool):
        result = report(rows, args, started, load0, len(queries), done)
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=2) + "\n")
        args.out.with_suffix(".md").write_text(markdown(result))
        return result

    options = parse_query_options(args.query_option, ap)
    for name in options:
        if name not in configs:
            ap.error(f"--query-option names {name!r}, which is not a configuration ({', '.join(configs)})")
    rows = run_interleaved(configs, queries, image_root, threads=args.threads, warmup=args.warmup,
                           model_path=args.model if given else None, checkpoint=lambda r: write(r, False),
                           cache_bytes=None if args.cache_mb is None else args.cache_mb << 20, query_options=options)
    for name, row in rows.items():
        row["query_options"] = options.get(name, {})
    result = write(rows, True)
    print(json.dumps(result["summary"], indent=2))
    print(f"[bench] wrote {args.out} and {args.out.with_suffix('.md')}")
    return 0


def report(rows: dict, args, started: str, load0, n_planned: int, done: bool) -> dict:
    import datetime as dt

    summary = {}
    if "orb:forest" in rows:
        p95 = rows["orb:forest"]["latency_ms"]["total"]["p95"]
        summary["orb_forest_e2e_p95_ms"] = p95
        summary["orb_e2e_p95_meets_60ms"] = p95 <= TARGETS["orb_e2e_p95_ms"]
    if "orb:forest" in rows and "rootsift:forest" in rows:
        summary["orb_forest_recall_at_1"] = rows["orb:forest"]["recall_at_1"]
        summary["rootsift_forest_recall_at_1"] = rows["rootsift:forest"]["recall_at_1"]
        summary["orb_recall_meets_rootsift"] = rows["orb:forest"]["recall_at_1"] >= rows["rootsift:forest"]["recall_at_1"]
    by_budget: dict = {}  # equal latency budget (the rule for the default kind): R@1 of answers given in time
    for name, row in rows.items():
        if "budget" in row:
            by_budget.setdefault(f"{row['budget']['budget_ms']:g} ms", {})[name] = row["budget"]["recall_at_1_in_time"]
    for label, recalls in by_budget.items():
        summary[f"most_accurate_at_{label.replace(' ', '_')}"] = max(recalls, key=recalls.get)
    result = {
        "benchmark": "bench_query (interleaved feature kinds)",
        "dataset": "ie_tower given split",
        "started": started,
        "finished": dt.datetime.now().isoformat(timespec="seconds"),
        "n_queries": next(iter(rows.values()))["n_queries"] if rows else 0,
        "n_queries_planned": n_planned,
        "complete": bool(done),
        "threads": args.threads,
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version(),
                    "loadavg_start": load0, "loadavg_end": os.getloadavg()},
        "targets": TARGETS,
        "note": args.note,
        "configs": rows,
        "summary": summary,
    }
    return result


if __name__ == "__main__":
    sys.exit(main())
