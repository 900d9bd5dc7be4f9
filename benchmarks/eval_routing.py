"""Routers side by side: reach@l and R@1 against clusters visited, through the shipped query path.

For each dataset in ``../shared/datasets`` (ie_tower given and cross-clip, ukbench_subset, vprbench_corridor):

* a flat bundle (k = 1) and a forest, both built by ``build_bundle`` with the default router ("images":
  CNN + VLAD aggregate, fitted "auto" visiting and self-check), features shared through the feature cache;
* **reach@l** for l = 1..k for four routers, each query described once by ``Index.describe`` and routed by
  the SDK's own functions (``vforest.sdk.routing``): the nearest CNN centroid (the format 1.1 router), the
  clusters of the nearest images by the CNN alone, by the aggregate alone, and by their evidence fusion
  (what ships);
* **the paper's systems, approximated**: BoW [3] = the flat bundle ranked by BoW alone (``global_weight=0``); HDE [40]
  = the flat bundle with the SDK's merge, SIFT BoW and the CNN descriptor in one ranking (HDE proper embeds both
  in one Hamming index; this shares only the idea of one index over local + global evidence); DCNN-vForest = the
  forest.  SSMV-BoW [24] (multi-scale SIFT views, format 1.4 ``--views``) is ``benchmarks/eval_systems.py``'s;
* **R@1 and the search stage** for flat BoW and the forest at visit = 1, 2, 3 and "auto" (the default),
  interleaved query by query in one run (``evaluate_searches``), with the SDK's defaults otherwise
  (verification on), each index with a cluster cache that holds all of it (``--cache-mb``; the decoded forest
  is 6x the flat index, so with the SDK's default 64 MB the forest decodes clusters on most queries);
* the build's self-check (held-out gallery frames) beside the measured reach.

    nice -n 5 python benchmarks/eval_routing.py --out benchmarks/results    # about 30 minutes on 2 shared cores

Results: ``eval_routing.md``, ``eval_routing.json``, ``eval_routing_<dataset>.png``.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
_LOAD_START = os.getloadavg()

from vforest.builder.build import BuildConfig, build_bundle  # noqa: E402
from vforest.builder.datasets import load_dataset, write_build_csv  # noqa: E402
from vforest.builder.evaluation import _describe, _inverse, _match_bundle, clusters_holding, describe_signature, evaluate_searches  # noqa: E402
from vforest.sdk import Index  # noqa: E402
from vforest.sdk.routing import ImageRouter, distances_to, nearest_first  # noqa: E402

ROUTERS = ("centroid, CNN", "images, CNN", "images, aggregate", "images, fused")
VISITS = (1, 2, 3, "auto")
REUSE = False  # --reuse: bundles already in the work folder are not rebuilt
CACHE_BYTES = 256 << 20  # every index keeps all its decoded clusters: the search stage compares search work


def data_root() -> str:
    return os.environ.get("VFOREST_DATA", str(ROOT.parent / "shared" / "datasets"))


def build(name: str, protocol: str, k, model: str, workdir: Path, cache: Path, log=print, tag: str = "",
          **config) -> tuple[str, dict]:
    """``{name}_k{k}{tag}.vfb`` in ``workdir``; ``config``: further BuildConfig settings (e.g. view_scales;
    ``features`` defaults to rootsift here)."""
    ds = load_dataset(name, data_root(), protocol=protocol)
    csv_path = workdir / f"{name}.csv"
    if not csv_path.exists():
        write_build_csv(ds, csv_path)
    out = workdir / f"{name}_k{k}{tag}.vfb"
    if REUSE and out.exists():
        from vforest.format import open_bundle

        with open_bundle(out) as b:
            rep = json.loads(b.build_report_json)
        log(f"reused {out.name} (--reuse)")
        return str(out), {"k": rep["decomposition"]["k"], "routing": rep.get("routing", {}), "bytes": out.stat().st_size,
                          "stages": {}}
    t0 = time.perf_counter()
    rep = build_bundle(ds.image_root, out, metadata_csv=csv_path, model_path=model,
                       # RootSIFT unless told: the features every results file of these scripts was measured on
                       config=BuildConfig(clusters=k, zstd_level=3, **{"features": "rootsift", **config}), progress=False,
                       feature_cache=cache)
    log(f"built {out.name}: k={rep.k} in {time.perf_counter() - t0:.0f} s")
    return str(out), {"k": rep.k, "routing": rep.routing, "bytes": rep.bundle_bytes, "stages": rep.stages}


def centroid_twin(forest: str) -> str:
    """The same forest with its fitted routing removed: it routes by the nearest CNN centroid (format 1.1's router)."""
    from vforest.format import open_bundle, write_bundle

    out = forest.replace(".vfb", "_centroids.vfb")
    if not (REUSE and os.path.exists(out)):
        with open_bundle(forest) as b:
            content = b.to_content()
        content.routing = None
        write_bundle(out, content, zstd_level=3)
    return out


def reach_curves(ds, bundle: str, describe_cache: dict) -> dict:
    """reach@l (l = 1..k) of each router over the dataset's queries, through the SDK's routing functions."""
    from vforest.sdk.aggregate import aggregate

    with Index.open(bundle) as index:
        ds_b, to_gallery, _, _, _ = _match_bundle(ds, index)
        b = index.bundle
        k = index.n_clusters
        ranges = [(int(b.cluster_info(c).image_start), int(b.cluster_info(c).image_count)) for c in range(k)]
        starts = np.array([s for s, _ in ranges] + [index.n_images], np.int64)
        holders = clusters_holding(index)
        routing = index.routing
        cnn = np.asarray(b.image_descriptors, np.float32)
        agg_rows = np.asarray(routing.aggregate.image_descriptors, np.float32) if routing and routing.aggregate else None
        kind = "l1" if str(b.global_config.distance).lower() == "l1" else "l2"
        routers = {"images, CNN": ImageRouter(starts, [(cnn, kind)])}
        if agg_rows is not None:
            routers["images, aggregate"] = ImageRouter(starts, [(agg_rows, "cos")])
            routers["images, fused"] = ImageRouter(starts, [(cnn, kind), (agg_rows, "cos")])
        centroids = np.asarray(b.decomposition.centroids, np.float32)
        bundle_of_gallery = {int(g): i for i, g in enumerate(to_gallery) if g >= 0}
        inv = _inverse(to_gallery, len(ds_b.gallery))
        sig = describe_signature(index)
        ranks: dict[str, list[int]] = {r: [] for r in ROUTERS if r == "centroid, CNN" or r in routers}
        for q in ds_b.queries:
            f = _describe(index, q.path, describe_cache, sig)
            right = set().union(*(holders[inv[j]] for j in ds_b.relevant(q) if inv[j] >= 0))
            if not right:
                continue
            mask = np.ones(index.n_images, bool)
            mask[[bundle_of_gallery[j] for j in ds_b.excluded(q) if j in bundle_of_gallery]] = False
            orders = {"centroid, CNN": nearest_first(distances_to(f.global_descriptor[None], centroids, b.decomposition.distance)[0])}
            a = aggregate(routing.aggregate, f.descriptors, b.local_config.descriptor_layout) \
                if agg_rows is not None and f.n_keypoints else None
            for name, r in routers.items():
                sig_q = {"images, CNN": [f.global_descriptor], "images, aggregate": [a],
                         "images, fused": [f.global_descriptor, a]}[name]
                if any(v is None for v in sig_q) and name == "images, aggregate":
                    sig_q = [np.zeros(agg_rows.shape[1], np.float32)]
                orders[name] = r.route(sig_q, mask).order
            for name, o in orders.items():
                ranks[name].append(next((i for i, c in enumerate(o) if int(c) in right), k))
        return {name: [float(np.mean(np.array(rs) < l)) for l in range(1, k + 1)] for name, rs in ranks.items() if rs}


def run(out: Path, model: str, workdir: Path, cache: Path, limit: int | None, log=print) -> dict:
    sets = [("ie_tower", ("given", "cross-clip"), 25), ("ukbench_subset", ("given",), "auto"),
            ("vprbench_corridor", ("given",), "auto")]
    rows, curves, builds = [], {}, {}
    describe_cache: dict = {}
    for name, protocols, k in sets:
        flat, flat_info = build(name, protocols[0], 1, model, workdir, cache, log)
        forest, forest_info = build(name, protocols[0], k, model, workdir, cache, log)
        twin = centroid_twin(forest) if forest_info["k"] > 1 else None
        builds[name] = {"flat": flat_info, "forest": forest_info}
        for p in protocols:
            ds = load_dataset(name, data_root(), protocol=p)
            if limit:
                ds = ds.limit(limit) if hasattr(ds, "limit") else ds
            curves[f"{name} {p}"] = reach_curves(ds, forest, describe_cache)
            # flat BoW alone (the paper's BoW [3]), flat BoW + CNN in one ranking (the SDK's hybrid merge: our
            # approximation of HDE [40]), and the forest at each visit (DCNN-vForest)
            runs = [(flat, {"global_weight": 0.0}), (flat, {})] + [(forest, {"visit": v}) for v in VISITS]
            if twin is not None:  # the same trees routed by the nearest centroid
                runs += [(twin, {"visit": v}) for v in VISITS if v != "auto" and v <= forest_info["k"]]
            res = evaluate_searches(ds, runs, top_k=10, describe_cache=describe_cache, cache_bytes=CACHE_BYTES)
            for (b, kw), r in zip(runs, res):
                s = r["latency_ms"]["search"]
                pc = (r.get("precision_coverage") or {}).get("coverage_at_precision", {})
                system = ("DCNN-vForest, centroid router" if b == twin else "DCNN-vForest" if r["bundle"]["n_clusters"] > 1 else
                          "BoW [3] (flat, BoW alone)" if kw.get("global_weight") == 0.0 else "HDE approx. (flat, BoW + CNN)")
                rows.append({"dataset": name, "protocol": p, "k": r["bundle"]["n_clusters"], "system": system,
                             "coverage_at_95": pc.get("0.95"),
                             "visit": kw.get("visit", "-") if r["bundle"]["n_clusters"] > 1 else "-",
                             "recall@1": r["recall@1"], "recall@5": r.get("recall@5"),
                             "ukbench": r.get("ukbench_score"), "reach": r["query"]["reach"],
                             "mean_visited": r["query"]["mean_clusters_visited"], "search_ms_p50": s["p50"],
                             "search_ms_mean": s["mean"], "n_queries": r["n_queries"]})
            log(f"[{name} {p}] " + ", ".join(f"{x['system'][:5]} {x['visit']}: R@1 {100 * x['recall@1']:.1f}" for x in rows[-len(runs):]))
    return {"rows": rows, "reach": curves, "builds": builds}


def plot(data: dict, out: Path) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files = []
    for key, curves in data["reach"].items():
        fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 4))
        for name, c in curves.items():
            a1.plot(range(1, len(c) + 1), [100 * v for v in c], marker=".", label=name)
        a1.set_xlabel("clusters visited (l)")
        a1.set_ylabel("reach@l (%)")
        a1.set_title(f"{key}: reach by router")
        a1.legend(fontsize=8)
        ds, p = key.split(" ", 1)
        rs = [r for r in data["rows"] if r["dataset"] == ds and r["protocol"] == p]
        flat = [r for r in rs if r["k"] == 1 and r.get("system", "").startswith("HDE")] or [r for r in rs if r["k"] == 1]
        for system, label in (("DCNN-vForest", "forest, images router (visit 1, 2, 3, auto)"),
                              ("DCNN-vForest, centroid router", "forest, centroid router (visit 1, 2, 3)")):
            forest = sorted((r for r in rs if r.get("system", "DCNN-vForest") == system and r["k"] > 1),
                            key=lambda r: r["mean_visited"])
            if not forest:
                continue
            a2.plot([r["mean_visited"] for r in forest], [100 * r["recall@1"] for r in forest], "o-", label=label)
            for r in forest:
                a2.annotate(str(r["visit"]), (r["mean_visited"], 100 * r["recall@1"]), fontsize=8)
        if flat:
            a2.axhline(100 * flat[0]["recall@1"], color="k", ls="--", label="flat BoW (SDK merge)")
        a2.set_xlabel("mean clusters visited")
        a2.set_ylabel("R@1 (%)")
        a2.legend(fontsize=8)
        fig.tight_layout()
        f = out / f"eval_routing_{key.replace(' ', '_')}.png"
        fig.savefig(f, dpi=90)
        plt.close(fig)
        files.append(f.name)
    return files


