"""Quickstart: build a place-recognition index from the shipped sample and ask "where am I?".

    python examples/quickstart.py [--out out/quickstart] [--arch efficientnet-lite0|vgg16]

1. exports the CNN (EfficientNet-Lite0 with its real ImageNet weights, shipped by a
   PyPI package) to ONNX and quantises it to int8, calibrated on the sample's own images;
2. builds a vocabulary-forest bundle from `examples/data/gallery` + `gallery.csv`;
3. opens the bundle with the on-device SDK and queries the held-back frames,
   printing the predicted place, the top hits and per-stage timings.
"""

from __future__ import annotations

import argparse
import csv
import sys
import time
from pathlib import Path

from vforest.sdk.query import visit_arg

HERE = Path(__file__).resolve().parent
DATA = HERE / "data"


def build_sample_index(out: Path, arch: str = "efficientnet-lite0", clusters: int = 3, depth: int = 3,
                       quiet: bool = False, features: str | None = None) -> Path:
    """Export the model and build the sample bundle; returns the bundle path (reused if present)."""
    from vforest.builder.build import BuildConfig, build_bundle
    from vforest.builder.export import export_model

    out.mkdir(parents=True, exist_ok=True)
    model_path = out / f"{arch}-int8.onnx"
    bundle_path = out / ("sample.vfb" if features is None else f"sample_{features}.vfb")  # None: the build default
    gallery = sorted((DATA / "gallery").glob("*.jpg"))
    if not model_path.exists():
        t0 = time.perf_counter()
        kwargs = {"random_init_seed": 0} if arch == "vgg16" else {}
        result = export_model(arch, model_path, calibration_images=gallery[::2], pooling="gem", input_size=224, **kwargs)
        if not quiet:
            print(f"[1/3] exported {arch} -> {model_path.name} ({result.model.quantization}, weights {result.model.weights}) "
                  f"in {time.perf_counter() - t0:.1f} s")
    if not bundle_path.exists():
        t0 = time.perf_counter()
        # 81 frames in 3 clusters: about 27 images per cluster, so 10^3 words per tree
        # (branching 10, depth 3) is plenty; installations of thousands of frames use depth 4.
        # places are floor/area paths: --levels floor,area lets the SDK answer "hallway, floor unknown"
        config = BuildConfig.preset("compact", clusters=clusters, depth=depth, levels=("floor", "area"),
                                    level_calibration_queries=40,
                                    **({"features": features} if features is not None else {}))
        report = build_bundle(DATA / "gallery", bundle_path, metadata_csv=DATA / "gallery.csv", model_path=model_path,
                              config=config, progress=not quiet)
        if not quiet:
            print(f"[2/3] built {bundle_path.name}: {report.summary() if hasattr(report, 'summary') else report} "
                  f"in {time.perf_counter() - t0:.1f} s")
    return bundle_path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("out/quickstart"))
    ap.add_argument("--arch", default="efficientnet-lite0", choices=["efficientnet-lite0", "vgg16"])
    ap.add_argument("--clusters", type=int, default=3, help="k of the decomposition")
    ap.add_argument("--depth", type=int, default=3, help="vocabulary tree depth (branching 10)")
    ap.add_argument("--features", choices=("orb", "rootsift"), default=None, help="local features (default: the build's, orb)")
    ap.add_argument("--visit", type=visit_arg, default="auto", metavar="L|auto",
                    help="clusters visited per query: 'auto' (default: the bundle's fitted rule, ended early by a "
                         "verified answer) or at most L")
    args = ap.parse_args(argv)

    from vforest.sdk import Index

    bundle_path = build_sample_index(args.out, args.arch, args.clusters, args.depth, features=args.features)
    queries = list(csv.DictReader(open(DATA / "queries.csv", newline="")))
    correct = 0
    with Index.open(bundle_path, threads=2) as index:
        print(f"[3/3] querying {len(queries)} held-back frames against {bundle_path.name}")
        for row in queries:
            res = index.query(DATA / "queries" / row["image"], top_k=5, visit=args.visit)
            ok = res.place == row["place"]
            correct += ok
            hits = ", ".join(f"{h.place}:{h.score:.3f}" for h in res.hits[:3])
            print(f"  {row['image']:<44} you are here: {res.place:<24} ({res.confidence:.2f}) "
                  f"{'OK ' if ok else 'MISS'} truth {row['place']:<24} top: {hits}  [{res.timings['total']:.0f} ms]")
    print(f"\n{correct}/{len(queries)} queries answered with the right place (Recall@1 {100.0 * correct / len(queries):.1f} %)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
