"""DCNN-vForest vs flat BoW vs global kNN, one run, same features, same machine, all through the SDK.

What it measures (paper Figs. 6-9 and the comparison table):

* flat BoW (k = 1) and DCNN-vForest (k clusters, l visited) with words per tree W, plus flat BoW
  with the forest's *total* words; construction time, search-stage time per query, Recall@1/5/10,
  mAP@10;
* accuracy and search time vs the number of visited clusters l (10 % .. 100 % of k);
* global-descriptor-only nearest neighbour (exhaustive, over the bundle's stored descriptors);
* backbones (EfficientNet-Lite0 ImageNet vs VGG16 RANDOM-INIT) and the paper preset
  (VGG16 pool5 flatten, L1) vs the default compact preset (GeM + PCA-whitening, L2).

Every row is the shipped path: bundles are built by ``vforest.builder.build_bundle`` (extraction
shared between builds through its feature cache) and queried by ``Index.describe`` / ``Index.search``
via ``vforest.builder.evaluation.evaluate_searches``, which runs every configuration on each query in
rotation (load-fair timing).  Two merges per row: ``bow`` (``global_weight=0``, BoW alone, per-cluster
z-scores) and ``hybrid`` (the SDK default).

Full run (documented, not a test; about an hour on 2 shared cores):

    python benchmarks/eval_common.py effnet_gem        # exports the CNN (model cache)
    python benchmarks/eval_compare.py --out benchmarks/results

CI runs ``run_compare(...)`` reduced on ukbench_subset (tests/test_eval_bench.py).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
_LOAD_START = os.getloadavg()
sys.path.insert(0, str(ROOT / "benchmarks"))

from vforest.builder.build import BuildConfig, build_bundle  # noqa: E402
from vforest.builder.datasets import Dataset, load_dataset, write_build_csv  # noqa: E402
from vforest.builder.evaluation import evaluate_searches, score_rankings  # noqa: E402
from vforest.sdk.scoring import DEFAULT_GLOBAL_WEIGHT  # noqa: E402

# The two merges every row is scored with: BoW alone (global_weight 0) and the SDK's default.
BOW_ONLY = "bow"
SDK_MERGE = "hybrid"
MODES = (BOW_ONLY, SDK_MERGE)
MERGE_WEIGHT = {BOW_ONLY: 0.0, SDK_MERGE: None}  # None: the SDK's default weight

WORDS = {100: (10, 2), 256: (16, 2), 512: (8, 3), 1000: (10, 3), 2500: (50, 2), 4913: (17, 3), 10000: (10, 4)}


@dataclass(frozen=True)
class Backbone:
    """A CNN and a global-descriptor preset, built into bundles as `vforest build --preset` does."""

    label: str
    model_path: str
    preset: str  # "compact" | "paper"


@dataclass
class Built:
    path: str
    k: int
    words_per_tree: int
    n_words_total: int
    build_s: float
    bytes: int
    features: str


def build(ds: Dataset, bb: Backbone, k: int, words: int, workdir: Path, *, max_train: int, local: Optional[dict],
          feature_cache: Path, log=print) -> Built:
    """One bundle of ``ds``'s gallery through the builder (features come from the shared cache)."""
    b, d = WORDS[words]
    csv_path = workdir / "gallery.csv"
    if not csv_path.exists():
        write_build_csv(ds, csv_path)
    out = workdir / f"{bb.label.split()[0]}_{bb.preset}_k{k}_w{words}.vfb".replace("/", "_")
    # every row on the same features: RootSIFT, the paper's (both presets; the build default is ORB)
    cfg = BuildConfig.preset(bb.preset, clusters=k, branching=b, depth=d, max_train_descriptors=max_train,
                             zstd_level=3, **{"features": "rootsift", **(local or {})})
    rep = build_bundle(ds.image_root, out, metadata_csv=csv_path, model_path=bb.model_path, config=cfg,
                       progress=False, feature_cache=feature_cache)
    vocab_s = rep.stages.get("vocabulary", {}).get("seconds", 0.0) + rep.stages.get("decompose", {}).get("seconds", 0.0)
    built = Built(str(out), rep.k, int(max(rep.words_per_tree)), int(sum(rep.words_per_tree)), float(vocab_s),
                  int(out.stat().st_size), bb.label)
    log(f"built {out.name}: k={built.k}, {built.n_words_total} words, {built.build_s:.1f} s (decompose + vocabulary)")
    return built


