"""Scale: search-stage latency, index size and resident memory of flat BoW vs DCNN-vForest
at n = 2k, 10k, 50k, 100k database images.  SYNTHETIC databases (say so when quoting).

How the synthetic databases are made (same statistics as ie_tower):

* vocabulary trees are real: the builder's trainer for the feature kind (``--features``: hierarchical
  k-means on RootSIFT, or k-majority on ORB bits) on real ie_tower descriptors, W = 1,000 and 10,000 words;
* the number of SIFT descriptors per image is drawn from the real ie_tower per-image counts;
* each descriptor's visual word is drawn from the real ie_tower word-frequency distribution
  of that tree (quantised real gallery descriptors), images independent of each other;
* the index (tf-idf weights, idf, inverted file) is then computed exactly as
  builder.vocabulary.build_cluster_index does, from those word ids;
* queries are real ie_tower query images' descriptors (quantised by the real trees);
* the forest has k = n / 100 clusters capped to [10, 1000] of equal size n / k (a balanced
  decomposition), every cluster with its own inverted file and a copy of the same real tree
  (identical descent cost to a per-cluster tree of the same size);
* each database is written as a real bundle (format writer, the real embedded EfficientNet
  model, random 64-D global descriptors around random centroids) and opened with
  ``vforest.sdk.Index`` with a cache that holds all of it;
* the forests carry the shipped "images" router (format 1.2): the CNN descriptors above and a random 128-D
  aggregate per image (the query's is computed from its real descriptors), "auto" visiting with the
  ``auto_images`` / ``auto_max_visit`` the ie_tower k = 25 build fitted, so routing costs what it costs;
* each query is a ``QueryFeatures`` of a real ie_tower query image's descriptors and a random
  global descriptor, answered by ``Index.search`` (``global_weight=0``: BoW alone), every
  configuration on each query in rotation, after one warm-up pass.

Measured per query (p50/p95 over the queries): the SDK's search stage (routing + descent +
scoring + merge).  Index size = bytes of the arrays a bundle stores for the BoW part (trees,
idf, inverted files, norms; uncompressed).  Resident memory = the decoded index bytes one query
needs (flat: the whole inverted file; forest: the l visited clusters), i.e. what the index's
cluster cache must hold.  Accuracy is NOT measured here.

    python benchmarks/eval_scale.py --out benchmarks/results [--sizes 2000,10000,50000,100000] [--features orb]
        (rootsift writes eval_scale.*, another kind eval_scale_KIND.*)
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from vforest.format.model import ClusterIndex  # noqa: E402


def index_from_words(tree, words: np.ndarray, counts: np.ndarray, image_start: int = 0) -> ClusterIndex:
    """The builder's own tf-idf + CSR inverted file, from word ids (n_desc,) and per-image counts."""
    from vforest.builder.vocabulary import index_from_words as build_index

    return build_index(tree, words, counts, image_start)


def cluster_bytes(cl: ClusterIndex, with_tree: bool = True) -> int:
    b = cl.idf.nbytes + cl.inverted.offsets.nbytes + cl.inverted.images.nbytes + cl.inverted.weights.nbytes \
        + cl.image_norms_l1.nbytes + cl.image_norms_l2.nbytes
    if with_tree:
        b += cl.tree.centres.nbytes + cl.tree.children.nbytes + cl.tree.node_word.nbytes
    return int(b)


def synth(rng, n, counts_pool, p_word):
    counts = rng.choice(counts_pool, size=n).astype(np.int64)
    cdf = np.cumsum(p_word)
    cdf /= cdf[-1]
    words = np.searchsorted(cdf, rng.random(int(counts.sum())), side="right").astype(np.int32)
    return counts, np.minimum(words, len(p_word) - 1)


GLOBAL_DIM = 64  # synthetic global descriptors (routing and the hybrid merge read them)
# "auto" visiting of the synthetic forests: what the ie_tower k=25 build fitted (benchmarks/results/eval_routing.md)
AUTO_IMAGES, AUTO_MAX_VISIT = 4, 4


