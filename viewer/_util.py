"""Small helpers shared by the query and build tracers (numpy + OpenCV + rerun)."""

from __future__ import annotations

import contextlib
import os
import errno
import sys
import threading
import warnings
import weakref
from pathlib import Path
from typing import Any, Iterable, Optional

import numpy as np

# Default longest side of any image written to a trace.  Query images are logged
# JPEG-encoded at this size; thumbnails of database images at THUMB_SIDE.
MAX_SIDE = 320
THUMB_SIDE = 160
JPEG_QUALITY = 80


class TraceError(OSError):
    """A trace cannot be written or read (bad path, not a recording, ...)."""


def first_attr(obj: Any, names: Iterable[str], default: Any = None) -> Any:
    """The first attribute (or mapping key) of ``obj`` among ``names`` that is not None."""
    if obj is None:
        return default
    for name in names:
        if isinstance(obj, dict):
            value = obj.get(name)
        else:
            value = getattr(obj, name, None)
        if value is not None:
            return value
    return default


def to_bgr8(image: Any, exif_orientation: bool = False) -> Optional[np.ndarray]:
    """Best-effort conversion of an image (path or array) to 8-bit BGR, a JPEG turned upright by its EXIF orientation
    when ``exif_orientation`` (as the bundle's describer did: :func:`bundle_turns_upright`); None when impossible."""
    if image is None:
        return None
    try:
        from vforest.sdk.features import load_image

        return load_image(image, exif_orientation=exif_orientation)
    except (ValueError, OSError, ImportError):
        return None


def bundle_turns_upright(index: Any) -> bool:
    """Whether the bundle behind ``index`` (an Index or a Bundle) turns JPEGs upright by EXIF (format >= 1.7)."""
    from vforest.format.layout import honours_exif_orientation

    bundle = first_attr(index, ("bundle",), index)
    version = getattr(getattr(bundle, "header", None), "version", None)
    return bool(version) and honours_exif_orientation(version)


def load_reduced(path: Any, min_side: int, exif_orientation: bool = False) -> Optional[np.ndarray]:
    """Decode an image file for a thumbnail, letting libjpeg decode at 1/2, 1/4 or 1/8 scale
    when that still leaves a longer side >= ``min_side`` (several times faster than a full
    decode of a 1280x720 frame); falls back to :func:`to_bgr8`."""
    import cv2

    from vforest.sdk.features import MAX_IMAGE_FILE_BYTES, ImageError, decode_image

    try:
        if os.path.getsize(os.fspath(path)) > MAX_IMAGE_FILE_BYTES:
            return None
        data = np.fromfile(os.fspath(path), dtype=np.uint8)
    except OSError:
        return None
    for flag, factor in ((cv2.IMREAD_REDUCED_COLOR_4, 4), (cv2.IMREAD_REDUCED_COLOR_2, 2)):
        if data.size == 0:
            break
        try:  # the header's size is checked before OpenCV allocates (decode bombs)
            img = decode_image(data, flag, source=os.fspath(path), exif_orientation=exif_orientation)
        except ImageError:
            return None
        if max(img.shape[:2]) >= min_side:
            return img
        if max(img.shape[:2]) * factor < min_side:  # small original: decode it whole
            break
    return to_bgr8(path, exif_orientation)


