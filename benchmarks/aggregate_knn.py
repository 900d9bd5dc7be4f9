"""Does the local aggregate (VLAD) find the right place on its own?  kNN R@1 by aggregate cosine, offline.

For ``ukbench_subset`` and ``vprbench_corridor`` (the loaders of ``builder/datasets.py`` say which images are
the gallery, which are queries and which answers are right): extract local features with the builder's
defaults (640 px, 1000 features), train the aggregate on the gallery (``train_local_aggregate``), describe
every query with the SDK's ``aggregate`` and rank the gallery by cosine (the loader's exclusions applied:
ukbench's query itself).  Rows: the trained aggregate, and the raw VLAD before projection (cosine of
``raw_vlad``) to show what the whitening adds.  No CNN column: the lead compares.

    nice -n 5 .venv/bin/python benchmarks/aggregate_knn.py [--features rootsift,orb] [--seeds 0,1,2]

Writes ``benchmarks/results/aggregate_knn.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from vforest.builder.aggregate import train_local_aggregate
from vforest.builder.datasets import load_dataset
from vforest.builder.extract import FEATURE_DEFAULTS
from vforest.format.model import LocalFeatureConfig
from vforest.sdk.aggregate import aggregate, raw_vlad
from vforest.sdk.features import load_image, make_extractor

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
DATASETS = ("ukbench_subset", "vprbench_corridor")


def feature_config(kind: str) -> LocalFeatureConfig:
    d = FEATURE_DEFAULTS[kind]
    if kind == "rootsift":
        return LocalFeatureConfig(kind="sift", rootsift=True, max_features=d["max_features"], max_side=d["max_side"])
    return LocalFeatureConfig(kind="orb", rootsift=False, descriptor_dim=32, descriptor_layout="bits-u8",
                              max_features=d["max_features"], max_side=d["max_side"])


def recall_at(ds, sims: np.ndarray, ks=(1, 5)) -> dict:
    """R@k of a (n_queries, n_gallery) similarity matrix under the dataset's relevance and exclusions."""
    hits = {k: 0 for k in ks}
    for qi, q in enumerate(ds.queries):
        s = sims[qi].astype(np.float64).copy()
        s[ds.excluded(q)] = -np.inf
        order = np.argsort(-s, kind="stable")
        right = set(ds.relevant(q))
        for k in ks:
            hits[k] += bool(right.intersection(order[:k].tolist()))
    return {f"R@{k}": round(hits[k] / len(ds.queries), 4) for k in ks}


def cosine(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a = a / np.maximum(np.linalg.norm(a, axis=1, keepdims=True), 1e-12)
    b = b / np.maximum(np.linalg.norm(b, axis=1, keepdims=True), 1e-12)
    return a @ b.T


def run(name: str, kind: str, seeds: list[int]) -> list[dict]:
    """One row per seed (the codebook's and the projection's); features are extracted once."""
    ds = load_dataset(name)
    cfg = feature_config(kind)
    ex = make_extractor(cfg)
    cache: dict[str, np.ndarray] = {}
    t0 = time.process_time()
    for it in list(ds.gallery) + list(ds.queries):
        if it.path not in cache:
            cache[it.path] = ex.extract(load_image(it.path)).descriptors
    t_extract = time.process_time() - t0
    gal = [cache[g.path] for g in ds.gallery]
    qry = [cache[q.path] for q in ds.queries]
    counts = np.array([len(d) for d in gal + qry])
    rows = []
    for seed in seeds:
        t0 = time.process_time()
        notes: list = []
        agg = train_local_aggregate(gal, cfg.descriptor_layout, seed=seed, notes=notes)
        t_train = time.process_time() - t0
        qd = np.stack([aggregate(agg, d, cfg.descriptor_layout) for d in qry])
        gd = agg.image_descriptors.astype(np.float32)
        raw_g = np.stack([raw_vlad(agg.codebook, d, cfg.descriptor_layout) for d in gal])
        raw_q = np.stack([raw_vlad(agg.codebook, d, cfg.descriptor_layout) for d in qry])
        rows.append({
            "dataset": name, "features": kind, "seed": seed, "n_gallery": len(gal), "n_queries": len(qry),
            "descriptors_per_image": {"median": float(np.median(counts)), "min": int(counts.min()),
                                      "zero": int((counts == 0).sum())},
            "n_words": int(agg.codebook.shape[0]), "dim": agg.dim, "notes": notes,
            "aggregate": recall_at(ds, cosine(qd, gd)),
            "raw_vlad_unprojected": recall_at(ds, cosine(raw_q, raw_g)),
            "cpu_s": {"extract": round(t_extract, 1), "train": round(t_train, 1)},
        })
    return rows


def summary(rows: list[dict]) -> list[dict]:
    """Mean and range of R@1 over seeds, per dataset and feature kind."""
    out = []
    for key in dict.fromkeys((r["dataset"], r["features"]) for r in rows):
        rs = [r for r in rows if (r["dataset"], r["features"]) == key]
        row = {"dataset": key[0], "features": key[1], "seeds": len(rs)}
        for col in ("aggregate", "raw_vlad_unprojected"):
            v = np.array([r[col]["R@1"] for r in rs])
            row[col + "_R@1"] = {"mean": round(float(v.mean()), 4), "min": float(v.min()), "max": float(v.max())}
        out.append(row)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--features", default="rootsift", help="comma-separated: rootsift, orb")
    ap.add_argument("--seeds", default="0,1,2", help="comma-separated training seeds")
    ap.add_argument("--out", default=str(RESULTS / "aggregate_knn.json"))
    args = ap.parse_args()
    load0 = os.getloadavg()
    rows = []
    seeds = [int(v) for v in args.seeds.split(",")]
    for kind in args.features.split(","):
        for name in DATASETS:
            for row in run(name, kind.strip(), seeds):
                rows.append(row)
                print(json.dumps(row), flush=True)
    out = {
        "date": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "load_average_start": [round(x, 2) for x in load0],
        "load_average_end": [round(x, 2) for x in os.getloadavg()],
        "numpy": np.__version__,
        "seeds": seeds,
        "method": "kNN by cosine of the trained aggregate (64 words, <= 128-D, whitened) vs raw VLAD; R@k per the "
                  "dataset loader's relevance; aggregate trained on the gallery only",
        "summary": summary(rows),
        "rows": rows,
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=2) + "\n")


if __name__ == "__main__":
    main()