def eval_global(ds: Dataset, bundle: str, describe_cache: dict, top_k: int = 10) -> dict:
    """Exhaustive global-descriptor kNN over the bundle's stored descriptors (the routing distance)."""
    from vforest.builder.evaluation import _describe, _match_bundle, describe_signature
    from vforest.sdk import Index
    from vforest.sdk.routing import distances_to, nearest_first

    with Index.open(bundle) as index:
        ds_b, to_gallery, _, _, _ = _match_bundle(ds, index)
        sig = describe_signature(index)
        db = np.asarray(index.bundle.image_descriptors, np.float32)
        dist = str(index.bundle.global_config.distance).lower()
        rankings, full, ms = [], [], []
        for q in ds_b.queries:
            g = _describe(index, q.path, describe_cache, sig).global_descriptor
            t0 = time.perf_counter()
            order = nearest_first(distances_to(g[None], db, dist)[0])
            ms.append((time.perf_counter() - t0) * 1e3)
            excluded = set(ds_b.excluded(q))
            ranked = [int(to_gallery[i]) for i in order[: top_k + len(excluded)]]
            rankings.append([j for j in ranked if j not in excluded][:top_k])
            full.append(ranked[:top_k])  # the query's own image allowed: the standard UKBench score
    out = score_rankings(ds_b, rankings, top_k=top_k, group_rankings=full)
    out.update(search_ms_p50=float(np.percentile(ms, 50)), search_ms_p95=float(np.percentile(ms, 95)),
               search_ms_mean=float(np.mean(ms)))
    return out


def eval_bundles(ds: Dataset, grid: list[tuple[Built, int, str]], describe_cache: dict, top_k: int = 10) -> list[dict]:
    """Rows for every (bundle, l, merge) of ``grid``, interleaved query by query through the SDK."""
    runs = [(b.path, {"visit": l, "global_weight": MERGE_WEIGHT[m]}) for b, l, m in grid]
    results = evaluate_searches(ds, runs, top_k=top_k, describe_cache=describe_cache)
    rows = []
    for (b, l, m), res in zip(grid, results):
        s = res["latency_ms"]["search"]
        rows.append({**{k: v for k, v in res.items() if k.startswith(("recall@", "mAP@", "ukbench"))},
                     "n_queries": res["n_queries"], "l": l, "merge": m,
                     "search_ms_p50": s["p50"], "search_ms_p95": s["p95"], "search_ms_mean": s["mean"],
                     "k": b.k, "words_per_tree": b.words_per_tree, "n_words_total": b.n_words_total,
                     "build_s": b.build_s, "index_bytes": b.bytes, "features": b.features,
                     "method": "flat BoW" if b.k == 1 else "DCNN-vForest"})
    return rows


