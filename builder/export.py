"""`vforest export-model`: VGG16 / EfficientNet-Lite0 -> ONNX (pooling in the graph) -> int8 QDQ.

The exported file carries its :class:`~vforest.format.model.ModelDescriptor` (all
fields but ``onnx_sha256``, which is the hash of the file itself) as ONNX metadata
under the key ``vforest.model``; :func:`vforest.sdk.cnn.read_model_descriptor`
reads it back with onnxruntime only.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import hashlib
import io
import json
import os
import sys
import tempfile
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vforest.format.atomic import write_atomic
from vforest.format.model import LocalFeatureConfig, ModelDescriptor
from vforest.sdk.features import ImageError, prepare_image
from vforest.sdk.features import cnn_input as network_input

from .backbones import ARCHITECTURES, POOLINGS, BackboneError, build_descriptor_net
from .extract import CNN_INPUT, CNN_INPUTS, MAX_SIDE_RANGE
from .quantize import QUANTIZATION_LABEL, quantize_int8

METADATA_KEY = "vforest.model"
IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".bmp", ".ppm", ".pgm", ".tif", ".tiff", ".webp")
ONNX_OPSET = 17


class ExportError(ValueError):
    """The export could not be done (bad arguments, no calibration images, exporter failure)."""


@dataclass
class ExportResult:
    model: ModelDescriptor  # describes the file written at `path`
    path: str
    report: dict = field(default_factory=dict)  # fp32 vs int8 agreement, latencies, settings

    def to_json(self) -> str:
        return json.dumps({"model": dataclasses.asdict(self.model), "path": self.path, "report": self.report}, indent=2)


def list_images(directory: str | os.PathLike) -> list[str]:
    """All image files under `directory` (recursive), sorted."""
    directory = os.fspath(directory)
    if not os.path.isdir(directory):
        raise ExportError(f"calibration image folder not found: {directory}")
    found = []
    for root, dirs, files in os.walk(directory):
        dirs.sort()
        for name in files:
            if name.lower().endswith(IMAGE_EXTENSIONS):
                found.append(os.path.join(root, name))
    found.sort()
    return found


def sample_evenly(paths: list, count: int) -> list:
    """`count` items spread evenly over `paths` (deterministic)."""
    if count <= 0 or len(paths) <= count:
        return list(paths)
    idx = np.linspace(0, len(paths) - 1, count).round().astype(int)
    return [paths[i] for i in np.unique(idx)]


def _sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def descriptor_metadata(model: ModelDescriptor) -> str:
    d = dataclasses.asdict(model)
    d.pop("onnx_sha256", None)
    d["mean"] = list(d["mean"])
    d["std"] = list(d["std"])
    return json.dumps(d, sort_keys=True)


def _export_onnx(net, path: str, input_size: int, *, constant_folding: bool = True) -> None:
    import torch

    x = torch.zeros(1, 3, input_size, input_size)
    with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
        warnings.simplefilter("ignore")
        try:
            torch.onnx.export(
                net,
                (x,),
                path,
                input_names=["image"],
                output_names=["descriptor"],
                dynamic_axes={"image": {0: "batch"}, "descriptor": {0: "batch"}},
                opset_version=ONNX_OPSET,
                do_constant_folding=constant_folding,
                dynamo=False,
            )
        except Exception as exc:
            raise ExportError(f"torch.onnx.export failed: {type(exc).__name__}: {exc}") from None


def _finalise(src: str, dst: str, model: ModelDescriptor, extra_meta: dict) -> bytes:
    """Attach the descriptor metadata, write `dst` atomically, return its bytes."""
    import onnx

    # load_external_data=False: a tensor kept in an external file stays a reference and is refused below
    proto = onnx.load(src, load_external_data=False)
    del proto.metadata_props[:]
    entries = {METADATA_KEY: descriptor_metadata(model), **extra_meta}
    for k in sorted(entries):
        p = proto.metadata_props.add()
        p.key, p.value = k, entries[k]
    proto.producer_name = "vforest-export"
    proto.doc_string = f"vforest global descriptor: {model.architecture} {model.pooling} {model.quantization} ({model.weights})"
    data = proto.SerializeToString()
    _check_self_contained(data)
    write_atomic(dst, data)
    return data


def _check_self_contained(data: bytes) -> None:
    from vforest.sdk.cnn import CnnError, check_self_contained

    try:
        check_self_contained(data)
    except CnnError as exc:
        raise ExportError(str(exc)) from None


def _session(path_or_bytes, threads: int = 2):
    import onnxruntime as ort

    from vforest.sdk.cnn import CnnError, check_threads

    try:
        threads = check_threads(threads)
    except CnnError as exc:
        raise ExportError(str(exc)) from None
    data = Path(path_or_bytes).read_bytes() if isinstance(path_or_bytes, (str, os.PathLike)) else bytes(path_or_bytes)
    _check_self_contained(data)
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.log_severity_level = 3
    return ort.InferenceSession(data, sess_options=so, providers=["CPUExecutionProvider"])


def _run_all(sess, inputs: list[np.ndarray]) -> np.ndarray:
    return np.concatenate([sess.run(["descriptor"], {"image": x})[0] for x in inputs], axis=0)


def _stats(times: list[float]) -> dict:
    t = np.asarray(times)
    return {"median_ms": round(float(np.median(t)), 3), "mean_ms": round(float(t.mean()), 3),
            "min_ms": round(float(t.min()), 3), "runs": int(t.size)}


def latency_ms(sessions: dict, x: np.ndarray, runs: int = 10, warmup: int = 2) -> dict:
    """Batch latency of each session on input `x`, runs interleaved (so all see the same machine load)."""
    for _ in range(warmup):
        for sess in sessions.values():
            sess.run(["descriptor"], {"image": x})
    times: dict[str, list[float]] = {k: [] for k in sessions}
    for _ in range(max(1, int(runs))):
        for k, sess in sessions.items():
            t0 = time.perf_counter()
            sess.run(["descriptor"], {"image": x})
            times[k].append((time.perf_counter() - t0) * 1000.0)
    return {k: _stats(v) for k, v in times.items()}


def _loadavg() -> float | None:
    try:
        return round(os.getloadavg()[0], 2)
    except (OSError, AttributeError):  # pragma: no cover - not on every platform
        return None


def cosine_rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a = a.astype(np.float64)
    b = b.astype(np.float64)
    na = np.linalg.norm(a, axis=1)
    nb = np.linalg.norm(b, axis=1)
    denom = np.maximum(na * nb, 1e-30)
    return (a * b).sum(axis=1) / denom


def descriptor_agreement(ref: np.ndarray, test: np.ndarray) -> dict:
    """How well `test` descriptors (int8) reproduce `ref` (fp32), row by row.

    ``cosine_*``: cosine of the raw descriptors.  Raw pooled CNN descriptors share a large
    common component, which flatters the cosine, so ``centred_cosine_*`` subtracts the fp32
    mean descriptor of the sample from both first, and ``top1_neighbour_agreement`` is the
    fraction of images whose nearest other image (cosine) is the same under both.
    """
    cos = cosine_rows(ref, test)
    out = {
        "images": int(cos.size),
        "cosine_mean": float(cos.mean()),
        "cosine_min": float(cos.min()),
        "cosine_median": float(np.median(cos)),
    }
    if ref.shape[0] >= 3:
        mu = ref.astype(np.float64).mean(axis=0, keepdims=True)
        ccos = cosine_rows(ref - mu, test - mu)
        out["centred_cosine_mean"] = float(ccos.mean())
        out["centred_cosine_min"] = float(ccos.min())

        def top1(x):
            x = x.astype(np.float64)
            x = x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-30)
            sim = x @ x.T
            np.fill_diagonal(sim, -np.inf)
            return sim.argmax(axis=1)

        out["top1_neighbour_agreement"] = float((top1(ref) == top1(test)).mean())
    return out


def calibration_input(image, descriptor: ModelDescriptor, max_side: int, cnn_input: str) -> np.ndarray:
    """(1, 3, S, S) network input of one calibration image: what ``Index.describe`` feeds the CNN for a query of a
    bundle built with ``max_side`` and ``cnn_input``."""
    return network_input(prepare_image(image, int(max_side), cnn_input, exif_orientation=True).cnn_image, descriptor)


def export_model(
    arch: str,
    out_path: str | os.PathLike,
    *,
    weights: str | os.PathLike | None = None,
    random_init_seed: int | None = None,
    calibration_images: list | None = None,
    pooling: str = "gem",
    input_size: int = 224,
    quantize: bool = True,
    allow_unverified_weights: bool = False,
    gem_p: float = 3.0,
    max_calibration_images: int = 32,
    activation_type: str = "quint8",
    calibrate_method: str = "minmax",
    latency_runs: int = 10,
    threads: int = 2,
    keep_fp32: str | os.PathLike | None = None,
    evaluate: bool = True,
    max_side: int = LocalFeatureConfig.max_side,
    cnn_input: str = CNN_INPUT,
) -> ExportResult:
    """Export `arch` with `pooling` in the graph to ONNX at `out_path` (int8 QDQ unless quantize=False).

    ``calibration_images`` is a list of image paths (or BGR arrays) from the installation, or a
    folder; at most ``max_calibration_images`` of them, spread evenly, are used;
    they calibrate the int8 ranges and are used to report fp32 vs int8 agreement
    (cosine of the raw descriptors) and latencies (batch 1, ``threads`` intra-op threads).
    Each is prepared as the runtime prepares a query of a bundle built with ``max_side`` and
    ``cnn_input`` (defaults: the build's; :func:`calibration_input`).
    """
    t_start = time.perf_counter()
    if arch not in ARCHITECTURES:
        raise ExportError(f"unknown architecture {arch!r}; choose one of {', '.join(ARCHITECTURES)}")
    if pooling not in POOLINGS:
        raise ExportError(f"unknown pooling {pooling!r}; choose one of {', '.join(POOLINGS)}")
    out_path = os.fspath(out_path)
    out_dir = os.path.dirname(os.path.abspath(out_path))
    if not os.path.isdir(out_dir):
        raise ExportError(f"output folder does not exist: {out_dir}")
    if isinstance(calibration_images, (str, os.PathLike)):  # a folder: all images under it
        calibration_images = list_images(calibration_images)
    calibration_images = list(calibration_images or [])
    if int(max_calibration_images) < 1:
        raise ExportError(f"the calibration sample needs at least 1 image, got {max_calibration_images}")
    if quantize and not calibration_images:
        raise ExportError("int8 quantisation needs calibration images (--calibration-images DIR), or pass --no-quantize")
    if cnn_input not in CNN_INPUTS:
        raise ExportError(f"unknown cnn_input {cnn_input!r}; use one of {', '.join(CNN_INPUTS)}")
    lo, hi = MAX_SIDE_RANGE
    if isinstance(max_side, bool) or not isinstance(max_side, int) or not lo <= max_side <= hi:
        raise ExportError(f"max_side must be in {lo}..{hi} pixels, got {max_side!r}")

    try:
        built = build_descriptor_net(
            arch,
            weights=weights,
            random_init_seed=random_init_seed,
            pooling=pooling,
            input_size=int(input_size),
            gem_p=gem_p,
            allow_unverified_weights=allow_unverified_weights,
        )
    except BackboneError as exc:
        raise ExportError(str(exc)) from None

    provisional = ModelDescriptor(
        architecture=arch,
        weights=built.weights_label,
        input_size=int(input_size),
        mean=tuple(float(v) for v in built.mean),
        std=tuple(float(v) for v in built.std),
        pooling=pooling,
        output_dim=built.output_dim,
        quantization=QUANTIZATION_LABEL if quantize else "fp32",
        onnx_sha256="",
        gem_p=float(gem_p),
    )

    # Preprocess the calibration sample exactly like the runtime does.
    sample = sample_evenly(calibration_images, int(max_calibration_images))
    inputs, used, skipped = [], [], []
    for item in sample:
        try:
            inputs.append(calibration_input(item, provisional, max_side, cnn_input))
            used.append(os.fspath(item) if not isinstance(item, np.ndarray) else "<array>")
        except ImageError as exc:
            skipped.append(str(exc))
    if quantize and not inputs:
        raise ExportError(f"none of the {len(sample)} calibration images could be read: {skipped[:3]}")

    report: dict = {
        "architecture": arch,
        "weights": built.weights_label,
        "weights_sha256": built.weights_sha256,
        "random_init": provisional.is_random_init,
        "pooling": pooling,
        "gem_p": float(gem_p),
        "input_size": int(input_size),
        "output_dim": built.output_dim,
        "onnx_opset": ONNX_OPSET,
        "calibration": {"requested": len(calibration_images), "used": len(inputs), "skipped": skipped,
                        "files": used, "max_side": int(max_side), "cnn_input": cnn_input},
    }

    with tempfile.TemporaryDirectory(prefix="vforest-export-") as tmp:
        fp32_path = os.path.join(tmp, "fp32.onnx")
        t0 = time.perf_counter()
        # VGG16 has nothing to fold and folding copies its 59 MB of weights (slow); onnxruntime optimises anyway.
        _export_onnx(built.net, fp32_path, int(input_size), constant_folding=(arch != "vgg16"))
        report["export_s"] = round(time.perf_counter() - t0, 3)

        final_src = fp32_path
        if quantize:
            int8_path = os.path.join(tmp, "int8.onnx")
            t0 = time.perf_counter()
            report["quantization"] = quantize_int8(
                fp32_path, int8_path, inputs, activation_type=activation_type, calibrate_method=calibrate_method
            )
            report["quantize_s"] = round(time.perf_counter() - t0, 3)
            final_src = int8_path
        else:
            report["quantization"] = {"format": "fp32"}

        if evaluate and inputs:
            import torch

            fp32_sess = _session(fp32_path, threads)
            fp32_out = _run_all(fp32_sess, inputs)
            with torch.no_grad():
                probe = inputs[: min(4, len(inputs))]
                torch_out = built.net(torch.from_numpy(np.concatenate(probe, axis=0))).numpy()
            scale = float(np.abs(torch_out).max()) or 1.0
            report["torch_vs_onnx_fp32_max_abs_rel"] = float(np.abs(torch_out - fp32_out[: len(probe)]).max() / scale)
            sessions = {"fp32": fp32_sess}
            if quantize:
                int8_sess = _session(final_src, threads)
                int8_out = _run_all(int8_sess, inputs)
                report["agreement"] = descriptor_agreement(fp32_out, int8_out)
                sessions["int8"] = int8_sess
            lat = latency_ms(sessions, inputs[0], latency_runs)
            if quantize:
                lat["speedup"] = round(lat["fp32"]["median_ms"] / max(lat["int8"]["median_ms"], 1e-9), 3)
            report["latency_batch1"] = {"threads": int(threads), "load_average_1min": _loadavg(), **lat}
            report["fp32_bytes"] = os.path.getsize(fp32_path)

        if keep_fp32 is not None and quantize:
            fp32_model = dataclasses.replace(provisional, quantization="fp32")
            data = _finalise(fp32_path, os.fspath(keep_fp32), fp32_model, {})
            report["fp32_path"] = os.fspath(keep_fp32)
            report["fp32_sha256"] = _sha256_bytes(data)

        data = _finalise(final_src, out_path, provisional, {})
    model = dataclasses.replace(provisional, onnx_sha256=_sha256_bytes(data))
    report["onnx_bytes"] = len(data)
    report["onnx_sha256"] = model.onnx_sha256
    report["total_s"] = round(time.perf_counter() - t_start, 3)
    return ExportResult(model=model, path=out_path, report=report)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="vforest export-model",
        description="Export VGG16 / EfficientNet-Lite0 with pooling in the graph to ONNX, int8 QDQ by default.",
    )
    p.add_argument("--arch", required=True, choices=ARCHITECTURES)
    src = p.add_mutually_exclusive_group()
    src.add_argument("--weights", metavar="PATH", help="VGG16: torchvision's vgg16-397923af.pth (sha256-checked)")
    src.add_argument("--random-init", action="store_true", help="untrained network (labelled random-init:seed=N)")
    p.add_argument("--seed", type=int, default=0, help="seed for --random-init (default 0)")
    p.add_argument("--allow-unverified-weights", action="store_true",
                   help="load a VGG16 checkpoint whose sha256 is not torchvision's (labelled unverified:<sha>)")
    p.add_argument("--calibration-images", metavar="DIR", help="folder of the installation's own images (recursive)")
    p.add_argument("--calibration-count", type=int, default=32, help="images sampled for calibration (default 32)")
    p.add_argument("--pooling", choices=POOLINGS, default="gem")
    p.add_argument("--gem-p", type=float, default=3.0)
    p.add_argument("--input-size", type=int, default=224)
    p.add_argument("--no-quantize", action="store_true", help="write the fp32 model")
    p.add_argument("--activations", choices=("quint8", "qint8"), default="quint8")
    p.add_argument("--calibrate-method", choices=("minmax", "entropy", "percentile"), default="minmax")
    p.add_argument("--max-side", type=int, default=LocalFeatureConfig.max_side,
                   help="calibration images are prepared as for a bundle built with this --max-side (default %(default)s)")
    p.add_argument("--cnn-input", choices=CNN_INPUTS, default=CNN_INPUT,
                   help="... and this --cnn-input (default %(default)s)")
    p.add_argument("--keep-fp32", metavar="PATH", help="also write the fp32 model here")
    p.add_argument("--threads", type=int, default=2, help="threads for the latency measurement (default 2)")
    p.add_argument("--report", metavar="PATH", help="write the export report (JSON) here")
    p.add_argument("-o", "--output", required=True, metavar="MODEL.onnx")
    return p


def _check_outputs(args) -> None:
    """Every output path writable and distinct, before the export's work (minutes, with calibration)."""
    from vforest.format.atomic import check_output_path

    outputs = [p for p in (args.output, args.report, args.keep_fp32) if p]
    for p in outputs:
        check_output_path(p)
    resolved = [Path(p).resolve() for p in outputs]
    if len(set(resolved)) != len(resolved):
        raise ExportError("-o, --report and --keep-fp32 must be different files")
    if args.weights and Path(args.weights).resolve() in resolved:
        raise ExportError(f"an output path is the --weights file {args.weights}; it would be overwritten")


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    _check_outputs(args)
    if args.arch == "vgg16" and not args.weights and not args.random_init:
        raise ExportError("vgg16 needs --weights PATH (torchvision's vgg16-397923af.pth) or --random-init [--seed N]")
    quantize = not args.no_quantize
    images: list[str] = []
    if args.calibration_images:
        images = list_images(args.calibration_images)
        if not images:
            raise ExportError(f"no images found under {args.calibration_images}")
    elif quantize:
        raise ExportError("int8 quantisation needs --calibration-images DIR (or pass --no-quantize)")
    images = sample_evenly(images, args.calibration_count)
    result = export_model(
        args.arch,
        args.output,
        weights=args.weights,
        random_init_seed=args.seed if args.random_init else None,
        calibration_images=images,
        pooling=args.pooling,
        input_size=args.input_size,
        quantize=quantize,
        allow_unverified_weights=args.allow_unverified_weights,
        gem_p=args.gem_p,
        max_calibration_images=args.calibration_count,
        activation_type=args.activations,
        calibrate_method=args.calibrate_method,
        threads=args.threads,
        keep_fp32=args.keep_fp32,
        max_side=args.max_side,
        cnn_input=args.cnn_input,
    )
    if args.report:
        write_atomic(args.report, result.to_json() + "\n")
    m, r = result.model, result.report
    print(f"wrote {result.path}: {m.architecture} {m.pooling} -> {m.output_dim}-D, {m.quantization}, weights {m.weights}")
    if m.is_random_init:
        print("WARNING: random-init weights: descriptors carry no learned semantics (for tests / baselines only)")
    if "agreement" in r:
        a = r["agreement"]
        print(f"fp32 vs int8 cosine on {a['images']} calibration images: mean {a['cosine_mean']:.4f}, min {a['cosine_min']:.4f}")
    if "latency_batch1" in r:
        lat = r["latency_batch1"]
        line = f"latency (batch 1, {lat['threads']} threads): fp32 {lat['fp32']['median_ms']:.1f} ms"
        if "int8" in lat:
            line += f", int8 {lat['int8']['median_ms']:.1f} ms (x{lat['speedup']:.2f})"
        print(line)
    print(f"onnx sha256 {m.onnx_sha256}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
