"""`--clusters auto` by reach and speed, on real galleries: the sweep's routing self-check per k.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/choose_k_reach.py NAME=BUNDLE.vfb [NAME=BUNDLE.vfb ...]

Each bundle (any k; e.g. the flat bundles `eval_routing.py` builds) supplies its stored global descriptors and
places. :func:`vforest.builder.decompose.run_decomposition` then sweeps k = 2..50 (at least 20 images a cluster)
with k-means++ and the build's own held-out frames (``sample_held_out``, 1,000 at most), exactly as
``vforest build --clusters auto`` does, and reports per k the CNN router's reach@1, the fitted "auto" rule, and
the clusters and images a query searches. The chosen k and the elbow-and-balance k are both given.

Writes ``benchmarks/results/choose_k_reach.{json,md}`` with the date and the load average.
"""

from __future__ import annotations

import datetime as dt
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def run(path: str) -> dict:
    from vforest.builder.decompose import choose_k, run_decomposition
    from vforest.builder.fit_verification import sample_held_out
    from vforest.format import open_bundle

    with open_bundle(path) as b:
        x = np.asarray(b.image_descriptors, np.float32)
        places = [r.place for r in b.images()]
        distance = b.decomposition.distance
    held = sample_held_out(places, 1000, 0)
    t0 = time.perf_counter()
    res = run_decomposition(x, "auto", algorithm="kmeans++", distance=distance, seed=0, places=places, held_out=held)
    seconds = time.perf_counter() - t0
    elbow = choose_k(res.sweep)[0] if res.sweep else None
    return {"bundle": path, "n_images": int(x.shape[0]), "held_out": int(len(held)), "chosen_k": res.decomposition.k,
            "rule": res.rule, "elbow_k": elbow, "seconds": round(seconds, 1), "points": [p.to_dict() for p in res.sweep]}


def markdown(out: dict) -> str:
    lines = ["# `--clusters auto` by reach and speed (issue 12)", "",
             f"Measured {out['started']} on {out['cpus']} cores, load average {out['load_start']:.1f} at the start and "
             f"{out['load_end']:.1f} at the end. Command: `{out['command']}`", ""]
    for name, r in out["sets"].items():
        lines += [f"## {name}: {r['n_images']} images, {r['held_out']} held-out frames", ""]
        if not r["points"]:
            lines += [f"No sweep: {r['rule']}", ""]
            continue
        by_k = {p["k"]: p for p in r["points"]}
        lines += [f"Chosen k = {r['chosen_k']} ({r['rule']}); the elbow-and-balance rule gives k = {r['elbow_k']}. "
                  f"Sweep and checks took {r['seconds']} s.", "",
                  "| k | balance | reach@1 | auto images | clusters per query | images per query |", "|---|---|---|---|---|---|"]
        show = sorted({r["chosen_k"], r["elbow_k"], *[k for k in by_k if k % 5 == 0 or k <= 3]} & set(by_k))
        for k in show:
            p, c = by_k[k], by_k[k].get("reach", {})
            mark = " (chosen)" if k == r["chosen_k"] else (" (elbow)" if k == r["elbow_k"] else "")
            lines.append(f"| {k}{mark} | {p['balance']:.3f} | {c.get('reach_at_1', float('nan')):.3f} | {c.get('auto_images', '-')} | "
                         f"{c.get('mean_visit_auto', float('nan')):.2f} | {c.get('mean_images_auto', float('nan')):.0f} |")
        lines.append("")
    return "\n".join(lines)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv:
        sys.exit(__doc__)
    out = {"started": dt.datetime.now().isoformat(timespec="seconds"), "cpus": os.cpu_count(),
           "load_start": os.getloadavg()[0], "command": "OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/choose_k_reach.py "
           + " ".join(argv), "sets": {}}
    for item in argv:
        name, _, path = item.partition("=")
        out["sets"][name] = run(path)
        print(f"{name}: k = {out['sets'][name]['chosen_k']} ({out['sets'][name]['rule']})", flush=True)
    out["load_end"] = os.getloadavg()[0]
    res = ROOT / "benchmarks" / "results"
    (res / "choose_k_reach.json").write_text(json.dumps(out, indent=1) + "\n")
    (res / "choose_k_reach.md").write_text(markdown(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