def local_features_sample(rng, n_gallery: int, n_queries: int, cfg):
    """Local features (``cfg``, a LocalFeatureConfig) of a seeded sample of ie_tower gallery frames and of
    evenly spread query frames, extracted as Index.describe does (sdk.features)."""
    import eval_common as EC
    from vforest.sdk.features import load_image, make_extractor, resize_max_side

    rows = EC.ie_tower_rows()
    gal = [r for r in rows if r["split"] == "gallery"]
    qry = [r for r in rows if r["split"] == "query"]
    ex = make_extractor(cfg)

    def extract(r):
        small, _ = resize_max_side(load_image(EC.data_dir() / r["image_path"]), int(cfg.max_side))
        return ex.extract(small).descriptors

    g = [extract(gal[i]) for i in rng.choice(len(gal), n_gallery, replace=False)]
    q = [extract(qry[i]) for i in np.linspace(0, len(qry) - 1, n_queries).round().astype(int)]
    return g, q


def synthetic_bundle(path: Path, n: int, k: int, tree, p_word, rng, counts_pool, model_path: Path,
                     local_config) -> list[ClusterIndex]:
    """A real bundle on disk: k balanced clusters over the same real tree, synthetic word streams,
    random global descriptors around random centroids, and the real embedded model."""
    from vforest.builder.extract import load_model
    from vforest.format import write_bundle
    from vforest.format.model import (BundleContent, Decomposition, GlobalDescriptorConfig, ImageRecord,
                                      LocalAggregate, Routing)

    onnx_bytes, model = load_model(model_path)
    sizes = np.full(k, n // k)
    sizes[: n - sizes.sum()] += 1
    clusters, start = [], 0
    for c in range(k):
        counts, words = synth(rng, int(sizes[c]), counts_pool, p_word)
        clusters.append(index_from_words(tree, words, counts, start))
        start += int(sizes[c])
    centroids = rng.standard_normal((k, GLOBAL_DIM)).astype(np.float32)
    centroids /= np.linalg.norm(centroids, axis=1, keepdims=True)
    labels = np.repeat(np.arange(k), sizes)
    desc = centroids[labels] + 0.3 * rng.standard_normal((n, GLOBAL_DIM)).astype(np.float32)
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    out_dim = int(model.output_dim)
    content = BundleContent(
        producer="vforest eval_scale (synthetic)", created_unix=0, model=model,
        global_config=GlobalDescriptorConfig(
            preset="compact", distance="l2", l2_normalize=True, dim=GLOBAL_DIM,
            whitening_mean=np.zeros(out_dim, np.float32),
            whitening_matrix=(rng.standard_normal((GLOBAL_DIM, out_dim)) / np.sqrt(out_dim)).astype(np.float32)),
        local_config=local_config,
        decomposition=Decomposition(algorithm="kmeans++", k=k, distance="l2", centroids=centroids,
                                    cluster_sizes=sizes.astype(np.int64), balance=float(n / (k * sizes.max())),
                                    distortion=0.0, seed=0),
        clusters=clusters,
        images=[ImageRecord(image_id=f"s{i:07d}", place=f"p{i // 4}", source=f"s{i:07d}.jpg", cluster=int(labels[i]))
                for i in range(n)],
        image_descriptors=desc.astype(np.float16), onnx_model=onnx_bytes, build_report_json="{}")
    if k > 1:  # the shipped router: clusters of the nearest images by CNN + a (random) 128-D VLAD aggregate
        words, dim = 64, 128
        d_in = local_config.descriptor_dim * (8 if local_config.descriptor_layout == "bits-u8" else 1)  # bits unpacked
        codebook = rng.standard_normal((words, d_in)).astype(np.float32)
        proj = (rng.standard_normal((dim, words * d_in)) / np.sqrt(words * d_in)).astype(np.float32)
        agg = rng.standard_normal((n, dim)).astype(np.float32)
        agg /= np.linalg.norm(agg, axis=1, keepdims=True)
        content.routing = Routing(router="images", aggregate=LocalAggregate(
            kind="vlad", codebook=codebook, projection_mean=np.zeros(words * d_in, np.float32), projection=proj,
            image_descriptors=agg.astype(np.float16)), auto_images=AUTO_IMAGES, auto_max_visit=min(k, AUTO_MAX_VISIT),
            self_check_json="{}")
    write_bundle(path, content, zstd_level=1)
    return clusters


def run(sizes, n_queries=40, seed=0, log=print, workdir: Path = Path("/tmp/vforest_cache/eval_scale"),
        features: str = "rootsift"):
    import eval_common as EC
    from vforest.builder.build import BuildConfig
    from vforest.builder.vocabulary import tree_trainer
    from vforest.sdk import Index, QueryFeatures
    from vforest.sdk.vocabulary import quantize

    workdir = workdir / features
    workdir.mkdir(parents=True, exist_ok=True)
    model_path, _ = EC.export("effnet_gem")
    rng = np.random.default_rng(seed)
    lc = BuildConfig(features=features).local_config()
    train_tree = tree_trainer(lc)
    gal, queries = local_features_sample(rng, n_gallery=420, n_queries=n_queries, cfg=lc)
    counts_pool = np.array([len(d) for d in gal])
    train = np.concatenate(gal[:120])
    sample = np.concatenate(gal[120:])
    trees = {}
    for w, (b, d) in {1000: (10, 3), 10000: (10, 4)}.items():
        t0 = time.perf_counter()
        trees[w] = train_tree(train, b, d, seed=seed, max_train_descriptors=50_000)
        pw = np.bincount(quantize(trees[w], sample), minlength=trees[w].n_words).astype(np.float64) + 0.5
        trees[w] = (trees[w], pw / pw.sum())
        log(f"tree W={w}: {trees[w][0].n_words} words ({time.perf_counter() - t0:.0f} s)")
    rows = []
    for n in sizes:
        k = int(min(1000, max(10, n // 100)))
        configs = [("flat BoW", 1, 10000, 1), ("flat BoW", 1, 1000, 1), ("DCNN-vForest", k, 1000, 1),
                   ("DCNN-vForest", k, 1000, 3), ("DCNN-vForest", k, 1000, "auto")]
        built = {}
        for _, kk, w, _ in configs:
            if (kk, w) not in built:
                tree, pw = trees[w]
                path = workdir / f"n{n}_k{kk}_w{w}.vfb"
                t0 = time.perf_counter()
                clusters = synthetic_bundle(path, n, kk, tree, pw, rng, counts_pool, model_path, lc)
                total = (sum(cluster_bytes(c) for c in clusters) if kk > 1 else cluster_bytes(clusters[0]))
                postings = int(sum(int(c.inverted.offsets[-1]) for c in clusters))
                del clusters
                # a cache that holds the whole index: the comparison is of search work, not of decoding
                index = Index.open(path, cache_bytes=8 << 30)
                built[(kk, w)] = (index, total, postings, time.perf_counter() - t0, path.stat().st_size)
                log(f"n={n} wrote and opened k={kk} W={w} ({path.stat().st_size / 1e6:.0f} MB) "
                    f"in {built[(kk, w)][3]:.1f} s")
        feats = [QueryFeatures(image_bgr=None, global_descriptor=(g / np.linalg.norm(g)).astype(np.float32),
                               keypoints=np.zeros((len(qd), 4), np.float32), descriptors=qd, scale=1.0)
                 for qd, g in zip(queries, rng.standard_normal((len(queries), GLOBAL_DIM)).astype(np.float32))]
        ms = {c: [] for c in configs}
        visited = {c: [] for c in configs}
        resident = {c: [] for c in configs}
        for warm in (True, False):  # a first pass decodes every cluster the queries visit
            for qi, f in enumerate(feats):
                for j in range(len(configs)):  # every configuration on each query, in rotation
                    cfg = configs[(qi + j) % len(configs)]
                    index = built[(cfg[1], cfg[2])][0]
                    res = index.search(f, visit=cfg[3], global_weight=0.0)
                    if not warm:
                        ms[cfg].append(res.timings.search)
                        visited[cfg].append(len(res.clusters_visited))
                        resident[cfg].append(sum(index.bundle.cluster_info(c).decoded_bytes for c in res.clusters_visited))
        for cfg in configs:
            method, kk, w, l = cfg
            _, total, postings, bs, size = built[(kk, w)]
            rows.append(dict(n=n, method=method, k=kk, words_per_tree=w, l=l,
                             search_ms_p50=float(np.percentile(ms[cfg], 50)),
                             search_ms_p95=float(np.percentile(ms[cfg], 95)),
                             index_bytes=int(total), bundle_bytes=int(size),
                             resident_bytes_per_query=int(np.mean(resident[cfg])), synth_build_s=bs, postings=postings,
                             mean_visited=float(np.mean(visited[cfg])),
                             search_ms_mean=float(np.mean(ms[cfg]))))
            log(f"n={n} {method} k={kk} W={w} l={l}: p50 {rows[-1]['search_ms_p50']:.2f} ms, "
                f"index {rows[-1]['index_bytes'] / 1e6:.1f} MB, resident/query {rows[-1]['resident_bytes_per_query'] / 1e6:.1f} MB")
        for index, *_ in built.values():
            index.close()
        del built
    return rows


def plot(rows, out: Path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    keys = sorted({(r["method"], r["words_per_tree"], r["l"]) for r in rows}, key=str)
    for ax, field, yl in zip(axes, ("search_ms_p50", "index_bytes", "resident_bytes_per_query"),
                             ("search stage p50 [ms/query]", "index size [bytes]", "decoded index per query [bytes]")):
        for m, w, l in keys:
            sel = sorted([r for r in rows if (r["method"], r["words_per_tree"], r["l"]) == (m, w, l)],
                         key=lambda r: r["n"])
            lab = f"{m} W={w}" + (f" l={l}, k=n/100" if m != "flat BoW" else "")
            ax.plot([r["n"] for r in sel], [r[field] for r in sel], "o-", label=lab)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("database images n (synthetic, ie_tower statistics)")
        ax.set_ylabel(yl)
        ax.grid(alpha=0.3, which="both")
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results"))
    ap.add_argument("--sizes", default="2000,10000,50000,100000")
    ap.add_argument("--queries", type=int, default=40)
    ap.add_argument("--features", choices=("rootsift", "orb"), default="rootsift",
                    help="local-feature kind of the trees, queries and bundles (default rootsift: eval_scale.*)")
    a = ap.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    stem = "eval_scale" if a.features == "rootsift" else f"eval_scale_{a.features}"
    t0 = time.time()
    rows = run([int(s) for s in a.sizes.split(",")], a.queries, features=a.features,
               log=lambda s: print(f"[{time.time() - t0:6.0f}s] {s}", flush=True))
    (out / f"{stem}_rows.json").write_text(json.dumps(rows, indent=1))
    plot(rows, out / f"{stem}.png")
    md = [f"# Scale: flat BoW vs DCNN-vForest, {a.features} (SYNTHETIC databases with ie_tower statistics)", "",
          f"Generated by `python benchmarks/eval_scale.py --sizes {a.sizes} --features {a.features}` "
          f"({time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}), {a.queries} real ie_tower query images' "
          "descriptors per point, 2 shared CPU cores (noisy). See the script's docstring for how the databases are "
          "synthesised (real trees, real per-image descriptor counts and word frequencies, images independent). "
          "Accuracy is not measured here. Index bytes are uncompressed BoW arrays (trees, idf, inverted files, norms); "
          "resident = decoded index bytes a query needs (the index's cluster cache). Every figure is the SDK's "
          "search stage from `Index.search` on real bundles, configurations interleaved query by query; load "
          f"average {os.getloadavg()[0]:.1f} at the end of the run; BLAS threads "
          f"OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS', 'unset')}.", "",
          f"![scale]({stem}.png)", "",
          "| n | method | k | words/tree | l | search p50 ms | search p95 ms | index MB | resident/query MB | postings |",
          "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        md.append(f"| {r['n']} | {r['method']} | {r['k']} | {r['words_per_tree']} | {r['l']} | "
                  f"{r['search_ms_p50']:.2f} | {r['search_ms_p95']:.2f} | {r['index_bytes'] / 1e6:.1f} | "
                  f"{r['resident_bytes_per_query'] / 1e6:.2f} | {r['postings']} |")
    md += ["", "Forest search stage as a ratio to flat BoW (W = 10^4), same queries, interleaved (p50 / mean):", ""]
    for n in sorted({r["n"] for r in rows}):
        flat = next((r for r in rows if r["n"] == n and r["k"] == 1 and r["words_per_tree"] == 10000), None)
        for r in (r for r in rows if r["n"] == n and r["k"] > 1):
            if flat:
                md.append(f"- n={n}, l={r['l']} (mean {r['mean_visited']:.2f} clusters): flat / forest = "
                          f"{flat['search_ms_p50'] / r['search_ms_p50']:.1f}x p50, {flat['search_ms_mean'] / r['search_ms_mean']:.1f}x mean")
    (out / f"{stem}.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    sys.exit(main())
