"""Open time and resident memory of `open_bundle` for synthetic 10 MB / 100 MB / 1 GB bundles.

Each bundle is written into a temp dir (deleted afterwards).  Every size is
measured in ``--processes`` fresh subprocesses: RSS (VmRSS from
/proc/self/status) just before and just after the first `open_bundle` (the
largest delta is reported), the first open's wall time (median over the
processes; all values are kept in the JSON), and the median / p95 of repeated
open+close, and ``Bundle.verify_checksums()`` (what ``Index.open`` adds by default): its time and the RSS it
leaves.  Prints a table and writes
benchmarks/results/open.json.  Targets: open <= 5 ms, RSS added < 10 MB.

    python benchmarks/bench_open.py [--sizes-mb 10 100 1000] [--repeats 50]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).resolve().parent / "results" / "open.json"
DESC_DIM = 4096  # float16 global descriptors: 8 KiB per image dominate the file size


def rss_kb() -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    raise RuntimeError("no VmRSS in /proc/self/status")


def make_bundle(path: Path, target_mb: int, seed: int = 0) -> dict:
    from vforest.format import write_bundle
    from vforest.format.testing import make_synthetic_content

    n_images = max(64, int(target_mb * 1e6 / (DESC_DIM * 2)))
    n_clusters = 16 if target_mb >= 100 else 8
    c = make_synthetic_content(n_images=n_images, n_clusters=n_clusters, dim=32, seed=seed, branching=8, depth=3,
                               words_per_image=20, whitening=False, onnx_model=b"\0" * 1024)
    rng = np.random.default_rng(seed)
    c.image_descriptors = rng.standard_normal((n_images, DESC_DIM), dtype=np.float32).astype(np.float16)
    c.global_config.dim = DESC_DIM
    c.model.output_dim = DESC_DIM  # without whitening the stored descriptor is the model's output
    c.decomposition.centroids = rng.standard_normal((n_clusters, DESC_DIM), dtype=np.float32)
    t = time.perf_counter()
    write_bundle(path, c, zstd_level=3)
    return {"n_images": n_images, "n_clusters": n_clusters, "write_s": round(time.perf_counter() - t, 2)}


def measure(path: str, repeats: int) -> dict:
    """Runs in the child process."""
    from vforest.format import open_bundle

    before = rss_kb()
    t = time.perf_counter()
    b = open_bundle(path)
    first_ms = (time.perf_counter() - t) * 1e3
    after = rss_kb()
    n_sections = len(b._tab)
    meta_bytes = b.header.metadata_length
    t = time.perf_counter()
    b.verify_checksums()  # what Index.open adds by default (the file is in the page cache: it was just written)
    checksums_ms = (time.perf_counter() - t) * 1e3
    after_checksums = rss_kb()
    b.close()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        b = open_bundle(path)
        times.append((time.perf_counter() - t) * 1e3)
        b.close()
    return {
        "open_ms_first": round(first_ms, 3),
        "open_ms_median": round(float(np.median(times)), 3),
        "open_ms_p95": round(float(np.percentile(times, 95)), 3),
        "rss_delta_kb": after - before,
        "checksums_ms": round(checksums_ms, 3),
        "checksums_rss_delta_kb": after_checksums - after,
        "n_sections": n_sections,
        "metadata_bytes": meta_bytes,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes-mb", type=int, nargs="+", default=[10, 100, 1000])
    ap.add_argument("--repeats", type=int, default=50)
    ap.add_argument("--processes", type=int, default=5, help="fresh processes per size (median of first opens)")
    ap.add_argument("--measure", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.measure:
        print(json.dumps(measure(args.measure, args.repeats)))
        return 0
    rows = []
    started = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    load0 = [round(v, 2) for v in os.getloadavg()]
    with tempfile.TemporaryDirectory(prefix="vforest-bench-") as tmp:
        for mb in args.sizes_mb:
            free = shutil.disk_usage(tmp).free
            if free < 2.5 * mb * 1e6:
                print(f"skipping {mb} MB: only {free / 1e9:.1f} GB free in {tmp}", file=sys.stderr)
                continue
            path = Path(tmp) / f"bench_{mb}mb.vfb"
            info = make_bundle(path, mb)
            runs = []
            for _ in range(args.processes):  # fresh processes: first-open cost is what an app pays
                child = subprocess.run([sys.executable, __file__, "--measure", str(path), "--repeats", str(args.repeats)],
                                       check=True, capture_output=True, text=True)
                runs.append(json.loads(child.stdout))
            row = {"target_mb": mb, "file_bytes": path.stat().st_size, **info, **runs[0]}
            for key in ("open_ms_first", "open_ms_median", "open_ms_p95", "rss_delta_kb", "checksums_ms", "checksums_rss_delta_kb"):
                row[key] = float(np.median([r[key] for r in runs])) if "rss" not in key else int(max(r[key] for r in runs))
            row["open_ms_first_all"] = [r["open_ms_first"] for r in runs]
            row["meets_targets"] = row["open_ms_median"] <= 5.0 and row["open_ms_first"] <= 5.0 and row["rss_delta_kb"] < 10 * 1024
            rows.append(row)
            path.unlink()
    hdr = (f"{'size':>8} {'file MB':>9} {'images':>8} {'sections':>8} {'meta B':>8} {'open first ms':>13} {'median ms':>9} "
           f"{'p95 ms':>7} {'RSS +KB':>8}  ok  {'checksums ms':>12} {'RSS +KB':>8}")
    print(hdr)
    for r in rows:
        print(f"{r['target_mb']:>6}MB {r['file_bytes'] / 1e6:>9.1f} {r['n_images']:>8} {r['n_sections']:>8} {r['metadata_bytes']:>8} "
              f"{r['open_ms_first']:>13.3f} {r['open_ms_median']:>9.3f} {r['open_ms_p95']:>7.3f} {r['rss_delta_kb']:>8}  "
              f"{'yes' if r['meets_targets'] else 'NO'}  {r['checksums_ms']:>12.1f} {r['checksums_rss_delta_kb']:>8}")
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps({"measured": started, "load_start": load0, "load_end": [round(v, 2) for v in os.getloadavg()],
                                   "machine": {"python": platform.python_version(), "platform": platform.platform(), "cpus": os.cpu_count()},
                                   "targets": {"open_ms": 5.0, "rss_delta_mb": 10}, "results": rows}, indent=2) + "\n")
    print(f"wrote {RESULTS}")
    return 0 if all(r["meets_targets"] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
