"""``vforest trace`` and ``vforest view``.

    vforest trace BUNDLE IMAGE... -o q.rrd [--image-root DIR] [--model PATH] [--top-k 5]
                  [--visit L] [--budget-ms MS] [--open]
    vforest view FILE.rrd [--no-spawn]

``trace`` queries each image against the bundle and writes a Rerun recording (to a temporary
file renamed over the ``-o`` file once complete; a failed or interrupted trace leaves that file as it was).
``view`` checks that the file is a Rerun recording, prints what it holds, and opens
the Rerun viewer (the ``rerun`` binary of rerun-sdk, else ``python -m rerun``) when
one is installed *and* the session is interactive with a display.  Otherwise (CI,
ssh without X, ``--no-spawn``, ``VFOREST_NO_VIEWER=1``) it only says how to open the
file; it never waits for a viewer.  ``VFOREST_RERUN=/path/to/rerun`` picks the viewer binary.

``main(argv)``: ``argv[0]`` is ``"trace"`` or ``"view"`` (as passed by ``vforest.sdk.cli``).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import os
import shutil
import signal
import subprocess
import sys
import threading
from pathlib import Path
from typing import Optional

from ._util import TraceError, open_recording, quiet_rerun_logs
from vforest.sdk.query import VISIT_HELP, visit_arg

RRD_MAGIC = b"RRF2"


class ViewerError(OSError):
    """The file to view is missing or not a Rerun recording."""


# ---- locating and launching a viewer ---------------------------------------------
def find_viewer() -> Optional[list[str]]:
    """Command prefix that starts the Rerun viewer, or None when none is installed.

    ``$VFOREST_RERUN`` names the viewer binary to use (none found when it does not exist);
    otherwise ``rerun`` on PATH, beside this Python, or ``python -m rerun``.
    """
    override = os.environ.get("VFOREST_RERUN")
    if override:
        exe = shutil.which(override)
        return [exe] if exe else None
    exe = shutil.which("rerun")
    if exe is None:
        cand = Path(sys.executable).with_name("rerun")
        if cand.is_file() and os.access(cand, os.X_OK):
            exe = str(cand)
    if exe is not None:
        return [exe]
    if importlib.util.find_spec("rerun_cli") is not None or importlib.util.find_spec("rerun") is not None:
        return [sys.executable, "-m", "rerun"]
    return None


def why_not_interactive() -> Optional[str]:
    """Why a viewer window must not be spawned here, or None when it may be."""
    if os.environ.get("VFOREST_NO_VIEWER", "").strip() not in ("", "0"):
        return "VFOREST_NO_VIEWER is set"
    if os.environ.get("CI", "").strip().lower() not in ("", "0", "false"):
        return "running in CI"
    try:
        if not (sys.stdin.isatty() and sys.stdout.isatty()):
            return "not an interactive terminal"
    except (ValueError, AttributeError):
        return "not an interactive terminal"
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        return "no display (DISPLAY / WAYLAND_DISPLAY unset)"
    return None


def how_to_open(path: str) -> str:
    return (f"open it with:  rerun {path}\n"
            f"   or:         python -m rerun {path}\n"
            f"   or in a browser: rerun --web-viewer {path}\n"
            f"   (the viewer comes with: pip install 'rerun-sdk==0.41.0', extra vforest[viewer])")


def check_rrd(path: str | os.PathLike) -> Path:
    p = Path(os.fspath(path))
    if not p.exists():
        raise ViewerError(f"recording not found: {p}")
    if not p.is_file():
        raise ViewerError(f"not a file: {p}")
    with open(p, "rb") as fh:
        head = fh.read(4)
    if head != RRD_MAGIC:
        raise ViewerError(f"{p} is not a Rerun recording (.rrd); it does not start with {RRD_MAGIC!r}")
    return p


def describe_rrd(path: Path) -> str:
    """One line on what the recording holds (entities, number of queries).

    A damaged or truncated file is a :class:`ViewerError` (one line; Rerun's warnings are not printed)."""
    import warnings

    try:
        reader, recs = open_recording(path)
    except TraceError as exc:
        raise ViewerError(str(exc)) from None
    entities: set[str] = set()
    n_rows = 0
    max_seq = {}
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            for chunk in reader.stream().to_chunks():
                entities.add(chunk.entity_path)
                n_rows += chunk.num_rows
                if not chunk.is_static:
                    rb = chunk.to_record_batch()
                    for tl in ("query", "build_step"):
                        if tl in chunk.timeline_names:
                            col = rb.column(tl)
                            vals = [v for v in col.to_pylist() if v is not None]
                            if vals:
                                max_seq[tl] = max(max_seq.get(tl, -1), int(max(vals)))
    except Exception as exc:  # a damaged file: say so, do not crash
        raise ViewerError(f"cannot read recording {path}: {exc}") from None
    app = recs[0].application_id if recs else "?"
    parts = [f"{path}: Rerun recording '{app}', {path.stat().st_size / 1024:.1f} KiB, "
             f"{len(entities - {'/__properties'})} entities, {n_rows} rows"]
    if "query" in max_seq:
        parts.append(f", {max_seq['query'] + 1} queries")
    if "build_step" in max_seq:
        parts.append(f", {max_seq['build_step'] + 1} build steps")
    return "".join(parts)


def view(path: str | os.PathLike, *, spawn: bool = True, out=None) -> int:
    out = out or sys.stdout
    p = check_rrd(path)
    if importlib.util.find_spec("rerun") is not None:
        print(describe_rrd(p), file=out)
    else:
        print(f"{p}: Rerun recording, {p.stat().st_size / 1024:.1f} KiB (rerun-sdk not installed: not inspected)", file=out)
    viewer = find_viewer()
    if viewer is None:
        print("the Rerun viewer is not installed here; " + how_to_open(str(p)), file=out)
        return 0
    reason = "--no-spawn given" if not spawn else why_not_interactive()
    if reason is not None:
        print(f"not opening a viewer ({reason}); " + how_to_open(str(p)), file=out)
        return 0
    try:
        # Detached: the viewer outlives us and we never wait on it.
        subprocess.Popen([*viewer, str(p)], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                         stderr=subprocess.DEVNULL, start_new_session=True)
    except OSError as exc:
        print(f"could not start the viewer ({exc}); " + how_to_open(str(p)), file=out)
        return 0
    print(f"opened {p} in the Rerun viewer ({' '.join(viewer)})", file=out)
    return 0


# ---- trace -------------------------------------------------------------------------
class _Terminated(BaseException):
    """SIGTERM during ``vforest trace``: unwinds the command so the recording's temporary file is removed."""


def _raise_terminated(signum, frame):  # pragma: no cover - exercised through subprocesses
    raise _Terminated()


@contextlib.contextmanager
def _sigterm_unwinds():
    """While the block runs, SIGTERM unwinds it (``finally`` clauses run); then the process ends by SIGTERM as
    it would have.  Only in the main thread of a process that has the default SIGTERM action."""
    if threading.current_thread() is not threading.main_thread() or signal.getsignal(signal.SIGTERM) != signal.SIG_DFL:
        yield
        return
    signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        yield
    except _Terminated:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        os.kill(os.getpid(), signal.SIGTERM)
        raise SystemExit(128 + signal.SIGTERM) from None  # pragma: no cover - the kill ends the process first
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)


