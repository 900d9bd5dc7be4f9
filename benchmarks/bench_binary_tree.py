"""Binary vocabulary trees: k-majority training time and descent time, two popcounts.

    nice -n 10 python benchmarks/bench_binary_tree.py --features DIR --bundle orb_forest.vfb

* Training: :func:`vforest.builder.binary_vocabulary.train_binary_tree` (B = 10, L = 4, the
  builder's default subsample of 200,000 descriptors) on the ORB descriptors of the whole ie_tower
  gallery, read from a build's ``--feature-cache`` folder (``--features``).  Wall and CPU seconds.
* Descent: :func:`vforest.sdk.vocabulary.quantize` of 1,000 ORB descriptors (one query's worth)
  down every cluster tree of an ORB forest bundle (prepared, as the SDK caches them), with the
  Hamming distance computed by ``np.bitwise_count`` on uint64 words and by a 256-entry lookup table
  on bytes.  Median over repeats per cluster, then the median and max over clusters.  The two
  popcounts are interleaved cluster by cluster.  Wall and CPU (process) time: on a shared machine
  the CPU time is the figure that does not count the time other jobs held the core.

Writes ``benchmarks/results/binary_tree.json`` with the date and the load average.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def load_cached_orb(folder: Path) -> list[np.ndarray]:
    out = []
    for p in sorted(folder.glob("*.npz")):
        with np.load(p) as z:
            if "descriptors" in z and z["descriptors"].dtype == np.uint8:  # builder.extract.FeatureCache entries
                out.append(z["descriptors"])
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--features", type=Path, required=True, help="a build's --feature-cache folder of ORB features")
    ap.add_argument("--bundle", type=Path, required=True, help="an ORB forest bundle")
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "binary_tree.json")
    args = ap.parse_args(argv)

    import vforest.sdk.binary_tree as bt
    from vforest.builder.binary_vocabulary import train_binary_tree
    from vforest.format import open_bundle
    from vforest.sdk.vocabulary import prepare_tree, quantize

    started = dt.datetime.now().isoformat(timespec="seconds")
    load0 = os.getloadavg()
    descs = load_cached_orb(args.features)
    allx = np.concatenate(descs)
    print(f"[bench] {len(descs)} images, {allx.shape[0]} ORB descriptors", flush=True)
    w0, c0 = time.perf_counter(), time.process_time()
    tree = train_binary_tree(allx, 10, 4, seed=0)
    train = {"wall_s": round(time.perf_counter() - w0, 2), "cpu_s": round(time.process_time() - c0, 2),
             "n_images": len(descs), "n_descriptors": int(allx.shape[0]), "trained_on": min(200_000, int(allx.shape[0])),
             "words": int(tree.n_words), "loadavg_after": os.getloadavg()}
    print(f"[bench] training {train}", flush=True)

    rng = np.random.default_rng(0)
    probe = allx[rng.choice(allx.shape[0], 1000, replace=False)]
    variants = {"bitwise_count": bt.popcount_bitwise_count, "lut256": bt.popcount_lut}
    per = {k: [] for k in variants}
    cpu = {k: [] for k in variants}
    with open_bundle(args.bundle) as b:
        if b.local_config.kind != "orb":
            sys.exit(f"{args.bundle} is not an ORB bundle")
        for c in range(b.n_clusters):
            pt = prepare_tree(b.cluster(c).tree)
            ref = None
            for name, fn in variants.items():
                bt._popcount = fn
                words = quantize(pt, probe)
                ref = words if ref is None else ref
                assert np.array_equal(words, ref)
                ts, cs = [], []
                for _ in range(args.repeats):
                    t0, c0 = time.perf_counter(), time.process_time()
                    quantize(pt, probe)
                    ts.append((time.perf_counter() - t0) * 1000.0)
                    cs.append((time.process_time() - c0) * 1000.0)
                per[name].append(float(np.median(ts)))
                cpu[name].append(float(np.median(cs)))
    bt._popcount = bt.popcount_bitwise_count if bt.POPCOUNT == "bitwise_count" else bt.popcount_lut
    descent = {k: {"wall_median_ms": round(float(np.median(v)), 3), "wall_max_ms": round(float(np.max(v)), 3),
                   "cpu_median_ms": round(float(np.median(cpu[k])), 3), "cpu_max_ms": round(float(np.max(cpu[k])), 3),
                   "clusters": len(v)}
               for k, v in per.items()}
    result = {"benchmark": "bench_binary_tree", "started": started, "finished": dt.datetime.now().isoformat(timespec="seconds"),
              "loadavg_start": load0, "loadavg_end": os.getloadavg(), "cpus": os.cpu_count(), "numpy": np.__version__,
              "training_B10_L4": train, "descent_1000_descriptors_per_cluster": descent,
              "popcount_used": bt.POPCOUNT,
              "targets": {"training_s": 60.0, "descent_ms_per_cluster": 1.0}}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
