"""Why did it say deck 3?  Query with a tracer and write a Rerun recording that explains a wrong answer.

    python examples/trace_debugging.py [--bundle out/quickstart/sample.vfb] [-o out/why.rrd]
    vforest view out/why.rrd        # or: rerun out/why.rrd

Every held-back frame of the sample is queried with a `vforest.viewer.QueryTracer`
that knows the true place, so the recording shows, per query: the frame and its
local-feature keypoints, each cluster's routing score (with the "images" router: its best
image's fused score), which clusters were searched, per-stage timings, and the top hits as
thumbnails marked right or wrong.  The script then prints the wrong answers with what the trace shows
about them (was the right place's cluster visited at all? where did the right
place rank?).
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

from vforest.sdk.query import visit_arg

HERE = Path(__file__).resolve().parent
DATA = HERE / "data"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bundle", type=Path, default=None, help="bundle to use (default: build the quickstart sample)")
    ap.add_argument("--out", type=Path, default=Path("out/quickstart"))
    ap.add_argument("-o", "--output", type=Path, default=Path("out/why.rrd"))
    ap.add_argument("--visit", type=visit_arg, default=1, metavar="L|auto", help="clusters visited per query (default 1)")
    args = ap.parse_args(argv)

    from vforest.sdk import Index
    from vforest.viewer import QueryTracer

    bundle = args.bundle
    if bundle is None:
        sys.path.insert(0, str(HERE))
        from quickstart import build_sample_index

        bundle = build_sample_index(args.out, quiet=True)

    args.output.parent.mkdir(parents=True, exist_ok=True)
    rows = list(csv.DictReader(open(DATA / "queries.csv", newline="")))
    wrong = []
    with Index.open(bundle, threads=2) as index, QueryTracer(args.output, image_root=DATA / "gallery") as tracer:
        from vforest.builder.evaluation import clusters_holding

        place_cluster = {}  # every cluster that indexes an image of the place: its own, and those hosting it as a guest
        for i, held_by in enumerate(clusters_holding(index)):
            place_cluster.setdefault(index.image(i).place, set()).update(held_by)
        for row in rows:
            res = index.query(DATA / "queries" / row["image"], top_k=5, visit=args.visit,
                              tracer=tracer.with_truth(row["place"], label=row["image"]))
            if res.place != row["place"]:
                visited = set(res.clusters_visited)
                reachable = bool(visited & place_cluster.get(row["place"], set()))
                rank = next((r + 1 for r, h in enumerate(res.hits) if h.place == row["place"]), None)
                wrong.append((row["image"], row["place"], res.place, reachable, rank, res.clusters_visited))
    print(f"wrote {args.output} ({args.output.stat().st_size / 1024:.0f} KiB, {len(rows)} queries); open it with "
          f"`vforest view {args.output}`")
    print(f"{len(wrong)} wrong answers:")
    for name, truth, said, reachable, rank, visited in wrong:
        if not reachable:
            why = "the right place's cluster was never searched (routing)"
        elif rank == 1:
            why = "the top hit was right, but the place vote chose another place (verification and fusion)"
        else:
            why = f"right place searched but ranked {rank if rank else '>top-5'} (scoring)"
        print(f"  {name}: said {said}, truth {truth}; clusters visited {list(visited)}: {why}")
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except (ValueError, OSError) as exc:  # the SDK's errors (and a trace it cannot write): one line, no traceback
        print(f"trace_debugging: error: {exc}", file=sys.stderr)
        sys.exit(2)