def check_trace_args(args: argparse.Namespace) -> None:
    """Refuse bad options and output paths once, before the bundle is opened (one line, no file written)."""
    from vforest.format.atomic import check_output_path
    from vforest.sdk.query import OptionsError, check_search_flags

    if args.threads < 1:
        raise TraceError(f"--threads must be at least 1, got {args.threads}")
    try:
        check_search_flags(top_k=args.top_k, visit=args.visit, budget_ms=args.budget_ms)
    except OptionsError as exc:
        raise TraceError(str(exc)) from None
    out = Path(args.output)
    if out.suffix.lower() != ".rrd":
        raise TraceError(f"the trace output should be a .rrd file, got {out}")
    check_output_path(out)
    if args.image_root is not None and not Path(args.image_root).is_dir():
        raise TraceError(f"--image-root is not a folder: {args.image_root}")


def trace(args: argparse.Namespace, out=None) -> int:
    """Query every image and write the recording; it replaces ``args.output`` only when at least one image
    was traced (exit 0, or 1 when some images failed); otherwise nothing is written (exit 2)."""
    out = out or sys.stdout
    from vforest.sdk.features import ImageError
    from vforest.sdk.index import Index

    from .query_trace import QueryTracer

    check_trace_args(args)
    failures = 0
    with _sigterm_unwinds(), Index.open(args.bundle, model_path=args.model, threads=args.threads) as index:
        with QueryTracer(args.output, image_root=args.image_root, top_k=args.top_k) as tracer:
            for image in args.images:
                try:
                    res = index.query(image, top_k=args.top_k, visit=args.visit, budget_ms=args.budget_ms,
                                      tracer=tracer.with_truth(None, label=str(image)))
                except ImageError as exc:  # a bad image: report it and go on with the others
                    failures += 1
                    print(f"{image}: error: {exc}", file=sys.stderr)
                    continue
                top = res.hits[0].score if res.hits else float("nan")
                print(f"{image}: {res.place} (confidence {res.confidence:.3f}, top score {top:.4f}, "
                      f"clusters {list(res.clusters_visited)}"
                      f"{', budget exhausted' if res.budget_exhausted else ''})", file=out)
            n = tracer.n_queries
            if n == 0:  # every image failed (each said why): no recording
                tracer.discard()
                return 2
    size = Path(args.output).stat().st_size
    print(f"wrote {args.output}: {n} {'query' if n == 1 else 'queries'}, {size / 1024:.1f} KiB"
          f" ({size / n / 1024:.1f} KiB per query)", file=out)
    if args.open:
        view(args.output, out=out)
    return 1 if failures else 0


