"""The paper's four systems, approximated with real bundles and queried through the shipped path.

For ie_tower (given and cross-clip protocols), ukbench_subset and vprbench_corridor (``../shared/datasets``):

* **BoW [3]**: the flat bundle (k = 1), ranked by BoW alone (``global_weight=0``);
* **HDE approx.**: the same flat bundle with the SDK's default merge of BoW and the CNN descriptor;
* **SSMV-BoW approx.**: a flat bundle whose SIFT runs on three scale-space views (format 1.4,
  ``view_scales = (1, 0.7071, 0.5)``, ``vforest build --views``), ranked by BoW alone;
* **DCNN-vForest**: the forest (``--clusters auto``, the fitted images router, visit "auto").

The BoW rows are run twice: with the SDK's default answer (verification fuses BoW, the CNN similarity and the
inliers into the order of the top candidates) and with ``fuse=False`` (verification still runs, the BoW order
is kept), because the fused order brings the CNN back into a "BoW alone" row.

Every row goes through :func:`vforest.builder.evaluation.evaluate_searches`: each bundle opened once, each query
described once per bundle (``Index.describe``) and searched by every run (``Index.search``), the runs interleaved
query by query.  The flat and forest bundles are those of ``benchmarks/eval_routing.py`` (``{name}_k1.vfb`` and
``{name}_kauto.vfb`` in ``--workdir``, built by its ``build()`` when missing); the multi-view flat bundles
(``{name}_k1_ssmv.vfb``) are built here with the same ``BuildConfig`` plus the views.

    OPENBLAS_NUM_THREADS=1 python benchmarks/eval_systems.py --out benchmarks/results

Results: ``eval_systems.md``, ``eval_systems.json``.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import shlex
import subprocess
import sys
import time
from pathlib import Path

_LOAD_START = os.getloadavg()
_STARTED = dt.datetime.now(dt.timezone.utc)

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))

import eval_routing  # noqa: E402
from vforest.builder.datasets import load_dataset  # noqa: E402
from vforest.builder.evaluation import evaluate_searches  # noqa: E402
from vforest.format import open_bundle  # noqa: E402

SSMV_VIEWS = (1.0, 0.7071, 0.5)
SETS = (("ie_tower", ("given", "cross-clip")), ("ukbench_subset", ("given",)), ("vprbench_corridor", ("given",)))
CACHE_BYTES = 256 << 20  # as eval_routing.py: every index keeps all its decoded clusters

BOW, BOW_KEPT = "BoW [3]", "BoW [3], BoW order kept"
HDE = "HDE approx."
SSMV, SSMV_KEPT = "SSMV-BoW approx.", "SSMV-BoW approx., BoW order kept"
FOREST = "DCNN-vForest"

APPROXIMATIONS = """\
## What each approximation does and how it departs from the original

All four are bundles of this SDK (RootSIFT, at most 1,000 features per view at 640 px, vocabulary trees of
branching 10 and depth 4, TF-IDF inverted files, the EfficientNet-Lite0 int8 GeM descriptor with PCA-whitening),
queried with the SDK's defaults otherwise. Geometric verification of the top 10 candidates runs in every row. The
vprbench_corridor bundles have no fitted fusion model (their builds found no place with two gallery images), so
there verification reorders nothing and the "BoW order kept" rows answer as the default ones.

- **BoW [3]**: one vocabulary tree over the whole gallery (the flat bundle, k = 1), ranked by the BoW score alone
  (`global_weight=0`). It departs from the original in two ways: it uses RootSIFT, and the SDK's verification
  stage follows the BoW ranking. In the default rows that stage fuses the BoW score, the CNN similarity and the
  inliers into the order of the top candidates, so the CNN still reorders the top 10. The "BoW order kept" rows
  (`fuse=False`) still verify but keep the BoW order; they are the closer match to BoW alone.
- **HDE approx.**: the same flat bundle with the SDK's default merge (BoW z-score plus 0.75 x the z-score of the
  CNN cosine), then the fused verification. HDE proper puts SIFT and CNN evidence into one Hamming-embedding
  index. This row shares only the idea of ranking by local and global evidence together; it has no Hamming
  embedding, and the two kinds of evidence are merged after two separate searches.
- **SSMV-BoW approx.**: a flat bundle whose SIFT runs on three scale-space views of each image: the image at
  640 px and its downscales by 0.7071 and 0.5 (`vforest build --views 1,0.7071,0.5`, format 1.4). Each view keeps
  at most 1,000 features. All are mapped into the first view's pixel frame and go into one bag of words per image
  (one vocabulary, one TF-IDF weighting), ranked by BoW alone like BoW [3]. The issue describes SSMV-BoW proper
  as multi-scale SIFT extraction with BoW over the scale-space views. Nothing of [24] beyond that description
  was available here. The number of views, their scales and the single bag of words per image are this
  project's choices, not the paper's; if [24] keeps one bag per view or weighs the views, this row does neither.
