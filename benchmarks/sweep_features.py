"""Local-feature settings against Recall@1 on ie_tower (given split), flat bag of words.

    nice -n 10 python benchmarks/sweep_features.py [--gallery-stride 3 --query-stride 3] [--only orb]

For every setting (kind, image side, number of features, detector settings) the gallery and
query images are described with the SDK's own extractor (:func:`vforest.sdk.features.make_extractor`),
one flat vocabulary tree (B = 10, L = 4 unless the row says otherwise) is trained with the
builder's trainer for that kind, the gallery is indexed (tf-idf, inverted file) and every query is
answered by its best-scoring gallery image (L1 score, no CNN, no routing): R@1 is then a property
of the local features alone.  Extraction time per image (median) is measured on the same pass.
Features are cached per setting under ``--cache`` (``/tmp/vforest_cache/i14/sweep``).

Writes ``benchmarks/results/sweep_features.json`` and ``.md`` (with date and load average).
"""

from __future__ import annotations

import argparse
import csv
import datetime as dt
import hashlib
import json
import os
import sys
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_DATA = Path(os.environ.get("VFOREST_DATA", ROOT.parent / "shared" / "datasets")) / "ie_tower"

# one-at-a-time around each kind's base setting
BASE = {"rootsift": dict(max_side=640, max_features=1000),
        "orb": dict(max_side=640, max_features=1000, orb_scale_factor=1.2, orb_n_levels=8, orb_fast_threshold=20)}
ROWS = [
    ("orb", {}), ("orb", {"max_features": 500}), ("orb", {"max_features": 2000}), ("rootsift", {}),
    ("orb", {"max_side": 480}), ("rootsift", {"max_side": 480}), ("rootsift", {"max_features": 500}),
    ("orb", {"orb_fast_threshold": 10}), ("orb", {"orb_n_levels": 4}), ("orb", {"max_side": 960}),
    ("orb", {"depth": 5}),
]


def read_split(data: Path):
    gallery, queries = [], []
    with open(data / "data" / "metadata" / "dataset.csv", newline="") as fh:
        for r in csv.DictReader(fh):
            item = (r["image_path"].strip(), f"{r['label'].strip()}/{r['area'].strip()}")
            (queries if r["split"].strip() == "query" else gallery).append(item)
    return data / "data", gallery, queries


def local_config(kind: str, over: dict):
    from vforest.builder.build import BuildConfig

    s = {**BASE[kind], **{k: v for k, v in over.items() if k != "depth"}}
    return BuildConfig(features=kind, **s).local_config()


def extract(lc, root: Path, items, cache: Path):
    """Descriptors of every item (cached per local config); returns (list of arrays, median ms)."""
    from vforest.sdk.features import load_image, make_extractor

    key = hashlib.sha1(json.dumps([vars(lc), [s for s, _ in items]], sort_keys=True).encode()).hexdigest()[:16]
    path = cache / f"{lc.kind}_{key}.npz"
    if path.is_file():
        z = np.load(path)
        counts = z["counts"]
        return np.split(z["desc"], np.cumsum(counts)[:-1]), float(z["ms"])
    ex = make_extractor(lc)
    out, ms = [], []
    for src, _ in items:
        bgr = load_image(root / src)
        t0 = time.perf_counter()
        out.append(ex.extract(bgr).descriptors)
        ms.append((time.perf_counter() - t0) * 1000.0)
    counts = np.array([d.shape[0] for d in out])
    cache.mkdir(parents=True, exist_ok=True)
    np.savez(path, desc=np.concatenate(out), counts=counts, ms=np.median(ms))
    return out, float(np.median(ms))