def _trace_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="vforest trace", description="query images against a bundle and write a Rerun trace")
    ap.add_argument("bundle", help="the .vfb bundle")
    ap.add_argument("images", nargs="+", help="query image files")
    ap.add_argument("-o", "--output", required=True, help="the .rrd recording to write")
    ap.add_argument("--image-root", default=None,
                    help="folder the bundle's image source paths resolve under (for hit thumbnails)")
    ap.add_argument("--model", default=None, help="ONNX model, for bundles built without an embedded model")
    ap.add_argument("--top-k", type=int, default=5)
    ap.add_argument("--visit", type=visit_arg, default=None, metavar="L|auto", help=VISIT_HELP)
    ap.add_argument("--budget-ms", type=float, default=None, help="time budget per query in ms")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--open", action="store_true", help="open the recording in the Rerun viewer afterwards")
    return ap


def _view_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="vforest view", description="open a .rrd recording in the Rerun viewer")
    ap.add_argument("file", help="the .rrd recording")
    ap.add_argument("--no-spawn", action="store_true", help="only describe the file and say how to open it")
    return ap


def main(argv: Optional[list[str]] = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] not in ("trace", "view"):
        print("usage: vforest trace BUNDLE IMAGE... -o FILE.rrd | vforest view FILE.rrd", file=sys.stderr)
        return 2
    cmd, rest = argv[0], argv[1:]
    if cmd == "view":
        args = _view_parser().parse_args(rest)
        quiet_rerun_logs()
        return view(args.file, spawn=not args.no_spawn)
    args = _trace_parser().parse_args(rest)
    check_trace_args(args)
    quiet_rerun_logs()
    return trace(args)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