- **DCNN-vForest**: the forest of this SDK. k is chosen by `--clusters auto`, each cluster has its own
  vocabulary tree, and the query uses the fitted images router (CNN descriptor fused with a VLAD aggregate),
  `visit="auto"`, the default merge and verification. The paper's system routes by the nearest CNN centroids
  (VGG16 pool5, L1: this SDK's `--preset paper --router centroids`); this row uses the compact descriptor, the
  fitted router and verification instead.
"""


def _bundle_info(path: Path, how: str) -> dict:
    with open_bundle(path) as b:
        rep = json.loads(b.build_report_json)
        return {"path": str(path), "how": how, "format": "%d.%d" % b.header.version, "k": b.n_clusters,
                "images": b.n_images, "view_scales": list(b.local_config.view_scales),
                "descriptors": int(sum(rep.get("descriptors_per_cluster", []))), "bytes": path.stat().st_size}


def ssmv_bundle(name: str, protocol: str, model: str, workdir: Path, cache: Path, workers: int, rebuild: bool,
                log=print) -> dict:
    """The multi-view flat bundle of ``name``: eval_routing's build (k = 1) plus the views."""
    out = workdir / f"{name}_k1_ssmv.vfb"
    if out.exists() and not rebuild:
        with open_bundle(out) as b:
            if tuple(b.local_config.view_scales) == SSMV_VIEWS:
                log(f"reused {out.name}")
                return _bundle_info(out, "reused")
    t0 = time.perf_counter()
    # the worker count cannot change the bundle (builder/build.py); it only shortens the extraction
    eval_routing.build(name, protocol, 1, model, workdir, cache, log, tag="_ssmv", view_scales=SSMV_VIEWS,
                       workers=workers)
    return {**_bundle_info(out, "built"), "build_s": round(time.perf_counter() - t0, 1)}


def existing_bundle(name: str, protocol: str, k, model: str, workdir: Path, cache: Path, log=print) -> dict:
    """eval_routing.py's flat (k = 1) or forest (k = "auto") bundle, built by its build() when missing."""
    out = workdir / f"{name}_k{k}.vfb"
    if out.exists():
        return _bundle_info(out, "reused (eval_routing.py)")
    eval_routing.build(name, protocol, k, model, workdir, cache, log)
    return _bundle_info(out, "built (eval_routing.build)")


def run(model: str, workdir: Path, cache: Path, workers: int, limit, rebuild: bool, sets=SETS, log=print) -> dict:
    rows, bundles = [], {}
    describe_cache: dict = {}
    for name, protocols in sets:
        flat = existing_bundle(name, protocols[0], 1, model, workdir, cache, log)
        forest = existing_bundle(name, protocols[0], "auto", model, workdir, cache, log)
        ssmv = ssmv_bundle(name, protocols[0], model, workdir, cache, workers, rebuild, log)
        bundles[name] = {"flat": flat, "forest": forest, "ssmv": ssmv}
        runs = [(BOW, flat, {"global_weight": 0.0}), (BOW_KEPT, flat, {"global_weight": 0.0, "fuse": False}),
                (HDE, flat, {}), (SSMV, ssmv, {"global_weight": 0.0}),
                (SSMV_KEPT, ssmv, {"global_weight": 0.0, "fuse": False}), (FOREST, forest, {})]
        for p in protocols:
            ds = load_dataset(name, eval_routing.data_root(), protocol=p).limit(limit)
            t0 = time.perf_counter()
            res = evaluate_searches(ds, [(b["path"], kw) for _, b, kw in runs], top_k=10,
                                    describe_cache=describe_cache, cache_bytes=CACHE_BYTES)
            log(f"[{name} {p}] {len(ds.queries)} queries, {len(runs)} runs in {time.perf_counter() - t0:.0f} s")
            for (system, b, kw), r in zip(runs, res):
                lat = r["latency_ms"]
                pc = (r.get("precision_coverage") or {}).get("coverage_at_precision", {})
                rows.append({
                    "dataset": name, "protocol": p, "system": system, "bundle": Path(b["path"]).name,
                    "k": r["bundle"]["n_clusters"], "search_keywords": kw, "n_queries": r["n_queries"],
                    "recall@1": r["recall@1"], "recall@5": r.get("recall@5"), "mAP@10": r.get("mAP@10"),
                    "ukbench_score": r.get("ukbench_score"), "coverage_at_95": pc.get("0.95"),
                    "search_ms_p50": lat["search"]["p50"],
                    "verify_ms_p50": lat.get("verify", {}).get("p50"),
                    "local_features_ms_p50": lat.get("local_features", {}).get("p50"),
                    "mean_clusters_visited": r["query"]["mean_clusters_visited"],
                    "verified_fraction": r.get("verified_fraction"),
                    "bundle_mb": r["bundle"]["size_bytes"] / 1e6,
                })
                log(f"  {system:<34} R@1 {100 * r['recall@1']:.1f}")
    return {"rows": rows, "bundles": bundles}


def _pct(v) -> str:
    return "-" if v is None else f"{100 * v:.1f}"


def _ms(v) -> str:
    return "-" if v is None else f"{v:.2f}"


def markdown(data: dict, meta: dict) -> str:
    L = ["# The paper's four systems through the shipped query path (benchmarks/eval_systems.py)", "",
         f"- measured {meta['started']} .. {meta['finished']} (UTC) at commit {meta['commit']}"
         + (" with uncommitted changes in the working tree" if meta.get("dirty") else ""),
         f"- load average (1, 5, 15 min) at start {meta['load_start']}, at end {meta['load_end']}; {os.cpu_count()} cores",
         f"- command: `{meta['command']}`",
         "- every row through `evaluate_searches` (each query described once per bundle, runs interleaved query by "
         "query), top 10, cluster cache 256 MB per index, verification on (top 10)", "",
         "| dataset | protocol | system | k | R@1 | R@5 | mAP@10 | coverage at 95 % precision | search p50 ms | "
         "verify p50 ms | local features p50 ms | bundle MB | queries |",
         "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in data["rows"]:
        L.append(f"| {r['dataset']} | {r['protocol']} | {r['system']} | {r['k']} | {_pct(r['recall@1'])} | "
                 f"{_pct(r['recall@5'])} | {_pct(r['mAP@10'])} | {_pct(r['coverage_at_95'])} | {_ms(r['search_ms_p50'])} | "
                 f"{_ms(r['verify_ms_p50'])} | {_ms(r['local_features_ms_p50'])} | {r['bundle_mb']:.1f} | {r['n_queries']} |")
    L += ["", "Local features p50 is the time of `Index.describe`'s local-feature stage for that bundle's extraction "
          "(a bundle that describes like another reuses its features; the figure is then the other's measurement).", "",
          "## Bundles", "", "| dataset | bundle | how | format | k | images | view scales | descriptors | MB |",
          "|---|---|---|---|---:|---:|---|---:|---:|"]
    for name, bs in data["bundles"].items():
        for b in bs.values():
            views = ", ".join(f"{v:g}" for v in b["view_scales"]) or "1 (one view)"
            how = b["how"] + (f", {b['build_s']:.0f} s" if "build_s" in b else "")
            L.append(f"| {name} | {Path(b['path']).name} | {how} | {b['format']} | {b['k']} | {b['images']} | {views} | "
                     f"{b['descriptors']} | {b['bytes'] / 1e6:.1f} |")
    return "\n".join(L) + "\n\n" + APPROXIMATIONS


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    eval_routing.add_bundle_arguments(ap)
    ap.add_argument("--workers", type=int, default=2, help="extraction processes of the multi-view builds")
    ap.add_argument("--limit", type=int, default=None, help="at most this many queries per protocol (smoke runs)")
    ap.add_argument("--rebuild-ssmv", action="store_true", help="rebuild the multi-view bundles even when present")
    ap.add_argument("--sets", default=",".join(n for n, _ in SETS), help="comma-separated datasets (default: all four)")
    args = ap.parse_args()
    sets = [(n, p) for n, p in SETS if n in args.sets.split(",")]
    if not sets:
        ap.error(f"--sets names none of {', '.join(n for n, _ in SETS)}")
    args.workdir.mkdir(parents=True, exist_ok=True)
    args.out.mkdir(parents=True, exist_ok=True)
    git = lambda *a: subprocess.run(["git", *a], cwd=ROOT, capture_output=True, text=True).stdout.strip()  # noqa: E731
    env = " ".join(f"{k}={os.environ[k]}" for k in ("OPENBLAS_NUM_THREADS",) if k in os.environ)
    meta = {"started": _STARTED.isoformat(timespec="seconds"), "load_start": [round(x, 2) for x in _LOAD_START],
            "commit": git("rev-parse", "--short", "HEAD"), "dirty": bool(git("status", "--porcelain")),
            "command": (env + " " if env else "") + "python " + " ".join(shlex.quote(a) for a in sys.argv)}
    data = run(args.model, args.workdir, args.feature_cache, args.workers, args.limit, args.rebuild_ssmv, sets)
    meta.update(finished=dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
                load_end=[round(x, 2) for x in os.getloadavg()])
    stem = "eval_systems" if args.limit is None and len(sets) == len(SETS) else "eval_systems_partial"
    (args.out / f"{stem}.json").write_text(json.dumps({**meta, **data}, indent=1, default=str) + "\n")
    (args.out / f"{stem}.md").write_text(markdown(data, meta))
    print(markdown(data, meta))


if __name__ == "__main__":
    main()
