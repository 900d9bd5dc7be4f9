"""Cost of the hostile-input defences: decode bombs, OpenCV's own pixel limit, signature checks, ONNX scans.

Measured, each in fresh subprocesses where memory matters:

* ``load_image`` of a 2.6 MB PNG declaring 30000x30000 and of a JPEG declaring 60000x60000:
  outcome, wall time of the call and the child's peak RSS (``VmHWM``; ``ru_maxrss`` would carry the
  parent's peak over exec);
* the same two files through bare ``cv2.imdecode`` with ``OPENCV_IO_MAX_IMAGE_PIXELS`` unset and set
  to 80,000,000 (is OpenCV's own limit enforced before it allocates?);
* ``verify_bundle`` (SHA-256 of the whole file + Ed25519) on synthetic bundles of 1,200 and 12,000
  images (4096-D descriptors, 8 clusters), against ``open_bundle`` alone, interleaved in the same run;
* ``find_external_data`` on an exported model, when one is given.

Writes benchmarks/results/hostile_inputs.json (with the date and the load average).

    nice -n 10 python benchmarks/bench_hostile_inputs.py [--model model.onnx]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results" / "hostile_inputs.json"
sys.path.insert(0, str(HERE.parent / "tests"))


def _child(code: str, env: dict | None = None) -> dict:
    r = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, timeout=600,
                       env={**os.environ, **(env or {})})
    if r.returncode != 0:
        return {"child_failed": r.returncode, "stderr": r.stderr[-300:]}
    return json.loads(r.stdout.strip().splitlines()[-1])


LOAD = """
import json, resource, time
t = time.perf_counter()
outcome = "ok"
try:
    {call}
except BaseException as exc:
    outcome = f"{{type(exc).__module__}}.{{type(exc).__name__}}: {{str(exc).splitlines()[0][:160]}}"
dt = time.perf_counter() - t
print(json.dumps({{"outcome": outcome, "seconds": round(dt, 4),
                  "peak_rss_mb": round(int(next(l for l in open("/proc/self/status")
                                                 if l.startswith("VmHWM:")).split()[1]) / 1024, 1)}}))
"""


def bombs(tmp: Path) -> dict:
    import hostile_inputs as HI

    png = HI.png_bomb(tmp / "bomb.png")
    jpg = HI.jpeg_declaring(tmp / "bomb.jpg")
    out = {"png_bytes": png.stat().st_size, "jpg_bytes": jpg.stat().st_size}
    for name, path in (("png_30000x30000", png), ("jpeg_60000x60000", jpg)):
        pre = "from vforest.sdk.features import load_image\n"
        out[f"load_image_{name}"] = _child(pre + LOAD.format(call=f"load_image({str(path)!r})"))
        raw = "import cv2, numpy as np\nd = np.fromfile(%r, np.uint8)\n" % str(path)
        call = ("a = cv2.imdecode(d, cv2.IMREAD_UNCHANGED)\n"
                "    outcome = 'returned None' if a is None else 'decoded ' + str(a.shape)")
        out[f"cv2_imdecode_{name}_no_env"] = _child(raw + LOAD.format(call=call))
        out[f"cv2_imdecode_{name}_OPENCV_IO_MAX_IMAGE_PIXELS_80M"] = _child(
            raw + LOAD.format(call=call), env={"OPENCV_IO_MAX_IMAGE_PIXELS": "80000000"})
    return out


def signatures(tmp: Path) -> dict:
    import numpy as np

    from vforest.format import open_bundle, write_bundle
    from vforest.format.signing import generate_key_pair, sign_bundle, verify_bundle
    from vforest.format.testing import make_synthetic_content

    priv, pub, _ = generate_key_pair(tmp / "k")
    rows = []
    for n_images in (1200, 12000):
        c = make_synthetic_content(n_images=n_images, n_clusters=8, dim=4096, seed=1)
        path = tmp / f"b{n_images}.vfb"
        write_bundle(path, c, zstd_level=1)
        sign_bundle(path, priv)
        opens, verifies = [], []
        for _ in range(5):  # interleaved: open alone, then open + verify
            t = time.perf_counter()
            with open_bundle(path):
                pass
            opens.append(time.perf_counter() - t)
            t = time.perf_counter()
            with open_bundle(path) as b:
                verify_bundle(b, [pub])
            verifies.append(time.perf_counter() - t)
        rows.append({"bundle_bytes": path.stat().st_size, "open_ms_median": round(1000 * float(np.median(opens)), 2),
                     "open_plus_verify_ms_median": round(1000 * float(np.median(verifies)), 2)})
    return {"rows": rows}


def scan(model: Path | None) -> dict:
    if model is None:
        return {"skipped": "no --model given"}
    from vforest.sdk.onnx_scan import find_external_data

    data = model.read_bytes()
    times = []
    for _ in range(5):
        t = time.perf_counter()
        find_external_data(data)
        times.append(time.perf_counter() - t)
    return {"model": str(model), "bytes": len(data), "scan_ms_min": round(1000 * min(times), 2)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path, default=None, help="an exported .onnx model to scan")
    args = ap.parse_args()
    started = time.strftime("%Y-%m-%d %H:%M:%S %Z")
    load_before = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="vforest-hostile-") as d:
        tmp = Path(d)
        res = {"bombs": bombs(tmp), "signatures": signatures(tmp), "onnx_scan": scan(args.model)}
    res["measured"] = {"started": started, "loadavg_before": load_before, "loadavg_after": os.getloadavg(),
                       "cpus": os.cpu_count(), "python": sys.version.split()[0]}
    RESULTS.write_text(json.dumps(res, indent=2) + "\n")
    print(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
