"""The SDK's cluster-cache layout against the one before a change, under the default 64 MB cluster cache.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/bench_cache_layout.py ORB_FOREST.vfb [--before tree-ids|postings]

Two indexes on one ORB forest bundle: the shipped one and one whose cache widens what a change narrowed, counting the
extra bytes against the same cap:

* ``tree-ids``: the binary descent tables' child ids and rows back to int64 (int32 since 2026-12-20);
* ``postings``: the inverted files' offsets back to int64 and image slots to uint32, members and guests (int32 and
  uint16 since 2026-12-21).

Every ie_tower query is described once and searched by both, the order alternating query by query. Reports the
descent and search-stage p50 / p95, the end-to-end search result's agreement, and the cache's misses, hits and entries.
Writes ``benchmarks/results/tree_ids.{json,md}`` or ``postings_narrow.{json,md}`` with the date and the load average.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import datetime as dt
import json
import os
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("VFOREST_DATA", ROOT.parent / "shared" / "datasets")) / "ie_tower" / "data"


def _wide_postings(inv):
    return dataclasses.replace(inv, offsets=inv.offsets.astype(np.int64), images=inv.images.astype(np.uint32))


def wide_cache(bundle, cap: int, before: str):
    """The SDK's cluster cache, but with the layout before the change ``before`` (see the module docstring)."""
    import vforest.sdk.index as I

    class Wide(I._ClusterCache):
        def _prepare(self, cl):
            cl = super()._prepare(cl)
            if before == "postings":
                g = cl.guests
                return dataclasses.replace(cl, inverted=_wide_postings(cl.inverted), guests=None if g is None else
                                           dataclasses.replace(g, inverted=_wide_postings(g.inverted)))
            t = cl.tree
            t.ch, t.row = t.ch.astype(np.int64), t.row.astype(np.int64)
            t.nbytes = int(sum(a.nbytes for a in (t.blocks, t.ch, t.row, t.node_word, t.is_leaf)))
            return cl

    return Wide(bundle, cap)


LAYOUTS = {"tree-ids": ("int32 (shipped)", "int64 (before)", "tree_ids", "Binary descent tables: int32 against int64 node ids"),
           "postings": ("int32 / uint16 (shipped)", "int64 / uint32 (before)", "postings_narrow",
                        "Cached postings: int32 offsets and uint16 image slots against int64 / uint32")}


def main(argv=None) -> int:
    from vforest.sdk import Index

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("bundle", help="an ORB forest bundle of the ie_tower gallery")
    ap.add_argument("--queries", type=int, default=504)
    ap.add_argument("--cache-mb", type=int, default=64)
    ap.add_argument("--before", choices=sorted(LAYOUTS), default="tree-ids", help="the change to compare against")
    ap.add_argument("--out", type=Path, default=None, help="default benchmarks/results/tree_ids or postings_narrow")
    args = ap.parse_args(argv)
    shipped_name, before_name, out_name, title = LAYOUTS[args.before]
    args.out = args.out or ROOT / "benchmarks" / "results" / out_name
    rows = list(csv.DictReader(open(DATA / "metadata" / "dataset.csv", newline="")))
    queries = [r["image_path"] for r in rows if r["split"].strip() == "query"][: args.queries]
    started, load0 = dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"), os.getloadavg()
    shipped = Index.open(args.bundle, threads=2, cache_bytes=args.cache_mb << 20)
    if shipped.bundle.local_config.descriptor_layout != "bits-u8":
        sys.exit("not an ORB bundle: its trees are not binary")
    wide = Index.open(args.bundle, threads=2, cache_bytes=args.cache_mb << 20)
    wide._clusters = wide_cache(wide.bundle, args.cache_mb << 20, args.before)
    runs = {shipped_name: (shipped, [], []), before_name: (wide, [], [])}
    names = list(runs)
    same = 0
    for i, q in enumerate(queries):
        f = shipped.describe(str(DATA / q))
        hits = {}
        for name in (names if i % 2 == 0 else names[::-1]):
            ix, descent, search = runs[name]
            r = ix.search(f)
            descent.append(r.timings["descent"])
            search.append(r.timings.search)
            hits[name] = [(h.image_index, h.score) for h in r.hits]
        same += hits[shipped_name] == hits[before_name]
    out = {"started": started, "finished": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
           "load_start": load0, "load_end": os.getloadavg(), "bundle": args.bundle, "queries": len(queries),
           "cache_mb": args.cache_mb, "before": args.before, "queries_with_the_same_hits_and_scores": same, "rows": []}
    for name, (ix, descent, search) in runs.items():
        st = ix.cache_stats()
        out["rows"].append({"layout": name, "descent_p50": round(float(np.percentile(descent, 50)), 2),
                            "descent_p95": round(float(np.percentile(descent, 95)), 2),
                            "search_p50": round(float(np.percentile(search, 50)), 2),
                            "search_p95": round(float(np.percentile(search, 95)), 2),
                            "misses": st["misses"], "hits": st["hits"], "entries": st["entries"]})
        ix.close()
    args.out.with_suffix(".json").write_text(json.dumps(out, indent=1) + "\n")
    cols = list(out["rows"][0])
    md = [f"# {title} ({args.cache_mb} MB cluster cache)", "",
          f"Measured {out['started']} .. {out['finished']}; load average {[round(x, 2) for x in load0]} at the start, "
          f"{[round(x, 2) for x in out['load_end']]} at the end, 2 threads. `{Path(args.bundle).name}`, {len(queries)} "
          "ie_tower queries, each described once and searched by both indexes, alternating. p50 / p95 in ms. "
          f"Queries whose hits and scores are identical in both: {same} of {len(queries)}.", "",
          "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    md += ["| " + " | ".join(str(r[c]) for c in cols) + " |" for r in out["rows"]]
    args.out.with_suffix(".md").write_text("\n".join(md) + "\n")
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    sys.exit(main())
