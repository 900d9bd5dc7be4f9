"""Cost of query tracing: latency with and without a QueryTracer, and .rrd size per query.

    python benchmarks/bench_trace.py [--queries 100] [--bundle B.vfb --image-root DIR --query-dir DIR]
                                     [--json out.json]

Without ``--bundle`` it builds a small real bundle in a temporary folder: 80 ie_tower
gallery frames (1280x720; ukbench_subset when ie_tower is absent) with a tiny random-init
ONNX CNN (the CNN's cost is not what is measured here), and queries other frames.

Measured per query, on the same images, same Index, interleaved per image to share
cache state:
* ``none``: ``Index.query(img)``, no tracer (the default path: no extra work);
* ``trace``: ``Index.query(img, tracer=QueryTracer(..., image_root=...))`` (thumbnails);
* ``trace_no_thumbs``: a tracer without image_root (placeholder text instead of thumbnails);
* ``log_query`` alone (time spent inside the tracer).
Sizes: the file after close, the fixed cost (an empty recording with the blueprint),
and (size - fixed) / queries; extrapolated to 500 queries.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("VFOREST_DATA", ROOT.parent / "shared" / "datasets"))


def tiny_onnx() -> bytes:
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    rng = np.random.default_rng(0)
    w = rng.standard_normal((32, 3, 8, 8)).astype(np.float32) * 0.05
    b = rng.standard_normal(32).astype(np.float32) * 0.1
    nodes = [helper.make_node("Conv", ["image", "W", "B"], ["c"], strides=[8, 8], kernel_shape=[8, 8]),
             helper.make_node("Relu", ["c"], ["r"]),
             helper.make_node("AveragePool", ["r"], ["p"], kernel_shape=[4, 4], strides=[4, 4]),
             helper.make_node("Flatten", ["p"], ["descriptor"], axis=1)]
    g = helper.make_graph(nodes, "tiny", [helper.make_tensor_value_info("image", TensorProto.FLOAT, ["N", 3, 64, 64])],
                          [helper.make_tensor_value_info("descriptor", TensorProto.FLOAT, ["N", 128])],
                          initializer=[numpy_helper.from_array(w, "W"), numpy_helper.from_array(b, "B")])
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 13)], producer_name="bench_trace")
    m.ir_version = 8
    return m.SerializeToString()


def pick_images(n_gallery: int, n_query: int) -> tuple[list[Path], list[Path], str]:
    ie = DATA / "ie_tower" / "data"
    csv_path = ie / "metadata" / "dataset.csv"
    if csv_path.is_file():
        import csv

        rows = list(csv.DictReader(open(csv_path)))
        gal = [ie / r["image_path"] for r in rows if r["split"] == "gallery"]
        qry = [ie / r["image_path"] for r in rows if r["split"] == "query"]
        step_g = max(1, len(gal) // n_gallery)
        step_q = max(1, len(qry) // n_query)
        return gal[::step_g][:n_gallery], qry[::step_q][:n_query], "ie_tower (1280x720)"
    uk = sorted((DATA / "ukbench_subset").glob("ukbench*.jpg"))
    if not uk:
        sys.exit(f"no dataset found under {DATA}; pass --bundle/--image-root/--query-dir")
    return uk, uk, "ukbench_subset (640x480)"


def make_bundle(tmp: Path, gallery: list[Path]) -> tuple[Path, Path]:
    from vforest.builder.build import BuildConfig, build_bundle
    from vforest.format.model import ModelDescriptor

    images = tmp / "images"
    images.mkdir()
    for p in gallery:  # symlinks: nothing copied
        dst = images / p.parent.name / p.name
        dst.parent.mkdir(exist_ok=True)
        os.symlink(p, dst)
    data = tiny_onnx()
    model = tmp / "tiny.onnx"
    model.write_bytes(data)
    md = ModelDescriptor("tiny-test-cnn", "random-init:seed=0", 64, (123.7, 116.3, 103.5), (58.4, 57.1, 57.4), "mac",
                         128, "fp32", hashlib.sha256(data).hexdigest())
    (tmp / "tiny.onnx.json").write_text(json.dumps(dataclasses.asdict(md)))
    bundle = tmp / "bench.vfb"
    build_bundle(images, bundle, model_path=model, progress=False,
                 config=BuildConfig(clusters=4, branching=8, depth=3, max_features=500, zstd_level=3))
    return bundle, images


class Timed:
    """Forwards log_query and records how long it took."""

    def __init__(self, inner):
        self.inner, self.ms = inner, []

    def log_query(self, image_bgr, result, **kw):
        t = time.perf_counter()
        out = self.inner.log_query(image_bgr, result, **kw)
        self.ms.append((time.perf_counter() - t) * 1000.0)
        return out


def summary(ms: list[float]) -> dict:
    return {"mean_ms": round(statistics.fmean(ms), 3), "median_ms": round(statistics.median(ms), 3),
            "p90_ms": round(float(np.percentile(ms, 90)), 3)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--queries", type=int, default=100)
    ap.add_argument("--bundle")
    ap.add_argument("--image-root")
    ap.add_argument("--query-dir")
    ap.add_argument("--json")
    args = ap.parse_args(argv)

    from vforest.sdk import Index
    from vforest.viewer import QueryTracer

    with tempfile.TemporaryDirectory(prefix="bench_trace_") as td:
        tmp = Path(td)
        if args.bundle:
            bundle, image_root = Path(args.bundle), Path(args.image_root) if args.image_root else None
            queries = sorted(p for p in Path(args.query_dir).rglob("*") if p.suffix.lower() in (".jpg", ".png"))
            source = str(args.query_dir)
        else:
            gallery, queries, source = pick_images(80, args.queries)
            t = time.perf_counter()
            bundle, image_root = make_bundle(tmp, gallery)
            print(f"built a {len(gallery)}-image bundle in {time.perf_counter() - t:.1f} s", file=sys.stderr)
        queries = (queries * (args.queries // max(len(queries), 1) + 1))[: args.queries]

        empty = tmp / "empty.rrd"
        QueryTracer(empty).close()
        fixed = empty.stat().st_size

        times = {"none": [], "trace": [], "trace_no_thumbs": []}
        with Index.open(bundle) as index:
            for q in queries[:3]:  # warm-up: model session, cluster cache, rerun batcher
                index.query(str(q), visit=2)
            with QueryTracer(tmp / "t.rrd", image_root=image_root) as tr, QueryTracer(tmp / "n.rrd") as tn:
                timed_t, timed_n = Timed(tr), Timed(tn)
                for q in queries:
                    for name, tracer in (("none", None), ("trace", timed_t), ("trace_no_thumbs", timed_n)):
                        t = time.perf_counter()
                        index.query(str(q), visit=2, tracer=tracer)
                        times[name].append((time.perf_counter() - t) * 1000.0)
        n = len(queries)
        size_t, size_n = (tmp / "t.rrd").stat().st_size, (tmp / "n.rrd").stat().st_size
        per_t, per_n = (size_t - fixed) / n, (size_n - fixed) / n
        out = {
            "queries": n,
            "query_images": source,
            "latency": {k: summary(v) for k, v in times.items()},
            "overhead_ms_per_query": {
                "trace": round(statistics.fmean(times["trace"]) - statistics.fmean(times["none"]), 3),
                "trace_no_thumbs": round(statistics.fmean(times["trace_no_thumbs"]) - statistics.fmean(times["none"]), 3),
                "inside_log_query_trace": summary(timed_t.ms),
                "inside_log_query_no_thumbs": summary(timed_n.ms),
            },
            "rrd_bytes": {
                "fixed_blueprint_and_header": fixed,
                "trace_total": size_t, "trace_per_query": round(per_t),
                "no_thumbs_total": size_n, "no_thumbs_per_query": round(per_n),
                "trace_500_queries_estimate_MiB": round((fixed + 500 * per_t) / 2**20, 2),
            },
        }
    text = json.dumps(out, indent=2)
    print(text)
    if args.json:
        Path(args.json).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