def downscale(bgr: np.ndarray, max_side: int) -> tuple[np.ndarray, float]:
    """Shrink so the longer side is at most ``max_side``; returns (image, scale)."""
    import cv2

    h, w = bgr.shape[:2]
    side = max(h, w)
    if max_side <= 0 or side <= max_side:
        return bgr, 1.0
    scale = max_side / float(side)
    out = bgr
    # Halve with INTER_LINEAR (exact 2x = a 2x2 box filter) while far too big, then INTER_AREA:
    # the same pixels as one INTER_AREA resize within ~0.1 grey levels, 4x faster for 1280x720.
    while max(out.shape[:2]) >= 2 * max_side:
        out = cv2.resize(out, (max(1, out.shape[1] // 2), max(1, out.shape[0] // 2)), interpolation=cv2.INTER_LINEAR)
    out = cv2.resize(out, (max(1, round(w * scale)), max(1, round(h * scale))), interpolation=cv2.INTER_AREA)
    return out, scale


def jpeg_bytes(bgr: np.ndarray, quality: int = JPEG_QUALITY) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".jpg", bgr, [int(cv2.IMWRITE_JPEG_QUALITY), int(quality)])
    if not ok:  # pragma: no cover - OpenCV always encodes a valid uint8 BGR image
        raise TraceError("could not JPEG-encode an image for the trace")
    return buf.tobytes()


def encoded_image(bgr: np.ndarray, max_side: int, quality: int = JPEG_QUALITY):
    """(rr.EncodedImage, scale): the image downscaled to ``max_side`` and JPEG-encoded."""
    import rerun as rr

    small, scale = downscale(bgr, max_side)
    return rr.EncodedImage(contents=jpeg_bytes(small, quality), media_type="image/jpeg"), scale


def palette(n: int) -> np.ndarray:
    """``n`` distinct RGB colours (uint8), stable for a given index (golden-ratio hues)."""
    import cv2

    n = max(int(n), 1)
    hues = ((np.arange(n) * 0.618033988749895) % 1.0 * 179).astype(np.uint8)
    hsv = np.stack([hues, np.full(n, 200, np.uint8), np.full(n, 230, np.uint8)], axis=1)[None]
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0]


def pca_basis(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """PCA of the rows of ``x``: (mean (d,), components (d, 2)), numpy only, deterministic signs.

    Memory stays at about one float32 copy of ``x`` plus a min(n, d)^2 matrix: the
    d x d covariance when n >= d, else the n x n Gram matrix (25,088-D "paper"
    descriptors of a few thousand images never need a 25,088^2 matrix or a full SVD).
    """
    x = np.asarray(x, dtype=np.float32)
    if x.ndim != 2:
        raise ValueError(f"descriptors must be a 2-D array (n, dim), got shape {x.shape}")
    n, d = x.shape
    comps = np.zeros((d, 2), np.float64)
    if n == 0:
        return np.zeros(d, np.float64), comps
    mean = x.mean(axis=0, dtype=np.float64)
    if n < 2 or d == 0:
        return mean, comps
    centred = x - mean.astype(np.float32)
    if n >= d:
        vals, vecs = np.linalg.eigh(np.asarray(centred.T @ centred, np.float64))
        top = vecs[:, ::-1][:, :2]
    else:
        vals, vecs = np.linalg.eigh(np.asarray(centred @ centred.T, np.float64))
        vals, vecs = vals[::-1][:2], vecs[:, ::-1][:, :2]
        keep = vals > vals.max(initial=0.0) * 1e-12
        top = np.zeros((d, vecs.shape[1]))
        if keep.any():
            top[:, keep] = (centred.T.astype(np.float64) @ vecs[:, keep]) / np.sqrt(vals[keep])
    comps[:, : top.shape[1]] = top
    proj = centred @ comps.astype(np.float32)
    for j in range(2):  # sign: the largest-magnitude coordinate of each axis is positive
        col = proj[:, j]
        if col.size and col[np.argmax(np.abs(col))] < 0:
            comps[:, j] = -comps[:, j]
    return mean, comps


def pca_2d(x: np.ndarray) -> np.ndarray:
    """Project rows of ``x`` to 2-D with PCA."""
    x = np.asarray(x, dtype=np.float64)
    mean, comps = pca_basis(x)
    return ((x - mean) @ comps).astype(np.float32) if x.shape[0] else np.zeros((0, 2), np.float32)


def prepare_output(path: Any) -> Path:
    """Validate the .rrd output path with the atomic writer's check (a regular file or nothing, in an existing folder)."""
    from vforest.format.atomic import OutputPathError, check_output_path

    if path is None:
        raise TraceError("no output path given for the trace")
    try:
        return check_output_path(os.fspath(path))
    except OutputPathError as exc:
        raise TraceError(f"trace output: {exc}") from None


def quiet_rerun_logs() -> None:
    """For a command line: import rerun with its Rust log off (RUST_LOG=off), so no rerun log line reaches stderr;
    the command reports failures itself.  rerun reads RUST_LOG once, when first imported, so this does nothing
    when rerun is already imported or the user set RUST_LOG; the variable is removed again afterwards (a viewer
    the command starts does not inherit it)."""
    if "rerun" in sys.modules or "RUST_LOG" in os.environ:
        return
    os.environ["RUST_LOG"] = "off"
    try:
        import rerun  # noqa: F401
    except ImportError:
        pass
    finally:
        os.environ.pop("RUST_LOG", None)


class IncompleteRecordingError(TraceError):
    """A .rrd without Rerun's footer: its writer did not finish (killed, disk full) or the file was cut short."""


def open_recording(path: Path):
    """(``rerun.chunk.RrdReader``, its recording entries) for a complete .rrd; Rerun's warnings are not printed.

    Raises :class:`IncompleteRecordingError` when the file has no footer/manifest (a truncated recording:
    Rerun only warns and would read it as a smaller valid one), :class:`TraceError` when it cannot be read."""
    from rerun.chunk import RrdReader

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            reader = RrdReader(path)
            recordings = reader.recordings()
        except Exception as exc:  # rerun's own error types
            raise TraceError(f"cannot read recording {path}: it is damaged or truncated ({exc})") from None
    if any("no footer" in str(w.message) for w in caught):
        raise IncompleteRecordingError(f"cannot read recording {path}: it is truncated or incomplete "
                                       f"(no Rerun footer: its writer did not finish, or the file was cut short)")
    return reader, recordings


class StagedRecording:
    """One Rerun recording written to the atomic writer's temporary path beside ``path``.

    :meth:`commit` closes the stream, checks that the file is complete (Rerun's footer) and renames it over
    ``path``; :meth:`discard` closes it and removes the temporary file, leaving ``path`` as it was.  A killed
    process leaves the temporary file, which the next write of ``path`` removes (``staged_path``)."""

    _pump: Optional["SinkPump"] = None

    def __init__(self, application_id: str, path: Path, blueprint: Any):
        from vforest.format.atomic import staged_path

        self.path = Path(path)
        self._stage = staged_path(self.path)
        try:
            self.tmp = self._stage.__enter__()
        except ValueError as exc:  # OutputPathError
            raise TraceError(f"trace output: {exc}") from None
        self._done = False
        try:
            # Created here first, so an unwritable folder fails before rerun starts (no rerun log lines).
            try:
                os.close(os.open(self.tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
            except OSError as exc:
                raise TraceError(f"cannot write trace {self.path}: {exc.strerror or exc}") from None
            self.rec = self._start(application_id, blueprint)
        except BaseException as exc:
            self._done = True
            self._stage.__exit__(type(exc), exc, exc.__traceback__)  # removes the temporary file
            raise

    def _start(self, application_id: str, blueprint: Any):
        import rerun as rr

        from datetime import timedelta

        # Batch rows for up to 2 s / 8 MiB before a chunk is written: a query logs ~25 small
        # rows, and one chunk per row would carry its Arrow schema each time (~2 KB apiece).
        batcher = rr.ChunkBatcherConfig(flush_tick=timedelta(seconds=2), flush_num_bytes=8 << 20)
        rec = rr.RecordingStream(application_id, batcher_config=batcher)
        try:
            self._pump = SinkPump.start(self.tmp, self.path)
        except OSError as exc:
            raise TraceError(f"cannot write trace {self.path}: {exc.strerror or exc}") from None
        try:
            rec.save(self._pump.sink_path if self._pump is not None else str(self.tmp), default_blueprint=blueprint)
        except Exception as exc:  # rerun raises its own error types for I/O failures
            with contextlib.suppress(Exception):
                rec.disconnect()
            self._finish_pump()
            raise TraceError(f"cannot write trace {self.path}: {exc}") from None
        return rec

    def _finish_pump(self) -> Optional[OSError]:
        """Wait for the pump to drain rerun's sink (after ``disconnect``); the write error it met, if any."""
        pump, self._pump = self._pump, None
        return pump.finish() if pump is not None else None

    def commit(self) -> None:
        """Close the stream and replace ``path`` with the recording; if it is incomplete, discard it and raise."""
        if self._done:
            return
        try:
            self.rec.disconnect()  # flushes the batcher and the file sink, which writes the footer
            failed = self._finish_pump()
            if failed is not None:
                raise _WriteFailed(failed.strerror or str(failed))
            open_recording(self.tmp)
        except BaseException as exc:
            self._done = True
            self._stage.__exit__(type(exc), exc, exc.__traceback__)
            if isinstance(exc, _WriteFailed):
                raise TraceError(f"cannot write trace {self.path}: {exc}; {self.path} was left as it was") from None
            if isinstance(exc, TraceError):
                raise TraceError(f"cannot write trace {self.path}: the recording came out incomplete (a write "
                                 f"failed, e.g. the disk is full); {self.path} was left as it was") from None
            raise
        self._done = True
        try:
            self._stage.__exit__(None, None, None)  # the rename (on failure it removes the staged file)
        except OSError as exc:
            raise TraceError(f"cannot write trace {self.path}: {exc.strerror or exc}; {self.path} was left as it "
                             f"was") from None

    def discard(self) -> None:
        """Close the stream and remove the temporary file; ``path`` is left untouched.  Idempotent."""
        if self._done:
            return
        self._done = True
        try:
            with contextlib.suppress(Exception):
                self.rec.disconnect()
            self._finish_pump()
        finally:
            exc = _Discarded()
            self._stage.__exit__(_Discarded, exc, None)


class SinkPump:
    """Rerun's file sink writes into a private pipe that this thread copies into the staged file.

    rerun 0.41's file sink wedges for good when a write fails (disk full, a file-size limit): ``flush``,
    ``disconnect`` and the interpreter's exit then block forever.  Writing the file ourselves turns such a
    failure into an error we report, while the sink only ever sees a pipe that is drained.

    The pipe is a FIFO beside the trace's target, named as the atomic writer names its temporary files (mode
    0600), so a killed writer's FIFO is an orphan the next write of that target removes.  Both of its ends are
    opened here without blocking (a second write end held until :meth:`finish` keeps the copy from reading the
    end of the stream before rerun connects), so running out of file descriptors fails at once.  Where FIFOs
    cannot be made (no ``os.mkfifo``, or a filesystem without them), :meth:`start` returns None and rerun writes
    the file itself."""

    FINISH_TIMEOUT_S = 60.0  # rerun closes its end of the pipe within ``disconnect``; this only bounds a stall
    CHUNK = 1 << 16

    def __init__(self, target: Path, fifo: Path):
        self.sink_path = os.fspath(fifo)
        os.mkfifo(self.sink_path, 0o600)
        self._rfd = self._hold = -1
        try:
            self._rfd = os.open(self.sink_path, os.O_RDONLY | os.O_NONBLOCK)
            self._hold = os.open(self.sink_path, os.O_WRONLY | os.O_NONBLOCK)  # a reader exists: never blocks
            os.set_blocking(self._rfd, True)
            self.error: Optional[OSError] = None
            self._thread = threading.Thread(target=self._copy, args=(Path(target),), name="vforest-rrd-pump", daemon=True)
            self._thread.start()
        except BaseException:
            self._close_fds()
            with contextlib.suppress(OSError):
                os.unlink(self.sink_path)
            raise

    @classmethod
    def start(cls, target: Path, final: Path) -> Optional["SinkPump"]:
        """A pump into ``target`` (the staged file) for a recording of ``final``; None where no FIFO can be made.
        OSError (e.g. no file descriptor left) when one was made but cannot be opened."""
        if not hasattr(os, "mkfifo"):
            return None
        from vforest.format.atomic import temp_name

        fifo = Path(final).parent / temp_name(Path(final))
        try:
            return cls(target, fifo)
        except OSError as exc:
            if os.path.exists(fifo) or exc.errno in (errno.EMFILE, errno.ENFILE, errno.ENOMEM):
                raise
            return None  # mkfifo refused (a filesystem without FIFOs): rerun writes the file

    def _close_fds(self) -> None:
        for name in ("_hold", "_rfd"):
            fd = getattr(self, name, -1)
            if fd >= 0:
                with contextlib.suppress(OSError):
                    os.close(fd)
                setattr(self, name, -1)

    def _copy(self, target: Path) -> None:
        out = None
        try:
            out = open(target, "wb")
        except OSError as exc:
            self.error = exc
        while True:
            try:
                data = os.read(self._rfd, self.CHUNK)
            except OSError as exc:
                self.error = self.error or exc
                break
            if not data:  # every write end closed: rerun's and, in finish(), ours
                break
            if out is not None and self.error is None:  # after a failure, keep draining: the sink must not block
                try:
                    out.write(data)
                except OSError as exc:
                    self.error = exc
        if out is not None:
            try:
                out.close()
            except OSError as exc:
                self.error = self.error or exc

    def finish(self) -> Optional[OSError]:
        """After rerun's sink has closed: let the copy reach the end, wait for it, remove the pipe; the write error
        met, if any."""
        if self._hold >= 0:
            with contextlib.suppress(OSError):
                os.close(self._hold)
            self._hold = -1
        self._thread.join(self.FINISH_TIMEOUT_S)
        if self._thread.is_alive():
            self.error = self.error or OSError(f"the recording did not finish within {self.FINISH_TIMEOUT_S:g} s")
        else:
            self._close_fds()
        with contextlib.suppress(OSError):
            os.unlink(self.sink_path)
        return self.error


class _WriteFailed(Exception):
    """The pump could not write the recording (its OS error's text)."""


class _Discarded(Exception):
    """Passed to the staged write's exit so that it removes its temporary file."""


class RecordingFile:
    """Lifecycle shared by the tracers: one staged .rrd stream, closed once.

    Subclasses call :meth:`_open_recording` (which sets ``self._rec``), set ``self._lock``, and
    implement :meth:`_final_log`, which logs their summary just before the file closes.
    ``close()`` (or leaving a ``with`` block normally) writes the file; ``close(success=False)``,
    :meth:`discard`, a ``with`` block left by an exception, or a tracer never closed writes nothing.
    """

    _closed = False
    _out: Optional[StagedRecording] = None

    def _open_recording(self, application_id: str, path: Path, blueprint: Any) -> None:
        self._out = StagedRecording(application_id, path, blueprint)
        self._rec = self._out.rec
        # never closed (garbage collected, or still open at exit): not known complete, so no file
        self._finalizer = weakref.finalize(self, self._out.discard)

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close(success=exc_type is None)

    @property
    def closed(self) -> bool:
        return self._closed

    def _final_log(self) -> None:  # pragma: no cover - overridden
        pass

    def close(self, success: bool = True) -> None:
        """``success`` (default): write the summary and replace the target with the complete recording
        (:class:`TraceError` when it cannot be completed).  ``success=False``: discard it, the target stays
        as it was.  Idempotent: only the first call counts."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            out = self._out
            if out is None:  # pragma: no cover - the constructor failed before the stream opened
                return
            self._finalizer.detach()
            if not success:
                out.discard()
                return
            try:
                self._final_log()
            except BaseException:
                out.discard()
                raise
            out.commit()

    def discard(self) -> None:
        """Close without writing: the target is left as it was (same as ``close(success=False)``)."""
        self.close(success=False)
