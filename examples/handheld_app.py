"""How an inspection app uses the SDK: frames of a walk arrive one by one.

    python examples/handheld_app.py [--budget-ms 150] [--bundle out/quickstart/sample.vfb]

Each frame is queried with a latency budget (the search stops visiting clusters
when the next one would not fit); the place estimate is smoothed over recent
frames with an HMM (`vforest.sdk.PlaceFilter`) so that one bad frame does not
make the "you are here" marker jump.  The walk is the sample's held-back frames
in their place order, with one deliberately misleading frame (a frame of another
place, flipped and darkened) inserted in the middle.
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

import cv2

HERE = Path(__file__).resolve().parent
DATA = HERE / "data"


def walk_frames():
    rows = list(csv.DictReader(open(DATA / "queries.csv", newline="")))
    for i, row in enumerate(rows):
        img = cv2.imread(str(DATA / "queries" / row["image"]))
        yield row["image"], row["place"], img
        if i == len(rows) // 2:  # a glitch: a dark, mirrored frame of some other place
            odd = rows[(i + len(rows) // 3) % len(rows)]
            bad = cv2.flip(cv2.imread(str(DATA / "queries" / odd["image"])), 1) // 3
            yield f"glitch({odd['image']})", row["place"], bad


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bundle", type=Path, default=None, help="bundle to use (default: build the quickstart sample)")
    ap.add_argument("--out", type=Path, default=Path("out/quickstart"))
    ap.add_argument("--budget-ms", type=float, default=150.0)
    ap.add_argument("--visit", type=int, default=3, help="at most this many clusters per frame")
    args = ap.parse_args(argv)

    from vforest.sdk import Index, PlaceFilter

    bundle = args.bundle
    if bundle is None:
        sys.path.insert(0, str(HERE))
        from quickstart import build_sample_index

        bundle = build_sample_index(args.out, quiet=True)

    with Index.open(bundle, threads=2) as index:
        smoother = PlaceFilter({index.image(i).place for i in range(index.n_images)})
        raw_ok = smooth_ok = n = 0
        print(f"{'frame':<46} {'raw':<24} {'smoothed':<24} {'p':>5} {'ms':>6} {'clusters':>8}")
        for name, truth, frame in walk_frames():
            res = index.query(frame, top_k=5, visit=args.visit, budget_ms=args.budget_ms)
            est = smoother.update_from_result(res)
            n += 1
            raw_ok += res.place == truth
            smooth_ok += est.place == truth
            cut = "*" if res.budget_exhausted else ""
            print(f"{name:<46} {res.place:<24} {est.place:<24} {est.probability:5.2f} "
                  f"{res.timings['total']:6.1f} {len(res.clusters_visited):>7}{cut}")
        print(f"\nraw single-frame answers right: {raw_ok}/{n}; smoothed: {smooth_ok}/{n}  (* = budget cut the search)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
