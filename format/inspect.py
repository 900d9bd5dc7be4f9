"""`vforest inspect BUNDLE [--json]`: header, model, clusters, sections; verifies every checksum."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any, Optional

from .errors import BundleError
from .layout import FORMAT_VERSION
from .reader import Bundle, open_bundle
from .text import printable, strict_json

RANDOM_INIT_WARNING = (
    "WARNING: RANDOM-INIT WEIGHTS - this bundle's CNN was NOT trained; global descriptors "
    "(and cluster routing) are meaningless for real place recognition"
)


def describe(b: Bundle) -> dict[str, Any]:
    """Everything `inspect` reports, as JSON-ready data (after a full verify)."""
    b.verify()
    h = b.header
    m = b.model
    g = b.global_config
    d = b.decomposition
    onnx = b.onnx_model_bytes()
    return {
        "path": b.path,
        "format_version": f"{h.version_major}.{h.version_minor}",
        "reader_version": f"{FORMAT_VERSION[0]}.{FORMAT_VERSION[1]}",
        "header": {
            "file_size": h.file_size,
            "metadata_offset": h.metadata_offset,
            "metadata_length": h.metadata_length,
            "section_table_offset": h.section_table_offset,
            "section_count": h.section_count,
            "header_crc32": f"{h.header_crc32:08x}",
        },
        "producer": b.producer,
        "created_unix": b.created_unix,
        "model": {
            "architecture": m.architecture,
            "weights": m.weights,
            "random_init": m.is_random_init,
            "input_size": m.input_size,
            "mean": list(m.mean),
            "std": list(m.std),
            "pooling": m.pooling,
            "gem_p": m.gem_p,
            "output_dim": m.output_dim,
            "quantization": m.quantization,
            "onnx_sha256": m.onnx_sha256,
            "input_name": m.input_name,
            "output_name": m.output_name,
            "embedded_onnx_bytes": None if onnx is None else len(onnx),
        },
        "global_config": {
            "preset": g.preset,
            "distance": g.distance,
            "l2_normalize": g.l2_normalize,
            "dim": g.dim,
            "whitening": g.whitening_matrix is not None,
            "cnn_input": g.cnn_input,
        },
        "local_config": {**vars(b.local_config), "view_scales": list(b.local_config.view_scales)},
        "decomposition": {
            "algorithm": d.algorithm,
            "k": d.k,
            "distance": d.distance,
            "balance": d.balance,
            "distortion": d.distortion,
            "seed": d.seed,
            "cluster_sizes": [int(x) for x in d.cluster_sizes],
        },
        "n_images": b.n_images,
        "n_clusters": b.n_clusters,
        "n_guests": b.n_guests,  # format 1.5: images indexed by a cluster besides their own (per cluster: guest_count)
        "clusters": [vars(b.cluster_info(i)) for i in range(b.n_clusters)],
        "sections": [
            {
                "index": s.index,
                "name": s.name,
                "offset": s.offset,
                "length": s.length,
                "codec": s.codec,
                "uncompressed_length": s.uncompressed_length,
                "dtype": s.dtype,
                "shape": list(s.shape),
                "crc32": f"{s.crc32:08x}",
            }
            for s in b.sections
        ],
        "checksums": "ok",
        "hierarchy": _hierarchy_info(b),
        "routing": _routing_info(b),
        "verification": _verification_info(b),
    }


def _verification_info(b: Bundle) -> Optional[dict[str, Any]]:
    vm = b.verification
    if vm is None:
        return None

    def logistic(names, coefficients) -> Optional[dict[str, float]]:  # coefficients[0] is the intercept
        if not names:
            return None
        return {"intercept": float(coefficients[0]), **{n: float(c) for n, c in zip(names, coefficients[1:])}}

    return {"geometric_model": vm.geometric_model, "threshold_px": float(vm.threshold_px), "top_n": int(vm.top_n),
            "fusion": logistic(vm.fusion_features, vm.fusion_coefficients),
            "confidence": logistic(vm.confidence_features, vm.confidence_coefficients)}


#: Keys of Routing.self_check_json that inspect summarises, in print order.
SELF_CHECK_KEYS = ("reach_at_1", "r_at_1", "reach_auto", "mean_visit_auto", "queries", "new_walk_reach_at_1",
                   "new_walk_r_at_1", "new_walk_reach_auto", "new_walk_mean_visit_auto", "new_walk_queries")


def _routing_info(b: Bundle) -> Optional[dict[str, Any]]:
    r = b.routing
    if r is None:
        return None
    a = r.aggregate
    check = json.loads(r.self_check_json)  # the reader checked it is a JSON object
    return {
        "router": r.router,
        "aggregate": None if a is None else {"kind": a.kind, "n_words": int(a.codebook.shape[0]),
                                             "input_dim": int(a.codebook.shape[1]), "dim": a.dim},
        "auto_images": r.auto_images,
        "auto_max_visit": r.auto_max_visit,
        # auto_images >= n_images: the build had nothing to fit the rule on (SPEC.md §3.5), so "auto" is a fallback
        "auto_fitted": r.auto_images < b.n_images,
        "self_check": {k: check[k] for k in SELF_CHECK_KEYS if k in check},
    }


def _hierarchy_info(b: Bundle) -> Optional[dict[str, Any]]:
    hi = b.hierarchy
    if hi is None:
        return None
    return {
        "levels": [{"name": n, "values": len(v), "reliability": r, "first_values": list(v[:5])}
                   for n, v, r in zip(hi.level_names, hi.values, hi.reliabilities())],
        "transit_images": int((hi.image_flags & 1).sum()),
        "walks": len(hi.walk_names),
        "walk_evidence_exponent": float(hi.walk_evidence_exponent),
    }


def _human(n: int) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024  # type: ignore[assignment]
    return str(n)


def _print_text(info: dict[str, Any], out: Any) -> None:
    # every string here may come from the bundle: print each line with control characters escaped
    p = lambda *a: print(printable(" ".join(str(x) for x in a)), file=out)  # noqa: E731
    m, h = info["model"], info["header"]
    p(f"bundle        {info['path']}")
    p(f"format        {info['format_version']} (reader {info['reader_version']})")
    p(f"file size     {h['file_size']} bytes ({_human(h['file_size'])}); metadata {h['metadata_length']} B at {h['metadata_offset']}; "
      f"{h['section_count']} sections; header crc32 {h['header_crc32']}")
    p(f"producer      {info['producer']}  (created_unix {info['created_unix']})")
    if m["random_init"]:
        p("!" * 100)
        p(RANDOM_INIT_WARNING)
        p("!" * 100)
    p(f"model         {m['architecture']} weights={m['weights']} input={m['input_size']} pooling={m['pooling']} "
      f"out_dim={m['output_dim']} {m['quantization']} sha256={m['onnx_sha256'][:16]}... "
      f"embedded_onnx={'no' if m['embedded_onnx_bytes'] is None else _human(m['embedded_onnx_bytes'])}")
    g = info["global_config"]
    p(f"global desc   preset={g['preset']} dim={g['dim']} distance={g['distance']} l2_normalize={g['l2_normalize']} whitening={g['whitening']} cnn_input={g.get('cnn_input', 'frame')}")
    lc = info["local_config"]
    if lc["kind"] == "orb":
        p(f"local feats   orb max_features={lc['max_features']} max_side={lc['max_side']} layout={lc['descriptor_layout']} "
          f"({lc['descriptor_dim']} bytes, Hamming; binary trees) scale_factor={lc['orb_scale_factor']:g} "
          f"levels={lc['orb_n_levels']} fast_threshold={lc['orb_fast_threshold']}")
    else:
        views = ",".join(f"{v:g}" for v in lc.get("view_scales") or (1.0,))
        p(f"local feats   {lc['kind']} max_features={lc['max_features']} max_side={lc['max_side']} rootsift={lc['rootsift']} "
          f"views={views}" + (" (scale-space, format 1.4; max_features per view)" if lc.get("view_scales") else ""))
    d = info["decomposition"]
    p(f"decomposition {d['algorithm']} k={d['k']} distance={d['distance']} balance={d['balance']:.3f} distortion={d['distortion']:.4g} seed={d['seed']}")
    n_guests = info.get("n_guests", 0)
    guests = f"   guests {n_guests} ({n_guests / max(info['n_images'], 1):.2f} per image, boundary redundancy)" if n_guests else ""
    p(f"images        {info['n_images']}   clusters {info['n_clusters']}{guests}")
    p(f"  {'cluster':>7} {'start':>8} {'count':>7} {'guests':>7} {'words':>8} {'nodes':>8} {'postings':>10} {'b':>3} {'L':>3} "
      f"{'score_mean':>10} {'score_std':>9} {'decoded':>10}")
    for i, c in enumerate(info["clusters"]):
        p(f"  {i:>7} {c['image_start']:>8} {c['image_count']:>7} {c.get('guest_count', 0):>7} {c['n_words']:>8} {c['n_nodes']:>8} "
          f"{c['nnz']:>10} {c['branching']:>3} {c['depth']:>3} {c['score_mean']:>10.4g} {c['score_std']:>9.4g} "
          f"{_human(c['decoded_bytes']):>10}")
    hi = info.get("hierarchy")
    if hi:
        p("levels        " + " / ".join(f"{lv['name']} ({lv['values']} values, reliability {lv['reliability']:.2f})"
                                         for lv in hi["levels"])
          + f"; {hi['transit_images']} transit images; {hi['walks']} walks; "
          f"walk evidence exponent {hi['walk_evidence_exponent']:.2f}")
    ro = info.get("routing")
    if ro:
        a = ro["aggregate"]
        agg = "none (CNN only)" if a is None else f"{a['kind']} {a['n_words']} words x {a['input_dim']} -> dim {a['dim']}"
        check = " ".join(f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}" for k, v in ro["self_check"].items()) or "none"
        auto = (f"auto_images={ro['auto_images']} auto_max_visit={ro['auto_max_visit']}" if ro["auto_fitted"] else
                f"auto=not fitted (the build had no held-out frame with another image of its place): visits the "
                f"{ro['auto_max_visit']} nearest cluster(s)")
        p(f"routing       router={ro['router']} aggregate={agg} {auto}; self-check {check}")
    ve = info.get("verification")
    if ve:
        def weights(model) -> str:
            return "not fitted" if model is None else " ".join(f"{k}={v:.3g}" for k, v in model.items())

        p(f"verification  {ve['geometric_model']} {ve['threshold_px']:g} px, top {ve['top_n']}; "
          f"fusion {weights(ve['fusion'])}; confidence {weights(ve['confidence'])}")
    p("sections")
    p(f"  {'#':>4} {'name':<34} {'offset':>12} {'stored':>11} {'codec':<5} {'decoded':>11} {'dtype':<4} {'shape':<16} crc32")
    for s in info["sections"]:
        p(f"  {s['index']:>4} {s['name']:<34} {s['offset']:>12} {_human(s['length']):>11} {s['codec']:<5} "
          f"{_human(s['uncompressed_length']):>11} {s['dtype']:<4} {str(tuple(s['shape'])):<16} {s['crc32']}")
    p("checksums     all ok")
    sig = info.get("signature")
    if sig is not None:
        p(f"signature     {sig['status']}" + (f"  signer {sig['signer']}" if sig.get("signer") else ""))


def signature_summary(bundle_path: str) -> dict[str, Any]:
    """Who signed the bundle (``BUNDLE.sig``) and whether the signature matches its bytes."""
    from .signing import SignatureError, SigningUnavailableError, read_signature, verify_bundle

    try:
        sig = read_signature(bundle_path)
    except SignatureError as exc:
        return {"status": f"unreadable ({exc})", "signer": None}
    if sig is None:
        return {"status": "none (unsigned)", "signer": None}
    out = {"signer": sig.fingerprint, "file": sig.path}
    try:  # checks the signature against the key it names: integrity since signing, not trust
        verify_bundle(bundle_path, [sig.public_key])
        out["status"] = "valid Ed25519 signature"
    except SigningUnavailableError:
        out["status"] = "present, not verified (install vforest[sign])"
    except SignatureError as exc:
        out["status"] = f"INVALID ({exc})"
    return out


def main(argv: Optional[list[str]] = None) -> int:
    ap = argparse.ArgumentParser(prog="vforest inspect", description="Print a bundle's header, model, clusters and sections; verify every checksum.")
    ap.add_argument("bundle", help="path to a .vfb bundle")
    ap.add_argument("--json", action="store_true", help="print JSON instead of text")
    args = ap.parse_args(argv)
    try:
        with open_bundle(args.bundle) as b:
            info = describe(b)
    except BundleError as exc:
        print(printable(f"vforest inspect: error: {exc}"), file=sys.stderr)
        return 2
    info["signature"] = signature_summary(args.bundle)
    if args.json:
        print(strict_json(info, indent=2))
    else:
        _print_text(info, sys.stdout)
    if info["model"]["random_init"]:
        print(RANDOM_INIT_WARNING, file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
