"""CNN input preprocessing: the cost of the resize to the network's input, and what a cheaper one changes.

    nice -n 10 python benchmarks/bench_cnn_resize.py --model effnet-int8.onnx [--images 120]

For ie_tower frames (every n-th of the given split's gallery, 1280 x 720), each variant makes the
(1, 3, S, S) input and the model's raw output (the pooled descriptor, before whitening):

* ``area_full``    -- ``cv2.resize(INTER_AREA)`` of the decoded frame (what ``cnn_input`` does today);
* ``linear_full``  -- ``INTER_LINEAR`` of the decoded frame;
* ``area_small`` / ``linear_small`` -- the same from the frame already downscaled to 640 px for the
  local features (that downscale is paid by the local-feature stage; only the second resize counts).

Reported per variant: median resize ms, median whole-preprocessing ms (resize + RGB + normalise),
and the cosine between its descriptor and ``area_full``'s (mean, 5th percentile, min).  The variants
are interleaved image by image.  Writes ``benchmarks/results/cnn_resize.json`` with date and load.
"""

from __future__ import annotations

import argparse
import csv
import datetime as dt
import json
import os
import sys
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_DATA = Path(os.environ.get("VFOREST_DATA", ROOT.parent / "shared" / "datasets")) / "ie_tower"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", type=Path, required=True)
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA)
    ap.add_argument("--images", type=int, default=120)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "cnn_resize.json")
    args = ap.parse_args(argv)
    from vforest.sdk.cnn import GlobalDescriber
    from vforest.sdk.features import load_image, resize_max_side

    cv2.setNumThreads(1)
    with open(args.data / "data" / "metadata" / "dataset.csv", newline="") as fh:
        rows = [r["image_path"] for r in csv.DictReader(fh) if r["split"] == "gallery"]
    rows = rows[:: max(1, len(rows) // args.images)][: args.images]
    desc = GlobalDescriber.from_model_file(args.model, threads=2)
    m = desc.descriptor
    s = int(m.input_size)
    mean, std = np.asarray(m.mean, np.float32), np.asarray(m.std, np.float32)

    def normalise(resized):
        x = (resized[:, :, ::-1].astype(np.float32) - mean) / std
        return np.ascontiguousarray(x.transpose(2, 0, 1)[None])

    variants = {
        "area_full": lambda full, small: cv2.resize(full, (s, s), interpolation=cv2.INTER_AREA),
        "linear_full": lambda full, small: cv2.resize(full, (s, s), interpolation=cv2.INTER_LINEAR),
        "area_small": lambda full, small: cv2.resize(small, (s, s), interpolation=cv2.INTER_AREA),
        "linear_small": lambda full, small: cv2.resize(small, (s, s), interpolation=cv2.INTER_LINEAR),
    }
    started = dt.datetime.now().isoformat(timespec="seconds")
    load0 = os.getloadavg()
    t_resize = {k: [] for k in variants}
    t_pre = {k: [] for k in variants}
    outs = {k: [] for k in variants}
    for path in rows:
        full = load_image(args.data / "data" / path)
        small, _ = resize_max_side(full, 640)
        for k, fn in variants.items():
            t0 = time.perf_counter()
            r = fn(full, small)
            t1 = time.perf_counter()
            x = normalise(r)
            t2 = time.perf_counter()
            t_resize[k].append((t1 - t0) * 1000.0)
            t_pre[k].append((t2 - t0) * 1000.0)
            outs[k].append(desc.raw(x)[0])
    ref = np.asarray(outs["area_full"])
    ref = ref / np.linalg.norm(ref, axis=1, keepdims=True)
    result = {"benchmark": "bench_cnn_resize", "started": started, "finished": dt.datetime.now().isoformat(timespec="seconds"),
              "loadavg_start": load0, "loadavg_end": os.getloadavg(), "cpus": os.cpu_count(), "images": len(rows),
              "model": {"architecture": m.architecture, "input_size": s, "quantization": m.quantization}, "variants": {}}
    for k in variants:
        o = np.asarray(outs[k])
        o = o / np.linalg.norm(o, axis=1, keepdims=True)
        cos = (o * ref).sum(axis=1)
        result["variants"][k] = {"resize_ms_median": round(float(np.median(t_resize[k])), 3),
                                 "preprocess_ms_median": round(float(np.median(t_pre[k])), 3),
                                 "cosine_vs_area_full": {"mean": round(float(cos.mean()), 5),
                                                         "p5": round(float(np.percentile(cos, 5)), 5),
                                                         "min": round(float(cos.min()), 5)}}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