def recall_flat(lc, gdesc, gplaces, qdesc, qplaces, depth: int, seed: int = 0):
    from vforest.builder.vocabulary import index_from_words, tree_trainer
    from vforest.sdk.vocabulary import bow_vector, prepare_tree, quantize, score_cluster

    t0 = time.perf_counter()
    tree = tree_trainer(lc)(np.concatenate([d for d in gdesc if d.shape[0]]), 10, depth, seed=seed)
    train_s = time.perf_counter() - t0
    pt = prepare_tree(tree)
    counts = np.array([d.shape[0] for d in gdesc])
    allg = np.concatenate(gdesc)
    cl = index_from_words(tree, quantize(pt, allg), counts, 0)
    correct, qms = 0, []
    for d, place in zip(qdesc, qplaces):
        if d.shape[0] == 0:
            continue
        t1 = time.perf_counter()
        wid, wts = bow_vector(quantize(pt, d), cl.idf)
        qms.append((time.perf_counter() - t1) * 1000.0)
        loc, sc = score_cluster(cl, wid, wts)
        if loc.size and gplaces[int(loc[np.argmax(sc)])] == place:
            correct += 1
    return correct / len(qdesc), train_s, float(np.median(qms)), int(tree.n_words)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA)
    ap.add_argument("--gallery-stride", type=int, default=3)
    ap.add_argument("--query-stride", type=int, default=3)
    ap.add_argument("--only", choices=("rootsift", "orb"), default=None)
    ap.add_argument("--cache", type=Path, default=Path("/tmp/vforest_cache/i14/sweep"))
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "sweep_features")
    ap.add_argument("--resume", type=Path, default=None, help="JSON lines of rows already measured (skipped)")
    args = ap.parse_args(argv)
    cv2.setNumThreads(1)
    root, gallery, queries = read_split(args.data)
    gallery, queries = gallery[::args.gallery_stride], queries[::args.query_stride]
    started = dt.datetime.now().isoformat(timespec="seconds")
    load0 = os.getloadavg()
    rows = []
    if args.resume is not None:  # rows measured by an interrupted run (its printed JSON lines)
        rows = [json.loads(line) for line in args.resume.read_text().splitlines() if line.startswith("{")]
    done = {(r["kind"], json.dumps(r["changed"], sort_keys=True)) for r in rows}
    for kind, over in ROWS:
        if args.only and kind != args.only:
            continue
        if (kind, json.dumps(over or "base", sort_keys=True)) in done:
            continue
        lc = local_config(kind, over)
        depth = int(over.get("depth", 4))
        gdesc, gms = extract(lc, root, gallery, args.cache)
        qdesc, qms = extract(lc, root, queries, args.cache)
        r1, train_s, desc_ms, words = recall_flat(lc, gdesc, [p for _, p in gallery], qdesc, [p for _, p in queries], depth)
        row = {"kind": kind, "changed": over or "base", "max_side": lc.max_side, "max_features": lc.max_features,
               **({"scale_factor": lc.orb_scale_factor, "n_levels": lc.orb_n_levels, "fast_threshold": lc.orb_fast_threshold}
                  if kind == "orb" else {}),
               "depth": depth, "words": words, "recall_at_1": round(r1, 4),
               "features_per_image_median": float(np.median([d.shape[0] for d in gdesc])),
               "extract_ms_median": round((gms * len(gallery) + qms * len(queries)) / (len(gallery) + len(queries)), 2),
               "train_s": round(train_s, 1), "descent_bow_ms_median": round(desc_ms, 3), "loadavg": os.getloadavg()}
        rows.append(row)
        print(json.dumps(row), flush=True)
        write(args, rows, started, load0, len(gallery), len(queries))
    write(args, rows, started, load0, len(gallery), len(queries))
    print(f"wrote {args.out}.json/.md")
    return 0


def write(args, rows, started, load0, n_gallery, n_queries) -> None:
    result = {"benchmark": "sweep_features", "started": started, "finished": dt.datetime.now().isoformat(timespec="seconds"),
              "loadavg_start": load0, "loadavg_end": os.getloadavg(), "cpus": os.cpu_count(),
              "gallery": n_gallery, "queries": n_queries, "gallery_stride": args.gallery_stride,
              "query_stride": args.query_stride, "metric": "flat BoW R@1 (top gallery image's place), L1 score, B=10",
              "rows": rows}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".json").write_text(json.dumps(result, indent=2) + "\n")
    lines = [f"# Local-feature settings vs R@1 (ie_tower given split, flat BoW)", "",
             f"Measured {started} .. {result['finished']}, load average {load0[0]:.1f} -> {result['loadavg_end'][0]:.1f} "
             f"on {os.cpu_count()} shared cores; gallery every {args.gallery_stride}th image ({n_gallery}), every "
             f"{args.query_stride}th query ({n_queries}).  Extraction ms are single-threaded medians under that load.", "",
             "| kind | changed | side | features | words | R@1 | feats/img | extract ms | train s | descent+BoW ms |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        ch = "base" if r["changed"] == "base" else ", ".join(f"{k}={v}" for k, v in r["changed"].items())
        lines.append(f"| {r['kind']} | {ch} | {r['max_side']} | {r['max_features']} | {r['words']} | {r['recall_at_1']:.3f} | "
                     f"{r['features_per_image_median']:.0f} | {r['extract_ms_median']:.1f} | {r['train_s']:.1f} | {r['descent_bow_ms_median']:.2f} |")
    args.out.with_suffix(".md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    sys.exit(main())