# ------------------------------------------------------------------------------ the run
def run_compare(ds_by_protocol: dict[str, Dataset], backbones: dict[str, Backbone], *, workdir: Path,
                words=(100, 256, 512, 1000), ks=(10, 25), ls=(1, 2, 3), sweep_words=1000,
                flat_totals=True, sweep_fracs=(10, 20, 30, 50, 100), max_train=200_000, main_features: Optional[str] = None,
                local: Optional[dict] = None, feature_cache: Optional[Path] = None, log=print) -> list[dict]:
    """All comparison rows.  Bundles are built from the first protocol's gallery (every protocol
    shares it: cross-clip leaves the query's own clip out through ``exclude``)."""
    rows: list[dict] = []
    protocols = list(ds_by_protocol)
    gallery_ds = ds_by_protocol[protocols[0]]
    main = main_features or next(iter(backbones))
    workdir.mkdir(parents=True, exist_ok=True)
    cache = feature_cache or workdir / "feature_cache"
    describe_cache: dict = {}
    builds: dict[tuple, Built] = {}
    flat_words = set(words)
    if flat_totals and 10 in ks:  # flat BoW with the same total words as the k=10 forest
        flat_words |= {min(WORDS, key=lambda n: abs(n - 10 * w_)) for w_ in words}
    bb0 = backbones[main]
    for w in sorted(flat_words):
        builds[(main, 1, w)] = build(gallery_ds, bb0, 1, w, workdir, max_train=max_train, local=local, feature_cache=cache, log=log)
    for k in ks:
        if k <= len(gallery_ds.gallery):
            for w in words:
                builds[(main, k, w)] = build(gallery_ds, bb0, k, w, workdir, max_train=max_train, local=local,
                                             feature_cache=cache, log=log)
    for name, bb in backbones.items():
        if name != main:
            for k in ks:
                if k <= len(gallery_ds.gallery):
                    builds[(name, k, sweep_words)] = build(gallery_ds, bb, k, sweep_words, workdir, max_train=max_train,
                                                           local=local, feature_cache=cache, log=log)
    for p in protocols:
        ds = ds_by_protocol[p]
        grid = []
        for (name, k, w), b in builds.items():
            lset = {1} if k == 1 else set(l_ for l_ in ls if l_ <= b.k)
            if k > 1 and name == main and w == sweep_words:
                lset |= {max(1, round(b.k * frac / 100)) for frac in sweep_fracs}
            grid += [(b, l_, m) for l_ in sorted(lset) for m in MODES]
        for r in eval_bundles(ds, grid, describe_cache):
            rows.append({**r, "protocol": p})
        for name, bb in backbones.items():
            flat = next((b for (n, k, _), b in builds.items() if n == name), None)
            if flat is not None:
                g = eval_global(ds, flat.path, describe_cache)
                rows.append({"method": "global kNN (exhaustive)", "features": bb.label, "protocol": p, "l": None,
                             "merge": "-", **{k: v for k, v in g.items() if k.startswith(("recall@", "mAP@", "search_ms", "ukbench"))},
                             "n_queries": g["n_queries"]})
        log(f"[{p}] evaluated {len(grid)} configurations")
    return rows


# ------------------------------------------------------------------------------ reporting
def _pct(v):
    return f"{100 * v:.1f}" if isinstance(v, float) else "-"


def markdown_table(rows: list[dict], cols=None) -> str:
    cols = cols or ["method", "features", "protocol", "k", "l", "words_per_tree", "n_words_total", "merge",
                    "recall@1", "recall@5", "recall@10", "mAP@10", "search_ms_p50", "search_ms_p95", "build_s"]
    out = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in rows:
        cells = []
        for c in cols:
            v = r.get(c)
            if c.startswith(("recall@", "mAP@")):
                cells.append(_pct(v))
            elif isinstance(v, float):
                cells.append(f"{v:.2f}")
            else:
                cells.append("-" if v is None else str(v))
        out.append("| " + " | ".join(cells) + " |")
    return "\n".join(out)


def verdict(rows: list[dict], protocol: str, features_label: str) -> list[str]:
    """Honest answer: does a tuned forest (any k, l of the grid) reach flat BoW's Recall@1 with a faster
    search stage?  For each flat comparator: among the forest rows with R@1 >= flat R@1 take the fastest;
    when there is none, show the most accurate forest row."""
    lines = []
    rs = [r for r in rows if r["protocol"] == protocol and r["features"] == features_label]
    forests = [r for r in rs if r["method"] == "DCNN-vForest"]
    for mode in MODES:
        # like with like: BoW-only forest vs flat BoW; hybrid forest vs flat BoW + the same global re-score
        flat_name = "flat BoW"
        flats = {r["words_per_tree"]: r for r in rs if r["method"] == flat_name and r["merge"] == mode}
        if not flats:
            continue
        for w in sorted({r["words_per_tree"] for r in forests}):
            cands = [r for r in forests if r["words_per_tree"] == w and r["merge"] == mode]
            if not cands:
                continue
            total = cands[0]["n_words_total"]
            comps = (("same words per tree", flats.get(min(flats, key=lambda n: abs(n - w)))),
                     ("same total words", flats.get(min(flats, key=lambda n: abs(n - total)))))
            for name, fl in comps:
                ok = [r for r in cands if r["recall@1"] >= fl["recall@1"]]
                best = min(ok, key=lambda r: r["search_ms_p50"]) if ok else max(cands, key=lambda r: r["recall@1"])
                fast = best["search_ms_p50"] < fl["search_ms_p50"]
                yes = bool(ok) and fast
                lines.append(
                    f"- [{protocol}, merge={mode}] {flat_name} {fl['n_words_total']} words ({name} as the forest's "
                    f"W={w}, {total} total): R@1 {_pct(fl['recall@1'])}, search p50 {fl['search_ms_p50']:.1f} ms. "
                    + (f"Fastest forest reaching it: k={best['k']} l={best['l']} R@1 {_pct(best['recall@1'])}, "
                       f"{best['search_ms_p50']:.1f} ms" if ok else
                       f"No forest (k, l) reaches it; best k={best['k']} l={best['l']} R@1 {_pct(best['recall@1'])}, "
                       f"{best['search_ms_p50']:.1f} ms")
                    + f" -> **{'YES' if yes else 'NO'}**" + ("" if yes or not ok else " (accuracy yes, not faster)"))
    return lines