def markdown(data: dict, meta: dict) -> str:
    L = ["# Routers: reach and R@1 against clusters visited (benchmarks/eval_routing.py)", "",
         f"- measured {meta['started']} .. {meta['finished']} at commit {meta['commit']}; load average at start "
         f"{meta['load_start']}, at end {meta['load_end']} (2 cores, shared)", "",
         "## reach@l by router (forest bundle; % of queries whose answer is in the first l clusters)", ""]
    for key, curves in data["reach"].items():
        L += [f"### {key}", "", "| router | @1 | @2 | @3 | @5 |", "|---|---:|---:|---:|---:|"]
        for name, c in curves.items():
            L.append(f"| {name} | " + " | ".join(f"{100 * c[i - 1]:.1f}" if i <= len(c) else "-" for i in (1, 2, 3, 5)) + " |")
        L.append("")
    L += ["## R@1 and search stage, flat vs forest (interleaved query by query, SDK defaults, verification on)", "",
          "| dataset | protocol | system | k | visit | R@1 | coverage at 95 % precision | reach | mean visited | search ms p50 | search ms mean | queries |",
          "|---|---|---|---:|---|---:|---:|---:|---:|---:|---:|---:|"]
    for r in data["rows"]:
        cov = "-" if r.get("coverage_at_95") is None else f"{100 * r['coverage_at_95']:.1f}"
        L.append(f"| {r['dataset']} | {r['protocol']} | {r.get('system', '-')} | {r['k']} | {r['visit']} | {100 * r['recall@1']:.1f} | {cov} | "
                 f"{100 * r['reach']:.1f} | {r['mean_visited']:.2f} | {r['search_ms_p50']:.2f} | {r['search_ms_mean']:.2f} | {r['n_queries']} |")
    L += ["", "## Self-check (build time, held-out gallery frames, leave-one-out) vs measured", "",
          "| dataset | k | self-check frames | self-check reach@1 | measured reach@1 (fused, first protocol) | auto images "
          "| auto max visit | self-check auto reach / mean visits | self-check R@1 |", "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]

    def pct(d, key):
        return f"{100 * d[key]:.1f}" if key in d else "-"

    for name, b in data["builds"].items():
        r = b["forest"]["routing"] or {}
        sc = r.get("self_check", {})
        first = next((c for key, c in data["reach"].items() if key.startswith(name + " ")), {})
        measured = f"{100 * first['images, fused'][0]:.1f}" if "images, fused" in first else "-"
        auto = f"{pct(sc, 'reach_auto')} / {sc['mean_visit_auto']:.2f}" if "mean_visit_auto" in sc else sc.get("reason", "-")
        L.append(f"| {name} | {b['forest']['k']} | {sc.get('queries', 0)} | {pct(sc, 'reach_at_1')} | {measured} | "
                 f"{r.get('auto_images', '-')} | {r.get('auto_max_visit', '-')} | {auto} | {pct(sc, 'r_at_1')} |")
    return "\n".join(L) + "\n"


def replot(results: Path) -> None:
    """Redraw the plots from ``eval_routing.json`` (no measuring)."""
    plot(json.loads((results / "eval_routing.json").read_text()), results)


def add_bundle_arguments(ap: argparse.ArgumentParser) -> None:
    """--out, --model, --workdir, --feature-cache: where the bundle benchmarks write and build (shared by
    eval_systems.py)."""
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results")
    ap.add_argument("--model", default="/tmp/vforest_cache/eval_effnet_gem.onnx",
                    help="ONNX model (python benchmarks/eval_common.py effnet_gem exports it)")
    ap.add_argument("--workdir", type=Path, default=Path("/tmp/vforest_cache/eval_routing"))
    ap.add_argument("--feature-cache", type=Path, default=Path("/tmp/vforest_cache/features"))


def main() -> None:
    global REUSE, CACHE_BYTES
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_bundle_arguments(ap)
    ap.add_argument("--limit", type=int, default=None)
    ap.add_argument("--reuse", action="store_true", help="do not rebuild bundles already in --workdir")
    ap.add_argument("--cache-mb", type=int, default=CACHE_BYTES >> 20, help="each index's cluster cache (MB)")
    args = ap.parse_args()
    REUSE = args.reuse
    CACHE_BYTES = args.cache_mb << 20
    args.workdir.mkdir(parents=True, exist_ok=True)
    import subprocess

    meta = {"started": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
            "load_start": [round(x, 2) for x in _LOAD_START],
            "commit": subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()}
    data = run(args.out, args.model, args.workdir, args.feature_cache, args.limit)
    meta.update(finished=dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
                load_end=[round(x, 2) for x in os.getloadavg()])
    data["plots"] = plot(data, args.out)
    (args.out / "eval_routing.json").write_text(json.dumps({**meta, **data}, indent=1, default=str) + "\n")
    (args.out / "eval_routing.md").write_text(markdown(data, meta))
    print(markdown(data, meta))


if __name__ == "__main__":
    main()
