"""How an inspection app uses the SDK: frames of a walk arrive one by one.

    python examples/handheld_app.py [--budget-ms 150] [--bundle out/quickstart/sample.vfb] [--features orb]

Each frame is queried with a latency budget (the search stops visiting clusters
when the next one would not fit); the place estimate is smoothed over recent
frames with an HMM (`vforest.sdk.PlaceFilter`) so that one bad frame does not
make the "you are here" marker jump; with a calibrated bundle each frame's evidence is its fitted
probability, and a frame below ``--min-confidence`` shows "not sure" instead of a place.  The walk is the sample's held-back frames
in their place order, with one deliberately misleading frame (a frame of another
place, flipped and darkened) inserted in the middle.  Without ``--bundle`` it builds the
sample with ORB local features (binary vocabulary trees), the fast kind for phones, and it
reports the frames per second it sustained.
"""

from __future__ import annotations

import argparse
import csv
import sys
import time
from pathlib import Path

import cv2

from vforest.sdk.query import visit_arg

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


def deck_walk(index, budget_ms: float, visit: int) -> None:
    """The walk model on look-alike floors: a walk along floor 4's hallway, which looks like floor 3's.

    It reports a level only once the evidence is enough.  On a gallery of this size the build finds the
    per-level votes uninformative (reliability 0 for both levels: `vforest inspect`), so the first frames say
    "area unknown, floor unknown"; it settles when a hint arrives: here, at the fourth frame, the work order
    says floor 4 (an app could equally pass a barometer estimate as weights per floor)."""
    from vforest.sdk import PlaceFilter

    if index.hierarchy is None:
        print("\n(walk model: this bundle has no place levels; build it with --levels floor,area)")
        return
    rows = [r for r in csv.DictReader(open(DATA / "queries.csv", newline="")) if r["place"] == "floor4/hallway"]
    frames = [(r["image"], cv2.imread(str(DATA / "queries" / r["image"]))) for r in rows]
    frames = frames + frames[::-1]  # walk along the hallway and back
    walk = PlaceFilter.from_index(index)
    print(f"\nwalk model ({walk.walk.transit_places} stairs/lift places, stay probability {walk.stay:.3f} learned "
          f"from {walk.walk.n_walks} gallery walks); truth floor4/hallway")
    print(f"  {'frame':<40} {'single frame':<36} {'walk model':<28}")
    for i, (name, img) in enumerate(frames):
        hint = {"floor": {"floor4": 1.0}} if i == 3 else None
        res = index.query(img, top_k=5, visit=visit, budget_ms=budget_ms)
        est = walk.update_from_result(res, priors=hint)
        single = ", ".join(f"{e.level} {e.value} {e.probability:.2f}" for e in reversed(res.levels))
        print(f"  {name:<40} {single:<36} {est.describe():<28}" + ("  <- hint: work order says floor4" if hint else ""))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bundle", type=Path, default=None, help="bundle to use (default: build the quickstart sample)")
    ap.add_argument("--out", type=Path, default=Path("out/quickstart"))
    ap.add_argument("--budget-ms", type=float, default=150.0)
    ap.add_argument("--visit", type=visit_arg, default="auto", metavar="L|auto",
                    help="clusters per frame: 'auto' (default: the bundle's fitted rule, ended early by a verified "
                         "answer) or at most L")
    ap.add_argument("--min-confidence", type=float, default=0.5,
                    help="below this calibrated confidence a frame says 'not sure' instead of a place (default 0.5)")
    ap.add_argument("--features", choices=("orb", "rootsift"), default="orb",
                    help="local features of the sample bundle built without --bundle (default orb: fast)")
    args = ap.parse_args(argv)

    from vforest.sdk import Index, PlaceFilter

    bundle = args.bundle
    if bundle is None:
        sys.path.insert(0, str(HERE))
        from quickstart import build_sample_index

        bundle = build_sample_index(args.out, quiet=True, features=args.features)

    with Index.open(bundle, threads=2) as index:
        smoother = PlaceFilter({index.image(i).place for i in range(index.n_images)})
        raw_ok = smooth_ok = n = not_sure = 0
        busy = 0.0  # seconds spent answering frames (not reading them from disk)
        print(f"bundle {Path(bundle).name}: {index.bundle.local_config.kind} local features")
        print(f"{'frame':<46} {'raw':<24} {'smoothed':<24} {'p':>5} {'ms':>6} {'clusters':>8}")
        for name, truth, frame in walk_frames():
            t0 = time.perf_counter()
            res = index.query(frame, top_k=5, visit=args.visit, budget_ms=args.budget_ms, min_confidence=args.min_confidence)
            busy += time.perf_counter() - t0
            est = smoother.update_from_result(res)
            n += 1
            raw_ok += res.place == truth
            smooth_ok += est.place == truth
            not_sure += res.place is None
            cut = "*" if res.budget_exhausted else ""
            raw = res.place if res.place is not None else f"not sure ({res.confidence:.2f})"
            print(f"{name:<46} {raw:<24} {est.place:<24} {est.probability:5.2f} "
                  f"{res.timings['total']:6.1f} {len(res.clusters_visited):>7}{cut}")
        print(f"\nraw single-frame answers right: {raw_ok}/{n}; smoothed: {smooth_ok}/{n}  (* = budget cut the search)")
        print(f"'not sure' frames (confidence below {args.min_confidence:g}; the walk weighs them by that confidence): {not_sure}/{n}")
        print(f"{n / busy:.1f} frames per second ({1000.0 * busy / n:.1f} ms per frame, query only, 2 threads)")
        deck_walk(index, args.budget_ms, args.visit)
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except (ValueError, OSError) as exc:  # the SDK's errors (and files it cannot write): one line, no traceback
        print(f"handheld_app: error: {exc}", file=sys.stderr)
        sys.exit(2)