def plots(rows: list[dict], outdir: Path, protocol: str, features_label: str, sweep_words: int) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rs = [r for r in rows if r["protocol"] == protocol and r["features"] == features_label]
    flats = sorted([r for r in rs if r["method"] == "flat BoW" and r["merge"] == BOW_ONLY], key=lambda r: r["words_per_tree"])
    made = []
    # Figs 7-9: construction time, query time, accuracy vs words per tree
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    for ax, key, ylab in zip(axes, ("build_s", "search_ms_p50", "recall@1"),
                             ("construction time [s]", "search time p50 [ms/query]", "Recall@1")):
        fw = [r for r in flats if r["words_per_tree"] <= 1000]
        ax.plot([r["words_per_tree"] for r in fw], [r[key] for r in fw], "o-", label="flat BoW (k=1)")
        for k in sorted({r["k"] for r in rs if r["method"] == "DCNN-vForest"}):
            for l_ in (1, 3):
                sel = sorted([r for r in rs if r["method"] == "DCNN-vForest" and r["k"] == k and r["l"] == l_
                              and r["merge"] == BOW_ONLY], key=lambda r: r["words_per_tree"])
                if sel:
                    ax.plot([r["words_per_tree"] for r in sel], [r[key] for r in sel], "s--",
                            label=f"vForest k={k} l={l_} ({BOW_ONLY}: BoW only)")
        g = [r for r in rs if r["method"].startswith("global")]
        if key == "recall@1" and g:
            ax.axhline(g[0]["recall@1"], color="grey", ls=":", label="global kNN")
        ax.set_xlabel("words per tree")
        ax.set_ylabel(ylab)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle(f"ie_tower ({protocol}) — {features_label}", fontsize=9)
    fig.tight_layout()
    p = outdir / f"eval_words_{protocol}.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    made.append(p.name)
    # Fig 6: accuracy and time vs visited clusters
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.2))
    for k in sorted({r["k"] for r in rs if r["method"] == "DCNN-vForest"}):
        for mode in MODES:
            sel = sorted([r for r in rs if r["method"] == "DCNN-vForest" and r["k"] == k and r["merge"] == mode
                          and r["words_per_tree"] == sweep_words], key=lambda r: r["l"])
            if not sel:
                continue
            x = [100 * r["l"] / k for r in sel]
            axes[0].plot(x, [r["recall@1"] for r in sel], "o-", label=f"k={k} {mode}")
            axes[1].plot(x, [r["search_ms_p50"] for r in sel], "o-", label=f"k={k} {mode}")
    for ax, yl in zip(axes, ("Recall@1", "search time p50 [ms/query]")):
        ax.set_xlabel("visited clusters l / k [%]")
        ax.set_ylabel(yl)
        ax.grid(alpha=0.3)
    flat1k = [r for r in flats if r["words_per_tree"] == sweep_words]
    if flat1k:
        axes[0].axhline(flat1k[0]["recall@1"], color="grey", ls=":", label=f"flat BoW {sweep_words} words")
        axes[1].axhline(flat1k[0]["search_ms_p50"], color="grey", ls=":")
    axes[0].legend(fontsize=7)
    fig.suptitle(f"visited clusters, W={sweep_words} words/tree, ie_tower ({protocol})", fontsize=9)
    fig.tight_layout()
    p = outdir / f"eval_clusters_{protocol}.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    made.append(p.name)
    return made


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results"))
    ap.add_argument("--backbones", default="effnet_gem:compact,vgg16rand_gem:compact,vgg16rand_flatten:paper")
    ap.add_argument("--protocols", default="given,cross-clip")
    ap.add_argument("--words", default="100,256,512,1000")
    ap.add_argument("--ks", default="10,25")
    ap.add_argument("--limit", type=int, default=None, help="at most N queries per protocol (evenly spread)")
    ap.add_argument("--max-train", type=int, default=200_000, help="training descriptors per tree")
    ap.add_argument("--ls", default="1,2,3")
    ap.add_argument("--sweep-words", type=int, default=1000, help="words per tree of the l sweep (Fig. 6)")
    ap.add_argument("--workdir", default="/tmp/vforest_cache/eval_compare", help="bundles and the feature cache")
    ap.add_argument("--from-rows", default=None, help="re-render the summary from a saved eval_compare_rows.json")
    a = ap.parse_args(argv)
    outdir = Path(a.out)
    outdir.mkdir(parents=True, exist_ok=True)
    if a.from_rows:
        rows = json.loads(Path(a.from_rows).read_text())
        protocols = list(dict.fromkeys(r["protocol"] for r in rows))
        main_label = rows[0]["features"]
        n_q = {p: next(r["n_queries"] for r in rows if r["protocol"] == p) for p in protocols}
        return write_summary(rows, outdir, protocols, main_label, n_q, a)
    import eval_common as EC

    protocols = a.protocols.split(",")
    dsp = {p: load_dataset("ie_tower", protocol=p).limit(a.limit) for p in protocols}
    backbones: dict[str, Backbone] = {}
    for spec in a.backbones.split(","):
        bb, preset = spec.split(":")
        path, _ = EC.export(bb)
        backbones[f"{bb}:{preset}"] = Backbone(f"{EC.BACKBONES[bb]['label']} [{preset}]", str(path), preset)
    t0 = time.time()
    workdir = Path(a.workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    rows = run_compare(dsp, backbones, workdir=workdir, words=[int(w) for w in a.words.split(",")],
                       ks=[int(k) for k in a.ks.split(",")], ls=[int(x) for x in a.ls.split(",")],
                       sweep_words=a.sweep_words, max_train=a.max_train, main_features=next(iter(backbones)),
                       feature_cache=EC.CACHE / "features",
                       log=lambda s: print(f"[{time.time() - t0:6.0f}s] {s}", flush=True))
    (outdir / "eval_compare_rows.json").write_text(json.dumps(rows, indent=1))
    main_label = next(iter(backbones.values())).label
    return write_summary(rows, outdir, protocols, main_label, {p: len(d.queries) for p, d in dsp.items()}, a)


def write_summary(rows, outdir: Path, protocols, main_label, n_queries: dict, a) -> int:
    md = ["# DCNN-vForest vs flat BoW vs global kNN on ie_tower", "",
          f"Generated by `python benchmarks/eval_compare.py` ({time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}), "
          f"one run, every row a real bundle built by `vforest.builder.build_bundle` (same RootSIFT, 1,000/image, "
          f"side 640, and CNN features for every build, through the builder's feature cache) and queried by "
          f"`Index.describe` + `Index.search`, every configuration on each query in rotation. "
          f"2 CPU cores, load average {_LOAD_START} at the start and {os.getloadavg()} at the end. "
          f"{n_queries} queries per protocol. Trees: hierarchical k-means on at most "
          f"{a.max_train} descriptors per tree; {f'--limit {a.limit} queries per protocol' if a.limit else 'all queries'}. "
          f"merge={BOW_ONLY}: BoW alone (`global_weight=0`, per-cluster z-scores); merge={SDK_MERGE}: the SDK's "
          f"default merge (per-cluster z-scores of the BoW score plus {DEFAULT_GLOBAL_WEIGHT} x the z-score of the "
          f"global-descriptor cosine, over the candidates).", "",
          "(k, l) are tuned on the same queries that are scored (no held-out split): an optimistic choice "
          "for the forest.", "",
          f"Arguments: `{' '.join(sys.argv[1:])}`", "",
          "Search times are the SDK's search stage (routing + descent + scoring + merge) with the default 64 MB "
          "cluster cache shared by no other configuration; every bundle and merge ran on each query in "
          "rotation, so they saw the same load. The global kNN rows are timed separately.", "",
          "## Verdict", ""]
    for p in protocols:
        md += verdict(rows, p, main_label)
    md += [""]
    for p in protocols:
        md += [f"## Plots ({p})", ""]
        for name in plots(rows, outdir, p, main_label, getattr(a, "sweep_words", 1000)):
            md.append(f"![{name}]({name})")
        md.append("")
    md += ["## All rows", "", markdown_table(rows), ""]
    (outdir / "eval_compare.md").write_text("\n".join(md))
    print("\n".join(md[:40]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
