"""Cost of the local aggregate (VLAD) of one image, single thread: RootSIFT (1000 x 128 float32) and ORB
(1000 x 32 bytes) against 64 words projected to 128 dimensions, with a plain ``descriptors @ codebook.T``
as the baseline, the calls interleaved (so machine load hits them alike).  Synthetic data: the cost does
not depend on the values.

    .venv/bin/python benchmarks/bench_aggregate.py [--calls 300]

Writes ``benchmarks/results/aggregate.json``.
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_v] = "1"  # single thread, before numpy loads its BLAS

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402
from datetime import datetime, timezone  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from vforest.format.model import LocalAggregate  # noqa: E402
from vforest.sdk.aggregate import aggregate, input_dim_of  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"


def _model(rng, n_words: int, input_dim: int, dim: int) -> LocalAggregate:
    full = n_words * input_dim
    return LocalAggregate(
        kind="vlad",
        codebook=rng.random((n_words, input_dim), dtype=np.float32),
        projection_mean=rng.random(full, dtype=np.float32) * 0.01,
        projection=rng.standard_normal((dim, full), dtype=np.float32),
        image_descriptors=np.zeros((1, dim), np.float16),
    )


def _stats(ms: list[float]) -> dict:
    a = np.asarray(ms)
    return {"median_ms": round(float(np.median(a)), 4), "p95_ms": round(float(np.percentile(a, 95)), 4)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--calls", type=int, default=300)
    ap.add_argument("--out", default=str(RESULTS / "aggregate.json"))
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    n, n_words, dim = 1000, 64, 128
    sift = rng.random((n, 128), dtype=np.float32)
    sift /= np.linalg.norm(sift, axis=1, keepdims=True)
    orb = rng.integers(0, 256, (n, 32), dtype=np.uint8)
    cases = {
        "rootsift": (_model(rng, n_words, input_dim_of("float32", 128), dim), sift, "float32"),
        "orb": (_model(rng, n_words, input_dim_of("bits-u8", 32), dim), orb, "bits-u8"),
    }
    fns = {}
    for name, (agg, desc, layout) in cases.items():
        fns[name] = (lambda a=agg, d=desc, lay=layout: aggregate(a, d, lay))
        rows = desc.astype(np.float32) if layout == "float32" else np.unpackbits(desc, axis=1).astype(np.float32)
        cb_t = np.ascontiguousarray(agg.codebook.T)
        fns[name + "_baseline_matmul"] = (lambda r=rows, c=cb_t: r @ c)
    for f in fns.values():  # warm up
        f()
    times: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(args.calls):
        for k, f in fns.items():
            t = time.perf_counter()
            f()
            times[k].append((time.perf_counter() - t) * 1e3)
    out = {
        "date": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "load_average": [round(x, 2) for x in os.getloadavg()],
        "numpy": np.__version__,
        "threads": 1,
        "calls": args.calls,
        "setup": {"descriptors": n, "n_words": n_words, "dim": dim,
                  "rootsift": "1000 x 128 float32", "orb": "1000 x 32 uint8 (256 bits)"},
        "baseline": "descriptors (as float32 rows) @ codebook.T alone: the first step of the assignment",
        "results": {k: _stats(v) for k, v in times.items()},
    }
    print(json.dumps(out, indent=2))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=2) + "\n")


if __name__ == "__main__":
    main()
