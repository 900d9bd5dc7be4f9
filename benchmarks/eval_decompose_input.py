"""What to decompose the gallery on: the CNN descriptor (the build's input), the local aggregate, or both (issue 12).

    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/eval_decompose_input.py NAME=BUNDLE.vfb [NAME=BUNDLE.vfb ...]

Each bundle gives the gallery's stored signals: its CNN descriptors and its local aggregate (a bundle built with the
images router and ``route_aggregate``).  For every input below, the gallery is clustered again by the builder's own
k-means (:func:`vforest.builder.decompose.fit`, k-means++, seed 0, the bundle's k), and the build's routing self-check
runs on that partition through the runtime's router (:class:`vforest.sdk.routing.ImageRouter`, both signals fused by
evidence, as a query routes):

* ``cnn``: the CNN descriptor alone (what ``vforest build`` decomposes on);
* ``cnn + w * aggregate``: both, each row L2-normalised, the aggregate's part scaled by ``w`` (0.5, 1, 2);
* ``aggregate``: the local aggregate alone.

Per input: cluster sizes, held-out reach@1, the fitted "auto" rule's reach, clusters and images per query, the reach@1
of the same frames with their whole walk left out (walks from the image sources' clip names), the share of a held-out
frame's other same-place images inside the clusters "auto" visits, and how many places the partition splits.  Held-out
frames: the build's (``sample_held_out``, 1,000, seed 0).  No timing.

Writes ``benchmarks/results/eval_decompose_input.{json,md}`` with the date and the load average.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
HELD_OUT = 1000  # BuildConfig.routing_self_test
WEIGHTS = (0.5, 1.0, 2.0)


def _unit(x: np.ndarray) -> np.ndarray:
    return x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)


def inputs(cnn: np.ndarray, agg: np.ndarray) -> list[tuple[str, np.ndarray]]:
    out = [("cnn", cnn)]
    out += [(f"cnn + {w:g} x aggregate", np.hstack([_unit(cnn), w * _unit(agg)])) for w in WEIGHTS]
    out.append(("aggregate", agg))
    return out


def check_partition(labels: np.ndarray, cnn: np.ndarray, agg: np.ndarray, places: list[str], walks: list,
                    held: np.ndarray) -> dict:
    """The build's routing self-check (``routing_fit``) on one partition, routed by both signals."""
    from vforest.builder.routing_fit import fit_auto, partition_layout, route_samples, self_check
    from vforest.sdk.routing import ImageRouter

    labels = np.unique(labels, return_inverse=True)[1]  # empty clusters dropped, as the build does
    order, pos, sizes, starts = partition_layout(labels)
    k = sizes.size
    router = ImageRouter(starts, [(cnn[order], "l2"), (agg[order], "cos")])
    pl = [places[i] for i in order]
    wl = [walks[i] for i in order]
    h = [int(pos[i]) for i in held]
    samples = route_samples(router, pl, h)
    auto_images, max_visit = fit_auto(samples, k)
    check = self_check(samples, auto_images, max_visit)
    image_cluster = np.repeat(np.arange(k), sizes)
    clusters_of_place: dict = {}
    for p, c in zip(places, labels):
        clusters_of_place.setdefault(p, set()).add(int(c))
    ok = [s for s in samples if s.right_rank is not None]
    row = {"k": k, "smallest": int(sizes.min()), "largest": int(sizes.max()),
           "places_split": sum(len(c) > 1 for c in clusters_of_place.values()),
           "places": len(clusters_of_place), "queries": check.get("queries", 0)}
    if not ok:
        row["reason"] = check.get("reason", "no held-out frame has another image of its place")
        return row
    visits = [s.visits(auto_images, max_visit) for s in ok]
    row.update(reach_at_1=check["reach_at_1"], reach_auto=check["reach_auto"], mean_visit_auto=check["mean_visit_auto"],
               mean_images_auto=float(np.mean([sizes[s.clusters[:v]].sum() for s, v in zip(ok, visits)])),
               place_share_visited=float(np.mean([np.isin(image_cluster[s.place_images], s.clusters[:v]).mean()
                                                  for s, v in zip(ok, visits)])))
    mates: dict = {}
    for j, w in enumerate(wl):
        if w is not None:
            mates.setdefault(w, []).append(j)
    walk_held = [j for j in h if wl[j] is not None and len(mates[wl[j]]) > 1]
    if walk_held:
        ws = [s for s in route_samples(router, pl, walk_held, exclusions=lambda j: mates[wl[j]]) if s.right_rank is not None]
        if ws:
            row["new_walk_reach_at_1"] = float(np.mean([s.right_rank == 0 for s in ws]))
            row["new_walk_queries"] = len(ws)
    return row


