"""Scale: search-stage latency, index size and resident memory of flat BoW vs DCNN-vForest
at n = 2k, 10k, 50k, 100k database images.  SYNTHETIC databases (say so when quoting).

How the synthetic databases are made (same statistics as ie_tower):

* vocabulary trees are real: hierarchical k-means (builder.vocabulary.train_vocabulary_tree)
  on real ie_tower RootSIFT descriptors (method engineer's cache), W = 1,000 and 10,000 words;
* the number of SIFT descriptors per image is drawn from the real ie_tower per-image counts;
* each descriptor's visual word is drawn from the real ie_tower word-frequency distribution
  of that tree (quantised real gallery descriptors), images independent of each other;
* the index (tf-idf weights, idf, inverted file) is then computed exactly as
  builder.vocabulary.build_cluster_index does, from those word ids;
* queries are real ie_tower query images' descriptors (quantised by the real trees);
* the forest has k = n / 100 clusters capped to [10, 1000] of equal size n / k (a balanced
  decomposition), every cluster with its own inverted file over the same real tree
  (identical descent cost to a per-cluster tree of the same size); routing is a real
  nearest-centroid search over k random 512-D centroids.

Measured per query (p50/p95 over the queries): search = routing + descent + inverted-file
scoring (sdk.vocabulary.score_cluster) + merge (sdk.scoring.hybrid_merge, BoW-only
"query_z").  Index size = bytes of the arrays a bundle stores for the BoW part
(trees, idf, inverted files, norms; uncompressed).  Resident memory = the decoded index
bytes one query needs (flat: the whole inverted file; forest: the l visited clusters),
i.e. what the bundle reader's decoded-cluster cache must hold, plus the measured RSS
growth of this process while building the flat index.  Accuracy is NOT measured here.

    python benchmarks/eval_scale.py --out benchmarks/results [--sizes 2000,10000,50000,100000]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from vforest.format.model import ClusterIndex  # noqa: E402


def rss_bytes() -> int:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * 4096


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


def run(sizes, n_queries=40, seed=0, log=print):
    import eval_common as EC
    from vforest.builder.vocabulary import train_vocabulary_tree
    from vforest.sdk.query import ClusterHits
    from vforest.sdk.scoring import hybrid_merge
    from vforest.sdk.vocabulary import bow_vector, quantize, score_cluster

    rng = np.random.default_rng(seed)
    sift = EC.sift_features()
    splits = sift["splits"]
    per = sift["per_image"]
    gal = [per[i] for i in np.flatnonzero(splits == "gallery")]
    qry = [per[i] for i in np.flatnonzero(splits == "query")]
    counts_pool = np.array([len(d) for d in gal])
    train = np.concatenate([gal[i] for i in rng.choice(len(gal), 120, replace=False)])
    sample = np.concatenate([gal[i] for i in rng.choice(len(gal), 300, replace=False)])
    queries = [qry[i] for i in np.linspace(0, len(qry) - 1, n_queries).round().astype(int)]
    del sift, per
    trees = {}
    for w, (b, d) in {1000: (10, 3), 10000: (10, 4)}.items():
        t0 = time.perf_counter()
        trees[w] = train_vocabulary_tree(train, b, d, seed=seed, max_train_descriptors=50_000)
        pw = np.bincount(quantize(trees[w], sample), minlength=trees[w].n_words).astype(np.float64) + 0.5
        trees[w] = (trees[w], pw / pw.sum())
        log(f"tree W={w}: {trees[w][0].n_words} words ({time.perf_counter() - t0:.0f} s)")
    rows = []
    for n in sizes:
        configs = [("flat BoW", 1, 10000, 1), ("flat BoW", 1, 1000, 1)]
        k = int(min(1000, max(10, n // 100)))
        configs += [("DCNN-vForest", k, 1000, 1), ("DCNN-vForest", k, 1000, 3)]
        built = {}
        for method, kk, w, l in configs:
            key = (kk, w)
            if key not in built:
                tree, pw = trees[w]
                rss0 = rss_bytes()
                t0 = time.perf_counter()
                sizes_c = np.full(kk, n // kk)
                sizes_c[: n - sizes_c.sum()] += 1
                clusters, start = [], 0
                for c in range(kk):
                    counts, words = synth(rng, int(sizes_c[c]), counts_pool, pw)
                    clusters.append(index_from_words(tree, words, counts, start))
                    start += int(sizes_c[c])
                centroids = rng.standard_normal((kk, 512)).astype(np.float32)
                built[key] = (clusters, centroids, time.perf_counter() - t0, rss_bytes() - rss0)
                log(f"n={n} built k={kk} W={w} in {built[key][2]:.1f} s")
            clusters, centroids, bs, drss = built[key]
            ms, resident = [], []
            gq = rng.standard_normal(512).astype(np.float32)
            for qd in queries:
                t0 = time.perf_counter()
                d = centroids - gq[None]
                order = np.argsort(np.einsum("ij,ij->i", d, d), kind="stable")[:l]
                per_c = []
                for c in order:
                    cl = clusters[int(c)]
                    wid, wts = bow_vector(quantize(cl.tree, qd), cl.idf)
                    loc, sc = score_cluster(cl, wid, wts)
                    per_c.append(ClusterHits(int(c), cl.image_start + np.asarray(loc, np.int64), np.asarray(sc, np.float64),
                                             int(cl.image_count), np.zeros(0, np.int32), 0))
                hybrid_merge(per_c, gq, np.zeros((0, 512), np.float16), global_weight=0.0)
                ms.append((time.perf_counter() - t0) * 1e3)
                resident.append(sum(cluster_bytes(clusters[int(c)]) for c in order))
            total = sum(cluster_bytes(c, with_tree=False) for c in clusters) + cluster_bytes(clusters[0]) \
                - cluster_bytes(clusters[0], with_tree=False)
            # trees: one per cluster in a real forest
            total_forest = sum(cluster_bytes(c) for c in clusters)
            rows.append(dict(n=n, method=method, k=kk, words_per_tree=w, l=l,
                             search_ms_p50=float(np.percentile(ms, 50)), search_ms_p95=float(np.percentile(ms, 95)),
                             index_bytes=int(total_forest if kk > 1 else total),
                             resident_bytes_per_query=int(np.mean(resident)),
                             build_rss_growth_bytes=int(drss), synth_build_s=bs,
                             postings=int(sum(int(c.inverted.offsets[-1]) for c in clusters))))
            log(f"n={n} {method} k={kk} W={w} l={l}: p50 {rows[-1]['search_ms_p50']:.2f} ms, "
                f"index {rows[-1]['index_bytes'] / 1e6:.1f} MB, resident/query {rows[-1]['resident_bytes_per_query'] / 1e6:.1f} MB")
        del built
    return rows


def plot(rows, out: Path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    keys = sorted({(r["method"], r["words_per_tree"], r["l"]) for r in rows})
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
    a = ap.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    rows = run([int(s) for s in a.sizes.split(",")], a.queries,
               log=lambda s: print(f"[{time.time() - t0:6.0f}s] {s}", flush=True))
    (out / "eval_scale_rows.json").write_text(json.dumps(rows, indent=1))
    plot(rows, out / "eval_scale.png")
    md = ["# Scale: flat BoW vs DCNN-vForest (SYNTHETIC databases with ie_tower statistics)", "",
          f"Generated by `python benchmarks/eval_scale.py --sizes {a.sizes}` "
          f"({time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}), {a.queries} real ie_tower query images' "
          "descriptors per point, 2 shared CPU cores (noisy). See the script's docstring for how the databases are "
          "synthesised (real trees, real per-image descriptor counts and word frequencies, images independent). "
          "Accuracy is not measured here. Index bytes are uncompressed BoW arrays (trees, idf, inverted files, norms); "
          "resident = decoded index bytes a query needs (the bundle reader's decoded-cluster cache).", "",
          "![scale](eval_scale.png)", "",
          "| n | method | k | words/tree | l | search p50 ms | search p95 ms | index MB | resident/query MB | postings |",
          "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        md.append(f"| {r['n']} | {r['method']} | {r['k']} | {r['words_per_tree']} | {r['l']} | "
                  f"{r['search_ms_p50']:.2f} | {r['search_ms_p95']:.2f} | {r['index_bytes'] / 1e6:.1f} | "
                  f"{r['resident_bytes_per_query'] / 1e6:.2f} | {r['postings']} |")
    (out / "eval_scale.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    sys.exit(main())
