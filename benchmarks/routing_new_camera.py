"""Routing when the camera changes: ie_tower's given-split queries re-rendered as if by another camera.

Each query is degraded the same way (a stand-in for a cheaper phone, not a real second camera):
a 10 % centre crop (another field of view), downscaled to 40 % and back (softer optics), a warm colour cast
(blue x 0.7, red x 1.2), gamma 0.6, and JPEG quality 25.  The gallery is unchanged.  Then, through the SDK
(the bundles of ``eval_routing.py``, queries described by ``Index.describe``):

* reach@l of the four routers of ``eval_routing.reach_curves`` (centroid, images by CNN, by aggregate, fused);
* R@1 of flat BoW (BoW alone, and with the CNN: the SDK's merge) and of the forest at visit 1 and "auto",
  interleaved query by query, verification on.

    python benchmarks/routing_new_camera.py --out benchmarks/results    # after eval_routing.py built its bundles
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as dt
import json
import os
import sys
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from eval_routing import ROUTERS, reach_curves  # noqa: E402
from vforest.builder.datasets import load_dataset  # noqa: E402
from vforest.builder.evaluation import evaluate_searches  # noqa: E402


def other_camera(bgr: np.ndarray) -> np.ndarray:
    h, w = bgr.shape[:2]
    y, x = int(0.05 * h), int(0.05 * w)
    img = bgr[y:h - y, x:w - x]
    small = cv2.resize(img, None, fx=0.4, fy=0.4, interpolation=cv2.INTER_AREA)
    img = cv2.resize(small, (img.shape[1], img.shape[0]), interpolation=cv2.INTER_LINEAR).astype(np.float32)
    img[..., 0] *= 0.7
    img[..., 2] *= 1.2
    img = 255.0 * (np.clip(img, 0, 255) / 255.0) ** 0.6
    ok, jpg = cv2.imencode(".jpg", img.astype(np.uint8), [cv2.IMWRITE_JPEG_QUALITY, 25])
    return cv2.imdecode(jpg, cv2.IMREAD_COLOR)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results")
    ap.add_argument("--workdir", type=Path, default=Path("/tmp/vforest_cache/eval_routing"))
    args = ap.parse_args()
    started = dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds")
    load0 = [round(v, 2) for v in os.getloadavg()]
    ds = load_dataset("ie_tower", os.environ.get("VFOREST_DATA", str(ROOT.parent / "shared" / "datasets")), protocol="given")
    qdir = args.workdir / "other_camera"
    qdir.mkdir(parents=True, exist_ok=True)
    queries = []
    for q in ds.queries:
        out = qdir / (q.source.replace("/", "__"))
        if not out.exists():
            cv2.imwrite(str(out), other_camera(cv2.imread(q.path)))
        queries.append(dataclasses.replace(q, path=str(out)))
    ds = dataclasses.replace(ds, queries=queries)
    flat, forest = str(args.workdir / "ie_tower_k1.vfb"), str(args.workdir / "ie_tower_k25.vfb")
    cache: dict = {}
    curves = reach_curves(ds, forest, cache)
    runs = [(flat, {"global_weight": 0.0}), (flat, {}), (forest, {"visit": 1}), (forest, {"visit": "auto"})]
    names = ["flat, BoW alone", "flat, BoW + CNN (SDK merge)", "forest, visit 1", "forest, auto"]
    res = evaluate_searches(ds, runs, top_k=10, describe_cache=cache, cache_bytes=256 << 20)
    rows = [{"config": n, "recall@1": r["recall@1"], "reach": r["query"]["reach"],
             "mean_visited": r["query"]["mean_clusters_visited"], "n_queries": r["n_queries"]} for n, r in zip(names, res)]
    meta = {"started": started, "finished": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
            "load_start": load0, "load_end": [round(v, 2) for v in os.getloadavg()]}
    (args.out / "routing_new_camera.json").write_text(json.dumps({**meta, "reach": curves, "rows": rows}, indent=1) + "\n")
    L = ["# Routing when the camera changes (benchmarks/routing_new_camera.py)", "",
         f"- {meta['started']} .. {meta['finished']}, load {load0} .. {meta['load_end']} (2 shared cores)",
         "- ie_tower given split, 504 queries re-rendered by a fixed degradation standing in for another camera "
         "(crop, blur, colour cast, gamma, JPEG 25; see the script); gallery unchanged; bundles of eval_routing.py", "",
         "| router | reach@1 | reach@2 | reach@3 |", "|---|---:|---:|---:|"]
    for name in ROUTERS:
        if name in curves:
            c = curves[name]
            L.append(f"| {name} | {100 * c[0]:.1f} | {100 * c[1]:.1f} | {100 * c[2]:.1f} |")
    L += ["", "| configuration | R@1 | reach | mean clusters visited |", "|---|---:|---:|---:|"]
    for r in rows:
        L.append(f"| {r['config']} | {100 * r['recall@1']:.1f} | {100 * r['reach']:.1f} | {r['mean_visited']:.2f} |")
    (args.out / "routing_new_camera.md").write_text("\n".join(L) + "\n")
    print("\n".join(L))


if __name__ == "__main__":
    main()
