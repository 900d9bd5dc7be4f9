"""ie_tower walks: each query video held out of the gallery, through the SDK's query path.

    nice -n 10 .venv/bin/python benchmarks/eval_walks.py --bundle /tmp/vforest_cache/i15_ie_levels.vfb \
        [--attach-to /tmp/vforest_cache/i15_ie_base.vfb] [--limit-walks N] [--out benchmarks/results]

The bundle is built from the ie_tower gallery CSV with ``--levels floor,area``
(``vforest eval --dataset ie_tower --write-build-csv g.csv`` writes the floor, area and clip
columns).  ``--attach-to BASE`` instead takes a bundle built from the same gallery without
levels and adds the hierarchy with the builder's own functions (``make_hierarchy`` with the
default transit pattern, then ``calibrate_bundle``: the same steps ``vforest build --levels``
runs after writing), which saves re-extracting 2,373 images on a shared machine.
Results go to ``eval_walks.md`` / ``eval_walks.json`` with the date and the load average.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def attach_levels(base: str, out: str, dataset, *, queries: int, seed: int = 0) -> dict:
    from vforest.builder.hierarchy import DEFAULT_TRANSIT_PATTERN, calibrate_bundle, compile_transit_pattern, make_hierarchy
    from vforest.format import open_bundle, write_bundle

    pattern = compile_transit_pattern(DEFAULT_TRANSIT_PATTERN)
    with open_bundle(base) as b:
        content = b.to_content()
    items = [dataset.gallery[int(j)] for j in dataset.map_bundle_sources([r.source for r in content.images])]
    content.hierarchy = make_hierarchy(dataset.level_names, [it.levels for it in items],
                                       [bool(pattern.search(it.levels[-1])) for it in items],
                                       [it.clip for it in items], [it.source for it in items])
    write_bundle(out, content)
    t0 = time.perf_counter()
    _, rep = calibrate_bundle(out, [it.path for it in items], max_queries=queries, seed=seed)
    rep["seconds"] = time.perf_counter() - t0
    rep["transit_areas"] = sorted({it.levels[-1] for it in items if pattern.search(it.levels[-1])})
    return rep


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bundle", required=True)
    ap.add_argument("--attach-to", default=None, metavar="BASE.vfb")
    ap.add_argument("--calibration-queries", type=int, default=120)
    ap.add_argument("--limit-walks", type=int, default=None)
    ap.add_argument("--visit", type=int, default=None)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results"))
    args = ap.parse_args(argv)

    from vforest.builder.datasets import load_dataset
    from vforest.builder.walk_eval import evaluate_walks, format_walk_table

    ds = load_dataset("ie_tower", protocol="given")
    started = datetime.datetime.now().isoformat(timespec="minutes")
    load_before = os.getloadavg()
    calib = None
    if args.attach_to:
        calib = attach_levels(args.attach_to, args.bundle, ds, queries=args.calibration_queries)
        print("calibration:", json.dumps(calib), flush=True)
    t0 = time.perf_counter()
    res = evaluate_walks(ds, args.bundle, visit=args.visit, limit_walks=args.limit_walks, progress=True)
    res["seconds"] = time.perf_counter() - t0
    res["measured"] = {"started": started, "loadavg_before": load_before, "loadavg_after": os.getloadavg(),
                       "cpu_count": os.cpu_count()}
    res["calibration"] = calib
    table = format_walk_table(res)
    print(table)
    out = Path(args.out)
    (out / "eval_walks.json").write_text(json.dumps(res, indent=2, sort_keys=True))
    (out / "eval_walks.txt").write_text(table + "\n")
    print(f"wrote {out / 'eval_walks.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
