"""Experiment: fit verification and confidence with each held-out frame's whole walk (video) excluded.

    .venv/bin/python benchmarks/fit_walk_exclusion.py walk|self BUNDLE.vfb OUT.vfb

The build's self-test (``builder.fit_verification.run_self_test``) excludes only the held-out frame itself, so its
neighbours from the same video stay in the gallery. Here the same 300 held-out frames (``sample_held_out``) are
described from their image files and searched through the build's ``run_self_test`` with ``exclude=`` their whole
walk (``walk``) or themselves (``self``). ``fit_verification`` then fits on them, and OUT is BUNDLE with that VerificationModel. Score OUT with
``vforest eval --dataset ie_tower --bundle OUT --protocol given|cross-clip``. Results:
``benchmarks/results/fit_walk_exclusion.md``. Not the build's code path: an experiment to decide whether it should
be.
"""
import sys
import time
from pathlib import Path

import numpy as np

from vforest.builder.fit_verification import fit_verification, run_self_test, sample_held_out
from vforest.builder.hierarchy import walk_mates, walk_of
from vforest.format import open_bundle, write_bundle
from vforest.sdk import Index

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "datasets" / "ie_tower" / "data"


def main(argv=None) -> int:
    mode, bundle, out = (sys.argv[1:] if argv is None else argv)[:3]
    ix = Index.open(bundle, threads=2)
    recs = list(ix.bundle.images())
    places = [r.place for r in recs]
    mates = walk_mates([walk_of(r.source, None) for r in recs])
    t0 = time.time()
    qs = run_self_test(ix, lambda i: ix.describe(str(DATA / recs[i].source)), sample_held_out(places, 300, 0), places,
                       top_n=10, threshold_px=4.0,
                       exclusions=(lambda i: mates[i] if mates[i] is not None else [i]) if mode == "walk" else None)
    print("self-test", len(qs), round(time.time() - t0), "s; R@1", np.mean([q.candidate_places[0] == q.place for q in qs]))
    vm, rep = fit_verification(qs, top_n=10, threshold_px=4.0)
    print({k: v for k, v in rep.items() if not isinstance(v, (list, dict))})
    ix.close()
    with open_bundle(bundle) as b:
        c = b.to_content()
    c.verification = vm
    write_bundle(out, c)
    print("wrote", out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
