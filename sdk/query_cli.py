"""`vforest query BUNDLE IMAGE... [options]`: answer "where am I?" for images.

Prints, per image, the predicted place and its confidence, the top hits and the
per-stage timings (or one JSON document with ``--json``).  ``--trace q.rrd`` also
writes a Rerun recording through ``vforest.viewer.QueryTracer`` (extra
``vforest[viewer]``; imported only when asked for).

Exit status: 0 when every image was answered, 1 when some image could not be read
(the others are still answered), 2 for a bad bundle / model / option.
"""

from __future__ import annotations

import argparse
import sys
from typing import Optional

from vforest.format.text import printable, strict_json
from vforest.sdk.features import ImageError
from vforest.sdk.index import Index
from vforest.sdk.result import QueryResult
from vforest.sdk.query import VISIT_HELP, OptionsError, check_search_flags, visit_arg


class TraceUnavailableError(OSError):
    """--trace was given but the viewer extra is not installed."""


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="vforest query",
        description="Answer 'where am I?' for query images against a vforest bundle.",
    )
    ap.add_argument("bundle", help="the bundle file (.vfb)")
    ap.add_argument("images", nargs="+", metavar="IMAGE", help="query image files")
    ap.add_argument("--top-k", type=int, default=5, help="number of hits per image (default 5)")
    ap.add_argument("--visit", type=visit_arg, default=None, metavar="L|auto", help=VISIT_HELP)
    ap.add_argument("--budget-ms", type=float, default=None, metavar="MS",
                    help="latency budget per query: visit clusters while the next one fits")
    ap.add_argument("--stop-confidence", type=float, default=None, metavar="P",
                    help="'auto' visiting stops once the answer is verified at this calibrated confidence "
                         "and visits one cluster more when nothing is verified (default 0.9; 1.0: neither)")
    ap.add_argument("--metric", choices=("l1", "l2"), default="l1", help="BoW score (default l1, DBoW2-style)")
    ap.add_argument("--model", default=None, metavar="PATH",
                    help="ONNX model, for bundles without an embedded one (must be the bundle's model)")
    ap.add_argument("--threads", type=int, default=2, help="onnxruntime threads (default 2)")
    ap.add_argument("--trusted-key", action="append", default=None, metavar="PUB",
                    help="refuse the bundle unless BUNDLE.sig signs it with this Ed25519 public key (repeatable; "
                         "needs vforest[sign])")
    ap.add_argument("--where", action="append", default=[], metavar="LEVEL=VALUE",
                    help="only return images whose place level matches (bundles built with --levels): deck=4, "
                         "deck=4,5 (several), deck=4:0.7,5:0.3 (prior per value); repeat for several levels")
    ap.add_argument("--json", action="store_true", help="print one JSON document instead of text")
    ap.add_argument("--trace", default=None, metavar="FILE.rrd", help="write a Rerun recording of the queries")
    ap.add_argument("--image-root", default=None, metavar="DIR",
                    help="with --trace: folder of the bundle's source images, for hit thumbnails")
    return ap


def _open_tracer(path: str, image_root: Optional[str]):
    try:
        from vforest.viewer import QueryTracer
    except ImportError as exc:
        raise TraceUnavailableError(
            f"--trace needs the viewer extra, which is not installed ({exc}); "
            f"install it with: pip install 'vforest[viewer]'"
        ) from exc
    kwargs = {"image_root": image_root} if image_root else {}
    return QueryTracer(path, **kwargs)


def format_result(name: str, res: QueryResult) -> str:
    lines = []
    place = res.place if res.place is not None else "(no answer)"
    # only a calibrated confidence is a probability; otherwise it is the answer's share of the place vote
    how = f"confidence {res.confidence:.2f}" if res.calibrated else f"vote share {res.confidence:.2f}, not calibrated"
    lines.append(f"{name}: you are here: {place}  ({how})")
    notes = [f"clusters visited {list(res.clusters_visited)} ({res.visit_reason})" if res.visit_reason
             else f"clusters visited {list(res.clusters_visited)}", f"{res.n_keypoints} keypoints"]
    if res.budget_exhausted:
        notes.append(f"budget {res.budget_ms:g} ms exhausted")
    lines.append("  " + ", ".join(notes))
    if res.used_global_only:
        lines.append(f"  note: {res.global_only_reason}")
    if res.levels:
        from vforest.sdk.hierarchy import describe_levels

        lines.append(f"  levels: {describe_levels(res.levels)}  ("
                     + "; ".join(f"{e.level} " + ", ".join(f"{v} {p:.2f}" for v, p in e.distribution[:3]) for e in res.levels)
                     + ")")
    for h in res.hits:
        pos = ""
        if h.position is not None:
            pos = " at (" + ", ".join(f"{v:.2f}" for v in h.position) + ")"
        if h.heading is not None:
            pos += f" heading {h.heading:.0f} deg"
        lines.append(f"  #{h.rank} {h.place:<24} score {h.score:8.4f}  {h.image_id} (cluster {h.cluster}){pos}")
    t = res.timings
    lines.append(
        "  timings ms: " + ", ".join(f"{k} {v:.1f}" for k, v in t.as_dict().items())
    )
    # bundle strings (places, image ids) may hold terminal escapes: every line is printed escaped
    return "\n".join(printable(line) for line in lines)


def main(argv: Optional[list[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    try:  # before the bundle is opened; the query checks the rest itself
        check_search_flags(top_k=args.top_k)
    except OptionsError as exc:
        print(f"vforest query: error: {exc}", file=sys.stderr)
        return 2
    if args.threads < 1:
        print("vforest query: error: --threads must be >= 1", file=sys.stderr)
        return 2
    tracer = None
    failures = 0
    out_json = []
    ok = False  # the trace replaces its target only when the run got through
    try:
        from vforest.sdk.filters import parse_where_args

        where = parse_where_args(args.where) if args.where else None
        with Index.open(args.bundle, model_path=args.model, threads=args.threads,
                        trusted_keys=args.trusted_key) as index:
            if args.trace:
                tracer = _open_tracer(args.trace, args.image_root)
            for img in args.images:
                try:
                    res = index.query(img, top_k=args.top_k, visit=args.visit, budget_ms=args.budget_ms,
                                      tracer=tracer, metric=args.metric, where=where,
                                      stop_confidence=args.stop_confidence)
                except ImageError as exc:
                    failures += 1
                    if args.json:
                        out_json.append({"image": img, "error": str(exc)})
                    else:
                        print(printable(f"{img}: error: {exc}"), file=sys.stderr)
                    continue
                if args.json:
                    out_json.append({"image": img, **res.to_dict()})
                else:
                    print(format_result(img, res))
        ok = True
    except BrokenPipeError:  # the reader of stdout went away: the console script ends quietly
        raise
    except (ValueError, OSError) as exc:  # QueryError, BundleError, ModelMismatchError, SignatureError, ...
        print(printable(f"vforest query: error: {exc}"), file=sys.stderr)
        return 2
    finally:
        if tracer is not None:
            tracer.close(success=ok)
    if args.json:
        print(strict_json({"bundle": args.bundle, "results": out_json}, indent=2))
    if tracer is not None and not args.json:
        print(f"trace written to {args.trace}")
    return 1 if failures else 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
