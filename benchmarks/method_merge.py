"""How the merge weight and the number of visited clusters change accuracy, reach and search time
(ie_tower, given and cross-clip), through the shipped query path.

Two real bundles of the ie_tower gallery, built by ``vforest.builder.build_bundle`` with the SDK's
defaults (EfficientNet-Lite0 int8, compact preset, RootSIFT 1,000 at 640 px, 10^4 words per tree):
flat BoW (k = 1) and DCNN-vForest (k = 25).  Every query is described once per bundle
(``Index.describe``) and searched (``Index.search``) with every ``visit`` l and ``global_weight``
w of the grid, in an order rotated query by query, so the search-stage timings of all rows saw
the same machine load.  ``global_weight = 0`` is BoW alone (per-cluster z-scores); the SDK's
default is 0.75.

    python benchmarks/eval_common.py effnet_gem         # the int8 model (cached)
    python benchmarks/method_merge.py [--limit N]        # writes method_merge.{json,md}
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import eval_common as EC  # noqa: E402
from eval_compare import Backbone, build  # noqa: E402

from vforest.builder.datasets import load_dataset  # noqa: E402
from vforest.builder.evaluation import evaluate_searches  # noqa: E402
from vforest.sdk.scoring import DEFAULT_GLOBAL_WEIGHT  # noqa: E402

L_VALUES = (1, 2, 3, 5, 10, 25)
WEIGHTS = (0.0, 0.25, 0.5, 0.75, 1.0, 2.0)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results"))
    ap.add_argument("--workdir", default="/tmp/vforest_cache/method_merge")
    ap.add_argument("--k", type=int, default=25)
    ap.add_argument("--limit", type=int, default=None, help="at most N queries (evenly spread)")
    ap.add_argument("--protocols", default="given,cross-clip")
    a = ap.parse_args(argv)
    load0, t0 = os.getloadavg(), time.time()
    workdir = Path(a.workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    model, _ = EC.export("effnet_gem")
    bb = Backbone("EfficientNet-Lite0 ImageNet GeM int8", str(model), "compact")
    dsp = {p: load_dataset("ie_tower", protocol=p).limit(a.limit) for p in a.protocols.split(",")}
    gallery = next(iter(dsp.values()))
    log = lambda s: print(f"[{time.time() - t0:6.0f}s] {s}", flush=True)  # noqa: E731
    flat = build(gallery, bb, 1, 10000, workdir, max_train=200_000, local=None, feature_cache=EC.CACHE / "features", log=log)
    forest = build(gallery, bb, a.k, 10000, workdir, max_train=200_000, local=None, feature_cache=EC.CACHE / "features", log=log)
    grid = [(flat, 1, w) for w in WEIGHTS] + [(forest, l, w) for l in L_VALUES if l <= forest.k for w in WEIGHTS]
    describe_cache: dict = {}
    rows = []
    for proto, ds in dsp.items():
        res = evaluate_searches(ds, [(b.path, {"visit": l, "global_weight": w}) for b, l, w in grid],
                                describe_cache=describe_cache, top_k=10)
        flat_p50 = {w: r["latency_ms"]["search"]["p50"] for (b, l, w), r in zip(grid, res) if b is flat}
        for (b, l, w), r in zip(grid, res):
            s = r["latency_ms"]["search"]
            rows.append({"protocol": proto, "bundle": "flat" if b is flat else f"forest k={b.k}", "k": b.k, "l": l,
                         "global_weight": w, "recall@1": r["recall@1"], "recall@5": r["recall@5"],
                         "reach": r["query"]["reach"], "search_ms_p50": s["p50"], "search_ms_p95": s["p95"],
                         "search_vs_flat_p50": s["p50"] / flat_p50[w], "n_queries": r["n_queries"]})
        log(f"[{proto}] {len(grid)} configurations")
    meta = {"measured": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "load_start": load0,
            "load_end": os.getloadavg(), "argv": sys.argv[1:], "bundles": {"flat": vars(flat), "forest": vars(forest)},
            "default_global_weight": DEFAULT_GLOBAL_WEIGHT}
    out = Path(a.out)
    (out / "method_merge.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))
    (out / "method_merge.md").write_text(report(rows, meta))
    print(report(rows, meta))
    return 0


def report(rows: list[dict], meta: dict) -> str:
    md = ["# Merge weight and visited clusters (ie_tower), through `Index.search`", "",
          f"`python benchmarks/method_merge.py {' '.join(meta['argv'])}`, measured {meta['measured']} on the "
          f"2-core machine, load average {meta['load_start'][0]:.1f} at the start and {meta['load_end'][0]:.1f} at "
          f"the end (other jobs shared the cores). Bundles: flat {meta['bundles']['flat']['n_words_total']} words; "
          f"forest k={meta['bundles']['forest']['k']}, {meta['bundles']['forest']['n_words_total']} words in all. "
          f"Every row ran on each query in rotation, so `search vs flat` compares like with like "
          f"(the search stage: routing + descent + scoring + merge; flat row at the same weight). "
          f"reach = share of queries with a correct answer in a visited cluster.", ""]
    for proto in dict.fromkeys(r["protocol"] for r in rows):
        rs = [r for r in rows if r["protocol"] == proto]
        md += [f"## {proto} ({rs[0]['n_queries']} queries): Recall@1 by global weight w", "",
               "| bundle | l | reach | " + " | ".join(f"w={w:g}" for w in WEIGHTS) + " | search p50 ms (w=0.75) | vs flat |",
               "|---|---|---|" + "---|" * len(WEIGHTS) + "---|---|"]
        for key in dict.fromkeys((r["bundle"], r["l"]) for r in rs):
            sel = {r["global_weight"]: r for r in rs if (r["bundle"], r["l"]) == key}
            d = sel.get(DEFAULT_GLOBAL_WEIGHT, next(iter(sel.values())))
            md.append(f"| {key[0]} | {key[1]} | {100 * d['reach']:.1f} | "
                      + " | ".join(f"{100 * sel[w]['recall@1']:.1f}" if w in sel else "-" for w in WEIGHTS)
                      + f" | {d['search_ms_p50']:.1f} | {d['search_vs_flat_p50']:.2f}x |")
        md.append("")
    return "\n".join(md) + "\n"


if __name__ == "__main__":
    sys.exit(main())