def evaluate_bundle(path: str) -> dict:
    from vforest.builder.datasets import clip_of
    from vforest.builder.decompose import fit
    from vforest.builder.fit_verification import sample_held_out
    from vforest.format import open_bundle

    with open_bundle(path) as b:
        if b.routing is None or b.routing.aggregate is None:
            raise SystemExit(f"{path}: no local aggregate (build with the images router and route_aggregate)")
        cnn = np.ascontiguousarray(np.asarray(b.image_descriptors, np.float32))
        agg = np.ascontiguousarray(np.asarray(b.routing.aggregate.image_descriptors, np.float32))
        records = [b.image(i) for i in range(b.n_images)]
        k = int(b.n_clusters)
    places = [r.place for r in records]
    walks = [clip_of(r.source) for r in records]
    walks = [w if w != Path(r.source).stem else None for w, r in zip(walks, records)]  # no clip name: unknown
    held = sample_held_out(places, HELD_OUT, 0)
    rows = []
    for name, x in inputs(cnn, agg):
        _, labels, _ = fit(np.ascontiguousarray(x, np.float32), k, "kmeans++", seed=0)
        rows.append({"input": name, **check_partition(labels, cnn, agg, places, walks, held)})
        print(path, rows[-1], flush=True)
    return {"bundle": path, "k": k, "images": len(places), "held_out": int(held.size), "rows": rows}


def _pct(v) -> str:
    return "-" if v is None else f"{100 * v:.1f}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("bundles", nargs="+", help="NAME=PATH")
    ap.add_argument("--out", default=str(HERE / "results"))
    args = ap.parse_args(argv)
    named = [b.split("=", 1) for b in args.bundles]
    if any(len(b) != 2 for b in named):
        ap.error("bundles are NAME=PATH")
    started, load0 = dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"), os.getloadavg()
    sets = {name: evaluate_bundle(path) for name, path in named}
    out = {"started": started, "finished": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
           "load_start": [round(v, 2) for v in load0], "load_end": [round(v, 2) for v in os.getloadavg()],
           "command": "python benchmarks/eval_decompose_input.py " + " ".join(argv if argv is not None else sys.argv[1:]),
           "sets": sets}
    dest = Path(args.out)
    (dest / "eval_decompose_input.json").write_text(json.dumps(out, indent=1) + "\n")
    lines = ["# What to decompose on: the CNN descriptor, the local aggregate, or both (benchmarks/eval_decompose_input.py)", "",
             f"Measured {out['started']} .. {out['finished']} on 2 cores; load average {out['load_start']} at the start, "
             f"{out['load_end']} at the end (accuracy only, no timing). Command: `{out['command']}`. Each gallery is "
             "clustered again by the builder's k-means (k-means++, seed 0, the bundle's k) on each input, and routed by "
             "the runtime's images router (CNN and aggregate fused by evidence) with the build's held-out frames. "
             "\"Place share visited\": of a held-out frame's other same-place images, the share inside the clusters "
             "\"auto\" visits.", ""]
    for name, s in sets.items():
        lines += [f"## {name} ({s['images']} images, k = {s['k']}, {s['held_out']} held-out frames)", "",
                  "| input | cluster sizes | reach@1 | auto: reach / clusters / images | new-walk reach@1 | place share visited | places split |",
                  "| --- | --- | --- | --- | --- | --- | --- |"]
        for r in s["rows"]:
            if "reach_at_1" not in r:
                lines.append(f"| {r['input']} | {r['smallest']}-{r['largest']} | - | - | - | - | {r['places_split']} of {r['places']} |")
                continue
            lines.append(f"| {r['input']} | {r['smallest']}-{r['largest']} | {_pct(r['reach_at_1'])} | "
                         f"{_pct(r['reach_auto'])} / {r['mean_visit_auto']:.2f} / {r['mean_images_auto']:.0f} | "
                         f"{_pct(r.get('new_walk_reach_at_1'))} | {_pct(r['place_share_visited'])} | "
                         f"{r['places_split']} of {r['places']} |")
        lines.append("")
    (dest / "eval_decompose_input.md").write_text("\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
