"""Global-descriptor-only nearest neighbour on ie_tower for every cached backbone / preset,
on the FULL query sets (given: 504, cross-clip: 260).  Same cached CNN outputs as eval_compare.

    python benchmarks/eval_common.py effnet_gem vgg16rand_gem128 vgg16rand_flatten128
    python benchmarks/eval_backbones.py --out benchmarks/results

Presets: compact = GeM (+ PCA-whitening learned on the gallery, L2) [builder.globaldesc];
paper = raw pool5 flatten, L1, no whitening.  VGG16 rows are RANDOM-INIT (seed 0) networks.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import eval_common as EC  # noqa: E402

from vforest.builder.datasets import load_dataset  # noqa: E402
from vforest.builder.evaluation import score_rankings  # noqa: E402
from vforest.builder.globaldesc import apply_global_config, learn_global_config  # noqa: E402
from vforest.sdk.routing import distances_to, nearest_first  # noqa: E402


def finalise_global(raw_gal, raw_qry, preset: str):
    """The builder's global-descriptor config, learned on the gallery only, applied as the SDK does."""
    cfg = learn_global_config(raw_gal, None, preset)
    return apply_global_config(raw_gal, cfg), apply_global_config(raw_qry, cfg), cfg.distance


def eval_global(ds, gal, qry, distance: str, top_k: int = 10) -> dict:
    """Exhaustive kNN with the routing distance of sdk/routing.py."""
    import numpy as np

    rankings, full, ms = [], [], []
    for qi, q in enumerate(ds.queries):
        t0 = time.perf_counter()
        order = nearest_first(distances_to(qry[qi][None], gal, distance)[0])
        ms.append((time.perf_counter() - t0) * 1e3)
        ex = set(ds.excluded(q))
        rankings.append([int(i) for i in order[: top_k + len(ex)] if int(i) not in ex][:top_k])
        full.append([int(i) for i in order[:top_k]])  # the query's own image allowed: the standard UKBench score
    out = score_rankings(ds, rankings, top_k=top_k, group_rankings=full)
    out.update(search_ms_p50=float(np.percentile(ms, 50)), search_ms_p95=float(np.percentile(ms, 95)))
    return out

SPECS = [("effnet_gem", "compact"), ("effnet_gem", "raw-l2"), ("vgg16rand_gem128", "compact"),
         ("vgg16rand_gem128", "raw-l2"), ("vgg16rand_flatten128", "paper"), ("vgg16rand_gem", "compact"),
         ("vgg16rand_flatten", "paper")]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results"))
    a = ap.parse_args(argv)
    import numpy as np

    Path(a.out).mkdir(parents=True, exist_ok=True)

    rows_csv = EC.ie_tower_rows()
    row_of = {r["image_path"]: i for i, r in enumerate(rows_csv)}
    out = []
    for bb, preset in SPECS:
        if not (EC.CACHE / f"eval_cnn_{bb}.npy").exists():
            continue
        raw = EC.cnn_features(bb)
        for proto in ("given", "cross-clip"):
            ds = load_dataset("ie_tower", protocol=proto)
            gi = np.array([row_of[g.source] for g in ds.gallery])
            qi = np.array([row_of[q.source] for q in ds.queries])
            if preset == "raw-l2":  # GeM, L2-normalised, no whitening
                g, q = raw[gi], raw[qi]
                g = g / np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-12)
                q = q / np.maximum(np.linalg.norm(q, axis=1, keepdims=True), 1e-12)
                dist = "l2"
            else:
                g, q, dist = finalise_global(raw[gi], raw[qi], preset)
            res = eval_global(ds, g, q, dist)
            out.append(dict(backbone=EC.BACKBONES[bb]["label"], preset=preset, protocol=proto, dim=int(g.shape[1]),
                            **{k: v for k, v in res.items() if k.startswith(("recall@", "mAP@", "search_ms"))},
                            chance_r1=res["chance"]["recall@1"], n_queries=res["n_queries"]))
            print(out[-1], flush=True)
    md = ["# Global-descriptor-only nearest neighbour on ie_tower (full query sets)", "",
          f"`python benchmarks/eval_backbones.py` ({time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}). "
          "Exhaustive search over the 2,373 gallery descriptors. VGG16 rows use RANDOM-INIT weights (seed 0), "
          "labelled as such; 128 px rows are what fitted the shared machine (224 px is the documented full run).",
          "", "| backbone | preset | protocol | dim | queries | R@1 | R@5 | R@10 | mAP@10 | chance R@1 | search p50 ms |",
          "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in out:
        md.append(f"| {r['backbone']} | {r['preset']} | {r['protocol']} | {r['dim']} | {r['n_queries']} | "
                  f"{100 * r['recall@1']:.1f} | {100 * r['recall@5']:.1f} | {100 * r['recall@10']:.1f} | "
                  f"{100 * r['mAP@10']:.1f} | {100 * r['chance_r1']:.1f} | {r['search_ms_p50']:.2f} |")
    Path(a.out, "eval_backbones.md").write_text("\n".join(md) + "\n")
    Path(a.out, "eval_backbones_rows.json").write_text(json.dumps(out, indent=1))
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    sys.exit(main())
