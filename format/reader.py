"""Memory-mapped, lazily decoding bundle reader.

Opening reads only the fixed header, the metadata flatbuffer and the section
table (and checks their CRC); everything else is touched on first use.  A
bundle is untrusted input: every offset, length, count, shape and dtype is
checked before use, and any failure is a :class:`BundleError` subclass.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import mmap
import os
import stat
import struct
import threading
import zlib
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Optional, TypeVar, Union

import numpy as np
import zstandard

from . import layout as L
from .errors import (
    BundleClosedError,
    BundleError,
    BundleIOError,
    BundleLimitError,
    CorruptBundleError,
    DecompressionError,
    ForeignFileError,
    TruncatedBundleError,
    UnsupportedVersionError,
)
from .fb.Bundle import Bundle as FbBundle
from .model import (
    BundleContent,
    ClusterGuests,
    ClusterIndex,
    Decomposition,
    GlobalDescriptorConfig,
    Hierarchy,
    ImageRecord,
    InvertedFile,
    LocalFeatureConfig,
    ModelDescriptor,
    Routing,
    VerificationModel,
    VocabularyTree,
)
from . import validate as V
from .model import MAX_LEVELS
from .routing_reader import check_routing_at_open, read_routing
from .validate import TREE_OF_LAYOUT, check_local_config

if False:  # typing only
    from .geometry_reader import GeometryView  # noqa: F401

PathLike = Union[str, "os.PathLike[str]"]
F = TypeVar("F", bound=Callable[..., Any])

# Touch numpy's reduction machinery once at import so the first open does not pay for it.
np.zeros(2, dtype=bool).any()

#: Sanity limits for the front matter (real bundles use kilobytes): keeps open O(1) on crafted files.
MAX_METADATA_BYTES = 64 << 20
MAX_SECTIONS = 1 << 20

#: Default ceiling for one decoded section (a vocabulary tree of ~8M nodes).
DEFAULT_MAX_SECTION_BYTES = 2 << 30
#: Default ceiling for one cluster: its sections decoded plus the SDK's descent tables (SPEC.md §8).
DEFAULT_MAX_CLUSTER_BYTES = 1 << 30

# Exceptions that code reading untrusted bytes may raise; converted to CorruptBundleError.
_LOW_LEVEL_ERRORS = (
    struct.error,
    IndexError,
    KeyError,
    ValueError,
    TypeError,
    OverflowError,
    UnicodeDecodeError,
    AttributeError,
    zstandard.ZstdError,
)


def _guard(where: str) -> Callable[[F], F]:
    """Convert low-level exceptions raised inside ``fn`` into CorruptBundleError."""

    def deco(fn: F) -> F:
        @functools.wraps(fn)
        def wrapper(*args: Any, **kwargs: Any) -> Any:
            try:
                return fn(*args, **kwargs)
            except BundleError:
                raise
            except MemoryError:
                path = getattr(args[0], "path", "?") if args else "?"
                raise BundleLimitError(f"{path}: {where}: out of memory while reading the bundle") from None
            except _LOW_LEVEL_ERRORS as exc:
                path = getattr(args[0], "path", "?") if args else "?"
                raise CorruptBundleError(f"{path}: {where}: malformed data ({type(exc).__name__}: {exc})") from exc

        return wrapper  # type: ignore[return-value]

    return deco


@dataclass(frozen=True)
class Header:
    """The fixed 128-byte header (SPEC.md §2)."""

    magic: bytes
    file_identifier: bytes
    version_major: int
    version_minor: int
    header_size: int
    flags: int
    file_size: int
    metadata_offset: int
    metadata_length: int
    section_table_offset: int
    section_table_length: int
    section_count: int
    section_entry_size: int
    header_crc32: int

    @property
    def version(self) -> tuple[int, int]:
        return (self.version_major, self.version_minor)


@dataclass(frozen=True)
class Section:
    """One entry of the section table (SPEC.md §4)."""

    index: int
    name: str
    offset: int
    length: int
    codec: str  # "raw" | "zstd"
    uncompressed_length: int
    dtype: str  # numpy dtype string, little-endian, e.g. "<f2"
    shape: tuple[int, ...]
    crc32: int


#: Embedded models larger than this are hashed while streaming, before their buffer is allocated.
_STREAM_HASH_BYTES = 64 << 20

_ITEMSIZE = {code: np.dtype(dt).itemsize for code, dt in L.DTYPE_CODES.items()}
_ITEMSIZE_BY_NAME = {dt: np.dtype(dt).itemsize for dt in L.DTYPE_CODES.values()}
_CODE_BY_NAME = {dt: code for code, dt in L.DTYPE_CODES.items()}


@dataclass(frozen=True)
class _Declared:
    index: int
    codec: str
    uncompressed_length: int


#: Cluster table fields read at open: name -> (table, vtable slot, struct format, schema default).  Slots as in vforest.fbs.
_CLUSTER_FIELDS = {
    "image_start": ("cluster", 0, "<Q", 0), "image_count": ("cluster", 1, "<Q", 0), "idf": ("cluster", 3, "<i", -1),
    "norms_l1": ("cluster", 5, "<i", -1), "norms_l2": ("cluster", 6, "<i", -1), "score_mean": ("cluster", 7, "<d", 0.0),
    "score_std": ("cluster", 8, "<d", 1.0),
    "branching": ("tree", 0, "<I", 0), "depth": ("tree", 1, "<I", 0), "n_nodes": ("tree", 2, "<I", 0), "n_words": ("tree", 3, "<I", 0),
    "tree.centres": ("tree", 4, "<i", -1), "tree.children": ("tree", 5, "<i", -1), "tree.node_word": ("tree", 6, "<i", -1),
    "nnz": ("inverted", 0, "<Q", 0), "inverted.offsets": ("inverted", 1, "<i", -1), "inverted.images": ("inverted", 2, "<i", -1),
    "inverted.weights": ("inverted", 3, "<i", -1),
}
_CLUSTER_SECTIONS = ("tree.centres", "tree.children", "tree.node_word", "idf", "inverted.offsets", "inverted.images",
                     "inverted.weights", "norms_l1", "norms_l2")
#: Vtable slots of Cluster.geometry (1.1) and Cluster.guests (1.5), and of ClusterGuests.inverted / .geometry.
_CLUSTER_GEOMETRY_SLOT, _CLUSTER_GUESTS_SLOT, _GUESTS_INVERTED_SLOT, _GUESTS_GEOMETRY_SLOT = 9, 10, 1, 4
#: ClusterGuests fields read at open (format 1.5, only for a cluster that has guests), as _CLUSTER_FIELDS.
_GUEST_FIELDS = {
    "guests.images": ("guests", 0, "<i", -1), "guests.norms_l1": ("guests", 2, "<i", -1), "guests.norms_l2": ("guests", 3, "<i", -1),
    "guests.nnz": ("guests.inverted", 0, "<Q", 0), "guests.inverted.offsets": ("guests.inverted", 1, "<i", -1),
    "guests.inverted.images": ("guests.inverted", 2, "<i", -1), "guests.inverted.weights": ("guests.inverted", 3, "<i", -1),
}


def _vtable(buf: bytes, pos: int) -> tuple[int, ...]:
    """Field offsets of the FlatBuffers table at ``pos`` (one read of its vtable)."""
    vt = pos - struct.unpack_from("<i", buf, pos)[0]
    vlen = struct.unpack_from("<H", buf, vt)[0]
    if vlen < 4 or vt < 0 or pos < 0:
        raise struct.error("bad vtable")
    return struct.unpack_from(f"<{(vlen - 4) // 2}H", buf, vt + 4)


def _subtable(buf: bytes, pos: int, offs: tuple[int, ...], slot: int) -> Optional[int]:
    o = offs[slot] if slot < len(offs) else 0
    if not o:
        return None
    p = pos + o
    return p + struct.unpack_from("<I", buf, p)[0]


@dataclass(frozen=True)
class ClusterInfo:
    """Per-cluster facts available without decoding any section."""

    image_start: int
    image_count: int
    n_words: int
    n_nodes: int
    nnz: int
    branching: int
    depth: int
    score_mean: float
    score_std: float
    decoded_bytes: int = 0  # bytes this cluster occupies in the cache once decoded (size cache_bytes above the largest)
    cost_bytes: int = 0  # all its sections decoded plus the SDK's descent tables: what max_cluster_bytes bounds
    guest_count: int = 0  # format 1.5: other clusters' images this cluster also indexes (its guests; 0 = none)
    guest_nnz: int = 0  # postings of its guests (their sections are included in decoded_bytes and cost_bytes)


class _LRU:
    """Thread-safe LRU cache of decoded arrays, capped in bytes."""

    def __init__(self, cap: int) -> None:
        self.cap = max(0, int(cap))
        self.size = 0
        self._d: OrderedDict[int, np.ndarray] = OrderedDict()
        self._lock = threading.Lock()
        self.hits = self.misses = 0

    def get(self, key: int) -> Optional[np.ndarray]:
        with self._lock:
            v = self._d.get(key)
            if v is not None:
                self._d.move_to_end(key)
                self.hits += 1
            else:
                self.misses += 1
            return v

    def stats(self) -> dict[str, int]:
        with self._lock:
            return {"bytes": self.size, "cap_bytes": self.cap, "entries": len(self._d), "hits": self.hits, "misses": self.misses}

    def put(self, key: int, value: np.ndarray) -> np.ndarray:
        n = value.nbytes
        with self._lock:
            old = self._d.get(key)
            if old is not None:  # another thread decoded it first
                self._d.move_to_end(key)
                return old
            if n > self.cap:
                return value
            while self.size + n > self.cap:  # evict first: size never exceeds the cap, even for a moment
                _, ev = self._d.popitem(last=False)
                self.size -= ev.nbytes
            self._d[key] = value
            self.size += n
            return value

    def clear(self) -> None:
        with self._lock:
            self._d.clear()
            self.size = 0


def open_bundle(
    path: PathLike, *, cache_bytes: int = 64 << 20, max_section_bytes: int = DEFAULT_MAX_SECTION_BYTES,
    max_cluster_bytes: int = DEFAULT_MAX_CLUSTER_BYTES,
) -> "Bundle":
    """Open a bundle: header, metadata and section table, with every check that needs no section bytes."""
    return Bundle(path, cache_bytes=cache_bytes, max_section_bytes=max_section_bytes, max_cluster_bytes=max_cluster_bytes)


class Bundle:
    """A read-only, memory-mapped bundle.  Thread-safe; use as a context manager."""

    def __init__(self, path: PathLike, *, cache_bytes: int = 64 << 20, max_section_bytes: int = DEFAULT_MAX_SECTION_BYTES,
                 max_cluster_bytes: int = DEFAULT_MAX_CLUSTER_BYTES) -> None:
        self.path = str(path)
        self._closed = False
        self._mm: Optional[mmap.mmap] = None
        self._cache = _LRU(cache_bytes)
        self._max_section = int(max_section_bytes)
        self._max_cluster = int(max_cluster_bytes)
        self._lock = threading.Lock()
        self._verified: set[int] = set()
        self._memo: dict[str, Any] = {}
        self._open()

    # ------------------------------------------------------------------ open
    def _open(self) -> None:
        p = self.path
        try:
            st0 = os.stat(p)
        except FileNotFoundError as exc:
            raise BundleIOError(f"{p}: no such file") from exc
        except OSError as exc:
            raise BundleIOError(f"{p}: cannot open: {exc.strerror or exc}") from exc
        except ValueError:  # e.g. a NUL byte in the path
            raise BundleIOError(f"{p!r}: not a usable file path") from None
        if stat.S_ISDIR(st0.st_mode):
            raise BundleIOError(f"{p}: is a directory, not a bundle file")
        if not stat.S_ISREG(st0.st_mode):  # never open FIFOs/devices: opening a FIFO can block forever
            raise BundleIOError(f"{p}: not a regular file")
        try:
            fd = os.open(p, os.O_RDONLY | getattr(os, "O_BINARY", 0) | getattr(os, "O_NONBLOCK", 0))
        except IsADirectoryError as exc:
            raise BundleIOError(f"{p}: is a directory, not a bundle file") from exc
        except FileNotFoundError as exc:
            raise BundleIOError(f"{p}: no such file") from exc
        except OSError as exc:
            raise BundleIOError(f"{p}: cannot open: {exc.strerror or exc}") from exc
        try:
            st = os.fstat(fd)
            if stat.S_ISDIR(st.st_mode):
                raise BundleIOError(f"{p}: is a directory, not a bundle file")
            if not stat.S_ISREG(st.st_mode):
                raise BundleIOError(f"{p}: not a regular file")
            size = st.st_size
            if size == 0:
                raise TruncatedBundleError(f"{p}: empty file (0 bytes), not a vforest bundle")
            try:
                self._mm = mmap.mmap(fd, size, access=mmap.ACCESS_READ)
            except (OSError, ValueError) as exc:
                raise BundleIOError(f"{p}: cannot memory-map: {exc}") from exc
        finally:
            os.close(fd)
        try:
            self._parse_front(size)
            self._check_at_open()
        except BaseException:
            self._release()
            raise

    def _parse_front(self, size: int) -> None:
        p, mm = self.path, self._mm
        assert mm is not None
        head = mm[: L.HEADER_SIZE]
        if head[:8] != L.MAGIC[: len(head[:8])] or (len(head) >= 12 and head[8:12] != L.FILE_IDENTIFIER):
            raise ForeignFileError(f"{p}: not a vforest bundle (magic {head[:12]!r}, expected {L.MAGIC + L.FILE_IDENTIFIER!r})")
        if size < L.HEADER_SIZE:
            raise TruncatedBundleError(f"{p}: truncated: {size} bytes, smaller than the {L.HEADER_SIZE}-byte header")
        f = L.HEADER_STRUCT.unpack(head)
        h = Header(*f[:13], f[14])
        major, minor = L.FORMAT_VERSION
        if h.version_major > major:
            raise UnsupportedVersionError(
                f"{p}: bundle format version {h.version_major}.{h.version_minor} is newer than this reader "
                f"(supports {major}.x, reader version {major}.{minor}); upgrade vforest"
            )
        if h.version_major < 1:
            raise UnsupportedVersionError(f"{p}: bundle format version {h.version_major}.{h.version_minor} is not supported (reader {major}.{minor})")
        if h.file_size > size:
            raise TruncatedBundleError(f"{p}: truncated: file is {size} bytes, header declares {h.file_size}")
        if h.file_size != size:
            raise CorruptBundleError(f"{p}: {size - h.file_size} trailing bytes after the declared end ({h.file_size})")
        if h.header_size < L.HEADER_SIZE or h.section_entry_size < L.SECTION_ENTRY_SIZE:
            raise CorruptBundleError(f"{p}: header: header_size {h.header_size} / section_entry_size {h.section_entry_size} too small")
        for what, off, ln in (
            ("metadata", h.metadata_offset, h.metadata_length),
            ("section table", h.section_table_offset, h.section_table_length),
        ):
            if off < h.header_size or off > size or ln > size - off:
                raise CorruptBundleError(f"{p}: header: {what} [{off}, +{ln}) lies outside the file (size {size}) or inside the header")
        if h.section_table_length != h.section_count * h.section_entry_size:
            raise CorruptBundleError(f"{p}: header: section table length {h.section_table_length} != {h.section_count} x {h.section_entry_size}")
        mo, ml, to, tl = h.metadata_offset, h.metadata_length, h.section_table_offset, h.section_table_length
        if ml > MAX_METADATA_BYTES or h.section_count > MAX_SECTIONS:
            raise CorruptBundleError(f"{p}: header: metadata of {ml} bytes / {h.section_count} sections exceeds the limits ({MAX_METADATA_BYTES} bytes / {MAX_SECTIONS})")
        if mo < to + tl and to < mo + ml:
            raise CorruptBundleError(f"{p}: header: metadata and section table overlap")
        meta = mm[mo : mo + ml]
        table = mm[to : to + tl]
        crc = zlib.crc32(table, zlib.crc32(meta, zlib.crc32(mm[: L.HEADER_CRC_OFFSET])))
        if crc != h.header_crc32:
            raise CorruptBundleError(f"{p}: header/metadata checksum mismatch (stored {h.header_crc32:08x}, computed {crc:08x})")
        self.header = h
        self._meta = meta
        if ml < 8 or meta[4:8] != L.FILE_IDENTIFIER:
            raise CorruptBundleError(f"{p}: metadata: missing FlatBuffers file identifier {L.FILE_IDENTIFIER!r}")
        # section table: view the first 128 bytes of each entry
        if h.section_entry_size == L.SECTION_ENTRY_SIZE:
            tab = np.frombuffer(table, dtype=L.SECTION_DTYPE)
        else:
            rec = np.dtype({"names": list(L.SECTION_DTYPE.names), "formats": [L.SECTION_DTYPE.fields[n][0] for n in L.SECTION_DTYPE.names],
                            "offsets": [L.SECTION_DTYPE.fields[n][1] for n in L.SECTION_DTYPE.names], "itemsize": h.section_entry_size})
            tab = np.frombuffer(table, dtype=rec)
        self._tab = tab
        self._check_table(size)
        # python copies of the fields the open checks read per section (one conversion, not one per access)
        self._layout_rows = tab[["codec", "dtype", "ndim", "uncompressed_length"]].tolist()
        self._shape_rows = tab["shape"].tolist()
        self._fb = self._root()

    def _check_table(self, size: int) -> None:
        p, tab, h = self.path, self._tab, self.header
        if len(tab) == 0:
            return
        off, ln, ulen = tab["offset"], tab["length"], tab["uncompressed_length"]
        data_start = max(h.metadata_offset + h.metadata_length, h.section_table_offset + h.section_table_length)

        def fail(mask: np.ndarray, msg: str) -> None:
            i = int(np.flatnonzero(mask)[0])
            raise CorruptBundleError(f"{p}: section {i} ({self._name(i)!r}): {msg}")

        bad = (off < data_start) | (off > size) | (ln > size - np.minimum(off, size))
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            fail(bad, f"[{int(off[i])}, +{int(ln[i])}) lies outside the data area [{data_start}, {size})")
        if (bad := (off % L.ALIGNMENT) != 0).any():
            fail(bad, f"offset not {L.ALIGNMENT}-byte aligned")
        if (bad := (tab["codec"] > L.CODEC_ZSTD)).any():
            fail(bad, "unknown codec")
        if (bad := ~np.isin(tab["dtype"], list(L.DTYPE_CODES))).any():
            fail(bad, "unknown dtype code")
        if (bad := tab["ndim"] > L.MAX_NDIM).any():
            fail(bad, f"more than {L.MAX_NDIM} dimensions")
        if (bad := (tab["codec"] == L.CODEC_RAW) & (ulen != ln)).any():
            fail(bad, "raw section whose uncompressed length differs from its length")
        order = np.argsort(off, kind="stable")
        so, se = off[order], off[order] + ln[order]
        if len(order) > 1 and (bad := so[1:] < se[:-1]).any():
            j = int(np.flatnonzero(bad)[0])
            a, b = int(order[j]), int(order[j + 1])
            raise CorruptBundleError(f"{p}: sections {a} ({self._name(a)!r}) and {b} ({self._name(b)!r}) overlap")

    def _name(self, i: int) -> str:
        return bytes(self._tab["name"][i]).decode("utf-8", "replace")

    @_guard("metadata root")
    def _root(self) -> FbBundle:
        root = FbBundle.GetRootAs(self._meta, 0)
        fmaj, fmin = root.FormatMajor(), root.FormatMinor()
        if fmaj != self.header.version_major:
            raise CorruptBundleError(f"{self.path}: metadata format version {fmaj}.{fmin} disagrees with header {self.header.version_major}.{self.header.version_minor}")
        return root

    def _fail(self, where: str, problem: Optional[str]) -> None:
        if problem:
            raise CorruptBundleError(f"{self.path}: {where}: {problem}")

    def _declared(self, ref: int, where: str, dtype: str, shape: tuple[Optional[int], ...]) -> Section:
        """The section a metadata field refers to, its dtype and shape checked against what the counts imply
        (``None`` = any extent); reads no section bytes."""
        i = self._sec_index(ref, f"{where}_section")
        codec, dt, nd, ulen = self._layout_rows[i]
        got = tuple(self._shape_rows[i][:nd])
        n = _ITEMSIZE[dt]
        for d in got:
            n *= d
        if L.DTYPE_CODES[dt] != dtype or nd != len(shape) or n != ulen or any(w is not None and g != w for g, w in zip(got, shape)):
            s = self.section(i)
            self._check_section(s, where, dtype, len(shape))  # the precise message for dtype / ndim / byte length
            want = tuple("*" if w is None else w for w in shape)
            raise CorruptBundleError(f"{self.path}: {where}: section {i} ({s.name!r}) has shape {got}, expected {want}".replace("'*'", "*"))
        return _Declared(i, "zstd" if codec == L.CODEC_ZSTD else "raw", ulen)

    @_guard("open checks")
    def _check_at_open(self) -> None:
        """Everything checkable from the metadata and the section table alone (SPEC.md §8): configs,
        dimensions, every cluster's counts, layout and decoded size, and the image partition."""
        p, fb = self.path, self._fb
        lc, m = self.local_config, self.model
        self.producer, self.build_report_json  # noqa: B018 - valid UTF-8
        for i, name in enumerate(self._tab["name"].tolist()):
            try:
                name.decode("utf-8")
            except UnicodeDecodeError:
                raise CorruptBundleError(f"{p}: section {i}: name is not UTF-8") from None
        g = self._table(fb.GlobalConfig(), "global_config")
        dim = int(g.Dim())
        self._fail("global_config", V.check_distance("distance", self._text(g.Distance(), "global_config.distance")))
        self._fail("global_config", V.check_cnn_input(self._text(g.CnnInput(), "global_config.cnn_input") or "frame"))
        if not 1 <= dim <= V.MAX_GLOBAL_DIM:
            raise CorruptBundleError(f"{p}: global_config.dim {dim} outside 1..{V.MAX_GLOBAL_DIM}")
        onnx = self._table(fb.Model(), "model").OnnxSection()
        if onnx != -1 and (s := self._declared(onnx, "model.onnx", "|u1", (None,))).uncompressed_length > V.MAX_EMBEDDED_MODEL_BYTES:
            raise CorruptBundleError(f"{p}: model.onnx: {s.uncompressed_length} bytes, over the {V.MAX_EMBEDDED_MODEL_BYTES}-byte limit of an embedded model")
        wm, wx = g.WhiteningMeanSection(), g.WhiteningMatrixSection()
        if (wm == -1) != (wx == -1):
            raise CorruptBundleError(f"{p}: global_config: whitening needs both whitening_mean and whitening_matrix, or neither")
        if wm == -1 and dim != m.output_dim:
            raise CorruptBundleError(f"{p}: global_config.dim {dim} != model.output_dim {m.output_dim} without whitening")
        if wm != -1:
            self._declared(wm, "global_config.whitening_mean", "<f4", (m.output_dim,))
            self._declared(wx, "global_config.whitening_matrix", "<f4", (dim, m.output_dim))
        d = self._table(fb.Decomposition(), "decomposition")
        k = self.n_clusters
        if int(d.K()) != k:
            raise CorruptBundleError(f"{p}: decomposition.k = {int(d.K())} but {k} clusters")
        self._fail("decomposition", V.check_distance("distance", self._text(d.Distance(), "decomposition.distance")))
        self._declared(d.CentroidsSection(), "decomposition.centroids", "<f4", (k, dim))
        self._declared(d.ClusterSizesSection(), "decomposition.cluster_sizes", "<i8", (k,))
        n = self.n_images
        im = self._table(fb.Images(), "images")
        for ref, name, dt, shape in ((im.ClusterSection(), "cluster", "<i4", (n,)), (im.FlagsSection(), "flags", "|u1", (n,)),
                                     (im.PositionSection(), "position", "<f4", (n, 3)), (im.HeadingSection(), "heading", "<f4", (n,)),
                                     (im.StringOffsetsSection(), "string_offsets", "<u8", (3 * n + 1,)),
                                     (im.StringDataSection(), "string_data", "|u1", (None,))):
            s = self._declared(ref, f"images.{name}", dt, shape)
        if s.uncompressed_length > 3 * n * V.MAX_IMAGE_STRING_BYTES:
            raise CorruptBundleError(f"{p}: images.string_data: {s.uncompressed_length} bytes for {n} images, over "
                                     f"{V.MAX_IMAGE_STRING_BYTES} bytes per string")
        self._declared(fb.ImageDescriptorsSection(), "image_descriptors", "<f2", (n, dim))
        infos = [self.cluster_info(c) for c in range(k)]
        self._fail("clusters", V.check_partition([i.image_start for i in infos], [i.image_count for i in infos], n))
        check_routing_at_open(self)  # format 1.2: metadata and section shapes only

    # ------------------------------------------------------------ lifecycle
    def _release(self) -> None:
        self._cache.clear()
        self._memo.clear()  # its arrays are views into the map: without them the map can be unmapped now
        mm, self._mm = self._mm, None
        if mm is not None:
            try:
                mm.close()
            except BufferError:
                pass  # views into the map are still alive; the map is freed with them

    def close(self) -> None:
        """Release the memory map (views handed out keep their pages alive)."""
        self._closed = True
        self._release()

    def __enter__(self) -> "Bundle":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"<Bundle {self.path!r} v{self.header.version_major}.{self.header.version_minor}>"

    def cache_stats(self) -> dict[str, int]:
        """Decoded-section cache: bytes held, cap, entries, hits, misses."""
        return self._cache.stats()

    def _mmap(self) -> mmap.mmap:
        if self._closed or self._mm is None:
            raise BundleClosedError(f"{self.path}: bundle is closed")
        return self._mm

    def check_unchanged(self) -> None:
        """Raise CorruptBundleError when the mapped file's size changed since open: it is being modified in
        place (SPEC.md §8.3), and reading a truncated part would crash the process (SIGBUS)."""
        mm = self._mmap()
        try:
            now = mm.size()
        except OSError as exc:
            raise BundleIOError(f"{self.path}: cannot check the file: {exc.strerror or exc}") from None
        if now != self.header.file_size:
            raise CorruptBundleError(
                f"{self.path}: the file changed size since it was opened ({self.header.file_size} -> {now} bytes): "
                f"it was modified in place; replace a bundle by renaming a new file over it, then open it again")

    def _memoize(self, key: str, fn: Callable[[], Any]) -> Any:
        v = self._memo.get(key)
        if v is None:
            v = fn()
            self._memo[key] = v
        return v

    # -------------------------------------------------------------- sections
    @property
    @_guard("section table")
    def sections(self) -> list[Section]:
        """The section table as a list of :class:`Section`."""
        return self._memoize("sections", lambda: [self.section(i) for i in range(len(self._tab))])

    @_guard("section table")
    def section(self, i: int) -> Section:
        if not 0 <= i < len(self._tab):
            raise CorruptBundleError(f"{self.path}: section index {i} outside the section table (0..{len(self._tab) - 1})")
        e = self._tab[i]
        nd = int(e["ndim"])
        name = bytes(e["name"])
        try:
            sname = name.decode("utf-8")
        except UnicodeDecodeError:
            raise CorruptBundleError(f"{self.path}: section {i}: name is not UTF-8") from None
        return Section(i, sname, int(e["offset"]), int(e["length"]), L.CODEC_NAMES[int(e["codec"])], int(e["uncompressed_length"]),
                       L.DTYPE_CODES[int(e["dtype"])], tuple(int(x) for x in e["shape"][:nd]), int(e["crc32"]))

    def _check_section(self, s: Section, where: str, dtype: Optional[str], ndim: Optional[int]) -> None:
        p = self.path
        if dtype is not None and s.dtype != dtype:
            raise CorruptBundleError(f"{p}: {where}: section {s.index} ({s.name!r}) has dtype {s.dtype}, expected {dtype}")
        if ndim is not None and len(s.shape) != ndim:
            raise CorruptBundleError(f"{p}: {where}: section {s.index} ({s.name!r}) has shape {s.shape}, expected {ndim} dimensions")
        n = np.dtype(s.dtype).itemsize
        for d in s.shape:
            n *= d
        if n != s.uncompressed_length:
            raise CorruptBundleError(f"{p}: {where}: section {s.index} ({s.name!r}): shape {s.shape} x {s.dtype} = {n} bytes, but uncompressed length is {s.uncompressed_length}")

    def _verify_section(self, s: Section) -> None:
        if s.index in self._verified:
            return
        mm = self._mmap()
        with memoryview(mm) as mv:
            crc = zlib.crc32(mv[s.offset : s.offset + s.length])
        if crc != s.crc32:
            raise CorruptBundleError(f"{self.path}: section {s.index} ({s.name!r}) at offset {s.offset}: checksum mismatch (stored {s.crc32:08x}, computed {crc:08x})")
        with self._lock:
            self._verified.add(s.index)

    @_guard("section table")
    def array(self, index: int, where: str, *, dtype: Optional[str] = None, ndim: Optional[int] = None) -> np.ndarray:
        """Section ``index`` as a read-only array (checked; zstd decoded and cached)."""
        s = self.section(index)
        self._check_section(s, where, dtype, ndim)
        if s.codec == "raw":
            self._verify_section(s)
            if s.uncompressed_length == 0:
                empty = np.zeros(s.shape, dtype=s.dtype)
                empty.flags.writeable = False
                return empty
            arr = np.frombuffer(self._mmap(), dtype=s.dtype, count=s.uncompressed_length // np.dtype(s.dtype).itemsize, offset=s.offset)
            return arr.reshape(s.shape)
        cached = self._cache.get(index)
        if cached is not None:
            return cached
        self._verify_section(s)
        arr = np.frombuffer(self._decode(s, where), dtype=s.dtype).reshape(s.shape)
        arr.flags.writeable = False
        return self._cache.put(index, arr)

    def _decode(self, s: Section, where: str) -> np.ndarray:
        p, n = self.path, s.uncompressed_length
        tag = f"{p}: {where}: section {s.index} ({s.name!r})"
        if n > s.length * L.ZSTD_MAX_RATIO + 4096:
            raise DecompressionError(f"{tag}: declares {n} bytes from {s.length} compressed bytes, more than zstd can produce (decompression bomb?)")
        if n > self._max_section:
            raise DecompressionError(f"{tag}: declares {n} uncompressed bytes, over the limit of {self._max_section}")
        with memoryview(self._mmap()) as mv:
            data = mv[s.offset : s.offset + s.length]
            try:
                fp = zstandard.get_frame_parameters(data)
            except zstandard.ZstdError as exc:
                raise DecompressionError(f"{tag}: not a zstd frame ({exc})") from None
            if fp.content_size != n:
                raise DecompressionError(f"{tag}: zstd frame declares {fp.content_size} bytes, section table declares {n}")
            try:  # uninitialised: pages are only touched as the frame fills them, so a broken frame costs little
                out = np.empty(n, dtype=np.uint8)
            except MemoryError:
                raise BundleLimitError(f"{tag}: cannot allocate the {n} bytes it declares") from None
            got = 0
            try:
                dctx = zstandard.ZstdDecompressor(max_window_size=L.ZSTD_MAX_WINDOW)
                with dctx.stream_reader(data, read_across_frames=False, closefd=False) as r:
                    view = memoryview(out)
                    while got < n:
                        k = r.readinto(view[got:])
                        if not k:
                            break
                        got += k
                    extra = r.read(1)
                    view.release()
            except zstandard.ZstdError as exc:
                raise DecompressionError(f"{tag}: zstd error after {got} bytes: {exc}") from None
            finally:
                data.release()
        self._release_pages(s.offset, s.length)
        if got != n or extra:
            raise DecompressionError(f"{tag}: decodes to {'more than' if extra else got} bytes, declared {n}")
        return out

    def _stream_sha256(self, s: Section, where: str) -> str:
        """sha256 of a zstd section's content, decoded in 1 MiB pieces (the same frame checks as :meth:`_decode`)."""
        tag = f"{self.path}: {where}: section {s.index} ({s.name!r})"
        n = s.uncompressed_length
        if n > s.length * L.ZSTD_MAX_RATIO + 4096:
            raise DecompressionError(f"{tag}: declares {n} bytes from {s.length} compressed bytes, more than zstd can produce (decompression bomb?)")
        if n > self._max_section:
            raise DecompressionError(f"{tag}: declares {n} uncompressed bytes, over the limit of {self._max_section}")
        h, got = hashlib.sha256(), 0
        with memoryview(self._mmap()) as mv:
            data = mv[s.offset : s.offset + s.length]
            try:
                fp = zstandard.get_frame_parameters(data)
                if fp.content_size != n:
                    raise DecompressionError(f"{tag}: zstd frame declares {fp.content_size} bytes, section table declares {n}")
                dctx = zstandard.ZstdDecompressor(max_window_size=L.ZSTD_MAX_WINDOW)
                with dctx.stream_reader(data, read_across_frames=False, closefd=False) as r:
                    while got <= n:
                        piece = r.read(1 << 20)
                        if not piece:
                            break
                        got += len(piece)
                        h.update(piece)
            except zstandard.ZstdError as exc:
                raise DecompressionError(f"{tag}: zstd error after {got} bytes: {exc}") from None
            finally:
                data.release()
        if got != n:
            raise DecompressionError(f"{tag}: decodes to {got} bytes, declared {n}")
        return h.hexdigest()

    def _release_pages(self, offset: int, length: int) -> None:
        """Drop the mapped pages of a compressed section from this process's resident set.

        Once a zstd section is decoded (into the cache), its compressed bytes are not needed any
        more; without this they would stay resident (file-backed) for the life of the mapping, so
        a process that has touched every cluster would carry the whole compressed bundle in its
        RSS.  The mapping is read-only and shared, so the kernel re-reads the same bytes from the
        page cache if they are ever touched again (a later decode after eviction): dropping them
        can change timing, never content.  No-op where ``madvise`` is unavailable.
        """
        advice = getattr(mmap, "MADV_DONTNEED", None)
        mm = self._mm
        if advice is None or mm is None or length <= 0:
            return
        page = mmap.PAGESIZE
        start = offset - offset % page
        end = min(offset + length, len(mm))
        try:
            mm.madvise(advice, start, end - start)
        except (OSError, ValueError):
            pass

    # -------------------------------------------------------------- metadata
    def _sec_index(self, value: int, where: str, required: bool = True) -> int:
        if value == -1 and not required:
            return -1
        if not 0 <= value < len(self._tab):
            raise CorruptBundleError(f"{self.path}: {where}: section index {value} outside the section table (0..{len(self._tab) - 1})")
        return value

    def _text(self, raw: Optional[bytes], where: str) -> str:
        if raw is None:
            return ""
        try:
            return bytes(raw).decode("utf-8")
        except UnicodeDecodeError:
            raise CorruptBundleError(f"{self.path}: {where}: string is not valid UTF-8") from None

    def _table(self, obj: Any, where: str) -> Any:
        if obj is None:
            raise CorruptBundleError(f"{self.path}: metadata: {where} is missing")
        return obj

    @property
    @_guard("metadata")
    def producer(self) -> str:
        return self._text(self._fb.Producer(), "producer")

    @property
    @_guard("metadata")
    def created_unix(self) -> int:
        return int(self._fb.CreatedUnix())

    @property
    @_guard("metadata")
    def build_report_json(self) -> str:
        return self._text(self._fb.BuildReportJson(), "build_report_json")

    @property
    def model(self) -> ModelDescriptor:
        return self._memoize("model", self._model)

    @_guard("metadata: model")
    def _model(self) -> ModelDescriptor:
        m = self._table(self._fb.Model(), "model")
        t = lambda raw, w: self._text(raw, f"model.{w}")  # noqa: E731
        for name, ln in (("mean", m.MeanLength()), ("std", m.StdLength())):
            if ln != 3:
                raise CorruptBundleError(f"{self.path}: metadata: model.{name} has {ln} values, expected 3")
        md = ModelDescriptor(
            architecture=t(m.Architecture(), "architecture"),
            weights=t(m.Weights(), "weights"),
            input_size=int(m.InputSize()),
            mean=(float(m.Mean(0)), float(m.Mean(1)), float(m.Mean(2))),
            std=(float(m.Std(0)), float(m.Std(1)), float(m.Std(2))),
            pooling=t(m.Pooling(), "pooling"),
            output_dim=int(m.OutputDim()),
            quantization=t(m.Quantization(), "quantization"),
            onnx_sha256=t(m.OnnxSha256(), "onnx_sha256"),
            input_name=t(m.InputName(), "input_name"),
            output_name=t(m.OutputName(), "output_name"),
            gem_p=float(m.GemP()),
        )
        self._fail("model", V.check_model_descriptor(md.input_size, md.output_dim, md.mean, md.std, md.gem_p))
        return md

    @_guard("model.onnx")
    def onnx_model_bytes(self) -> Optional[bytes]:
        """The embedded ONNX model (checksum and sha256 checked), or None."""
        m = self._table(self._fb.Model(), "model")
        idx = self._sec_index(m.OnnxSection(), "model.onnx_section", required=False)
        if idx < 0:
            return None
        sec = self.section(idx)
        want = self.model.onnx_sha256.lower()
        if want and sec.codec == "zstd" and sec.uncompressed_length > _STREAM_HASH_BYTES:
            self._check_section(sec, "model.onnx", "|u1", 1)
            self._verify_section(sec)
            got = self._stream_sha256(sec, "model.onnx")  # a large model is hashed before a buffer is allocated for it
            if got != want:
                raise CorruptBundleError(f"{self.path}: embedded ONNX model: sha256 differs from model.onnx_sha256 {want}")
        data = self.array(idx, "model.onnx", dtype="|u1", ndim=1).tobytes()
        self._release_pages(sec.offset, sec.length)  # the caller gets a copy; the mapped pages are not needed
        if want and hashlib.sha256(data).hexdigest() != want:
            raise CorruptBundleError(f"{self.path}: embedded ONNX model: sha256 differs from model.onnx_sha256 {want}")
        return data

    @property
    def global_config(self) -> GlobalDescriptorConfig:
        return self._memoize("global", self._global)

    @_guard("metadata: global_config")
    def _global(self) -> GlobalDescriptorConfig:
        g = self._table(self._fb.GlobalConfig(), "global_config")
        dim = int(g.Dim())
        out_dim = self.model.output_dim
        wm = wx = None
        i = self._sec_index(g.WhiteningMeanSection(), "global_config.whitening_mean_section", required=False)
        if i >= 0:
            wm = self.array(i, "global_config.whitening_mean", dtype="<f4", ndim=1)
        i = self._sec_index(g.WhiteningMatrixSection(), "global_config.whitening_matrix_section", required=False)
        if i >= 0:
            wx = self.array(i, "global_config.whitening_matrix", dtype="<f4", ndim=2)
            if wx.shape != (dim, out_dim if wm is None else wm.shape[0]):
                raise CorruptBundleError(f"{self.path}: global_config.whitening_matrix: shape {wx.shape}, expected ({dim}, {out_dim if wm is None else wm.shape[0]})")
        if wm is not None and wm.shape != (out_dim,):
            raise CorruptBundleError(f"{self.path}: global_config.whitening_mean: shape {wm.shape}, expected ({out_dim},) = model.output_dim")
        for name, arr in (("whitening_mean", wm), ("whitening_matrix", wx)):
            if arr is not None:
                self._fail("global_config", V.check_finite(name, arr))
        return GlobalDescriptorConfig(
            cnn_input=self._text(g.CnnInput(), "global_config.cnn_input") or "frame",  # 1.6 (checked at open); absent before
            preset=self._text(g.Preset(), "global_config.preset"),
            distance=self._text(g.Distance(), "global_config.distance"),
            l2_normalize=bool(g.L2Normalize()),
            dim=dim,
            whitening_mean=wm,
            whitening_matrix=wx,
        )

    @property
    def local_config(self) -> LocalFeatureConfig:
        return self._memoize("local", self._local)

    @_guard("metadata: local_config")
    def _local(self) -> LocalFeatureConfig:
        c = self._table(self._fb.LocalConfig(), "local_config")
        n_views = int(c.ViewScalesLength())  # 1.4; absent in older bundles: one view
        if n_views > V.MAX_VIEWS:  # bounded before a value is read
            raise CorruptBundleError(f"{self.path}: local_config: view_scales has {n_views} views, at most {V.MAX_VIEWS}")
        lc = LocalFeatureConfig(
            kind=self._text(c.Kind(), "local_config.kind") or "sift",  # absent (before 1.1): SIFT
            max_features=int(c.MaxFeatures()),
            max_side=int(c.MaxSide()),
            rootsift=bool(c.Rootsift()),
            descriptor_dim=int(c.DescriptorDim()),
            descriptor_layout=self._text(c.DescriptorLayout(), "local_config.descriptor_layout") or "float32",
            orb_scale_factor=float(c.OrbScaleFactor()),
            orb_n_levels=int(c.OrbNLevels()),
            orb_fast_threshold=int(c.OrbFastThreshold()),
            orb_edge_threshold=int(c.OrbEdgeThreshold()),
            orb_patch_size=int(c.OrbPatchSize()),
            view_scales=tuple(float(c.ViewScales(j)) for j in range(n_views)),
        )
        self._fail("local_config", check_local_config(lc))
        return lc

    @property
    def decomposition(self) -> Decomposition:
        return self._memoize("decomposition", self._decomposition)

    @_guard("metadata: decomposition")
    def _decomposition(self) -> Decomposition:
        d = self._table(self._fb.Decomposition(), "decomposition")
        k = int(d.K())
        if k != self.n_clusters:
            raise CorruptBundleError(f"{self.path}: decomposition.k = {k} but {self.n_clusters} clusters")
        cent = self.array(self._sec_index(d.CentroidsSection(), "decomposition.centroids_section"), "decomposition.centroids", dtype="<f4", ndim=2)
        sizes = self.array(self._sec_index(d.ClusterSizesSection(), "decomposition.cluster_sizes_section"), "decomposition.cluster_sizes", dtype="<i8", ndim=1)
        if cent.shape[0] != k or sizes.shape != (k,):
            raise CorruptBundleError(f"{self.path}: decomposition: centroids {cent.shape} / cluster_sizes {sizes.shape} do not match k={k}")
        dim = self.global_config.dim
        if cent.shape[1] != dim:
            raise CorruptBundleError(f"{self.path}: decomposition.centroids: dimension {cent.shape[1]} != global_config.dim {dim}")
        self._fail("decomposition", V.check_finite("centroids", cent))
        counts = np.array([self.cluster_info(c).image_count for c in range(k)], dtype=np.int64)
        if (bad := np.flatnonzero(sizes != counts)).size:
            c = int(bad[0])
            raise CorruptBundleError(f"{self.path}: decomposition.cluster_sizes[{c}] = {int(sizes[c])}, but cluster {c} holds {int(counts[c])} images")
        if not (np.isfinite(d.Balance()) and np.isfinite(d.Distortion())):
            raise CorruptBundleError(f"{self.path}: decomposition: balance / distortion not finite")
        return Decomposition(
            algorithm=self._text(d.Algorithm(), "decomposition.algorithm"),
            k=k,
            distance=self._text(d.Distance(), "decomposition.distance"),
            centroids=cent,
            cluster_sizes=sizes,
            balance=float(d.Balance()),
            distortion=float(d.Distortion()),
            seed=int(d.Seed()),
        )

    # -------------------------------------------------------------- clusters
    @property
    def n_clusters(self) -> int:
        return self._memoize("n_clusters", self._n_clusters)

    @_guard("metadata: clusters")
    def _n_clusters(self) -> int:
        n = int(self._fb.ClustersLength())
        if n * 4 > len(self._meta):
            raise CorruptBundleError(f"{self.path}: metadata: clusters vector claims {n} entries, more than the metadata can hold")
        return n

    def _fb_cluster(self, i: int) -> Any:
        return self._table(self._fb.Clusters(i), f"cluster {i}")

    def _cluster_index(self, i: int) -> int:
        i = int(i)
        if not 0 <= i < self.n_clusters:
            raise IndexError(f"cluster {i} out of range (bundle has {self.n_clusters})")
        return i

    def cluster_info(self, i: int) -> ClusterInfo:
        """Sizes and calibration of cluster ``i`` without decoding its sections."""
        i = self._cluster_index(i)
        return self._memoize(f"ci{i}", lambda: self._cluster_info(i))

    def _cluster_fields(self, i: int) -> dict[str, Any]:
        """The scalar fields and section references of cluster ``i`` (read straight from the vtables:
        open reads every cluster, and the generated accessors cost tens of microseconds each)."""
        key = f"cf{i}"
        got = self._memo.get(key)
        if got is not None:
            return got
        buf = self._meta
        root = struct.unpack_from("<I", buf, 0)[0]
        vec = _subtable(buf, root, _vtable(buf, root), 8)
        if vec is None or i >= struct.unpack_from("<I", buf, vec)[0]:
            raise CorruptBundleError(f"{self.path}: metadata: cluster {i} is missing")
        elem = vec + 4 + 4 * i
        pos = {"cluster": elem + struct.unpack_from("<I", buf, elem)[0]}
        offs = {"cluster": _vtable(buf, pos["cluster"])}
        for name, slot in (("tree", 2), ("inverted", 4)):
            p = _subtable(buf, pos["cluster"], offs["cluster"], slot)
            if p is None:
                raise CorruptBundleError(f"{self.path}: metadata: cluster {i} {name} is missing")
            pos[name], offs[name] = p, _vtable(buf, p)
        out: dict[str, Any] = {}
        for name, (table, slot, fmt, default) in _CLUSTER_FIELDS.items():
            o = offs[table][slot] if slot < len(offs[table]) else 0
            out[name] = struct.unpack_from(fmt, buf, pos[table] + o)[0] if o else default
        co = offs["cluster"]
        out["geometry"] = _CLUSTER_GEOMETRY_SLOT < len(co) and co[_CLUSTER_GEOMETRY_SLOT] != 0
        gp = _subtable(buf, pos["cluster"], co, _CLUSTER_GUESTS_SLOT)  # format 1.5; absent in older bundles
        out["guests"] = gp is not None
        if gp is not None:
            pos["guests"], offs["guests"] = gp, _vtable(buf, gp)
            p = _subtable(buf, gp, offs["guests"], _GUESTS_INVERTED_SLOT)
            if p is None:
                raise CorruptBundleError(f"{self.path}: metadata: cluster {i} guests inverted is missing")
            pos["guests.inverted"], offs["guests.inverted"] = p, _vtable(buf, p)
            go = offs["guests"]
            out["guests.geometry"] = _GUESTS_GEOMETRY_SLOT < len(go) and go[_GUESTS_GEOMETRY_SLOT] != 0
            for name, (table, slot, fmt, default) in _GUEST_FIELDS.items():
                o = offs[table][slot] if slot < len(offs[table]) else 0
                out[name] = struct.unpack_from(fmt, buf, pos[table] + o)[0] if o else default
        self._memo[key] = out
        return out

    def _cluster_refs(self, i: int) -> dict[str, int]:
        f = self._cluster_fields(i)
        return {name: f[name] for name in _CLUSTER_SECTIONS}

    def _declared_bytes(self, f: dict[str, Any], layout: dict[str, tuple[str, tuple[int, ...]]], w: str) -> tuple[int, int]:
        """(uncompressed bytes, bytes they take in the cache once decoded) of the sections ``f`` refers to, each
        section's dtype and shape checked against ``layout`` (the fast path of :meth:`_declared`: open reads every cluster)."""
        decoded = total = 0
        rows, shapes, nsec = self._layout_rows, self._shape_rows, len(self._layout_rows)
        for name, (dt, shape) in layout.items():
            ref = f[name]
            if 0 <= ref < nsec:
                codec, code, nd, ulen = rows[ref]
                nbytes = _ITEMSIZE_BY_NAME[dt]
                for d in shape:
                    nbytes *= d
                if code == _CODE_BY_NAME[dt] and nd == len(shape) and ulen == nbytes and shapes[ref][:nd] == list(shape):
                    total += ulen
                    decoded += ulen if codec == L.CODEC_ZSTD else 0
                    continue
            self._declared(ref, f"{w} {name}", dt, shape)  # raises with the precise message
        return total, decoded

    def _guest_count(self, i: int, f: dict[str, Any], count: int) -> int:
        """Format 1.5: cluster ``i``'s guest count, from its images section's declared shape, bounded by the
        images outside the cluster; no section byte is read."""
        p, w = self.path, f"cluster {i} guests"
        ref = self._sec_index(f["guests.images"], f"{w} images_section")
        codec, code, nd, ulen = self._layout_rows[ref]
        if L.DTYPE_CODES[code] != "<u4" or nd != 1:
            self._declared(ref, f"{w} images", "<u4", (None,))  # the precise message
        g = int(self._shape_rows[ref][0])
        room = self.n_images - f["image_count"]
        if not 1 <= g <= room:
            raise CorruptBundleError(f"{p}: {w}: {g} guests, expected 1..{room} (the images outside the cluster)")
        return g

    @_guard("metadata: cluster")
    def _cluster_info(self, i: int) -> ClusterInfo:
        """Counts checked against each other, every section's shape against the counts, and the decoded
        size against ``max_cluster_bytes``: all before any byte of the cluster is decoded."""
        p, w = self.path, f"cluster {i}"
        f = self._cluster_fields(i)
        start, count, n = f["image_start"], f["image_count"], self.n_images
        if start > n or count > n - start:
            raise CorruptBundleError(f"{p}: {w}: image range [{start}, {start + count}) outside 0..{n}")
        self._fail(w, V.check_cluster_counts(f["branching"], f["depth"], f["n_nodes"], f["n_words"], f["nnz"], count,
                                             f["score_mean"], f["score_std"]))
        dim = self.local_config.descriptor_dim
        layout = V.cluster_layout(f["n_nodes"], f["n_words"], f["nnz"], f["branching"], count, dim,
                                  TREE_OF_LAYOUT[self.local_config.descriptor_layout][1])
        total, decoded = self._declared_bytes(f, layout, w)
        g = g_nnz = 0
        if f["guests"]:  # format 1.5: the guests' sections count toward the cluster's bytes
            if f["geometry"] != f["guests.geometry"]:
                raise CorruptBundleError(f"{p}: {w}: " + ("the cluster has a geometric record but its guests have none"
                                                          if f["geometry"] else "its guests have a geometric record but the cluster has none"))
            g, g_nnz = self._guest_count(i, f, count), f["guests.nnz"]
            problem = V.check_guest_counts(g_nnz, g, f["n_words"])
            if problem:
                raise CorruptBundleError(f"{p}: {w} guests: {problem}")
            t, d = self._declared_bytes(f, V.guest_layout(f["n_words"], g, g_nnz), w)
            total += t
            decoded += d
        cost = total + V.descent_table_bytes(f["n_nodes"], f["n_words"], f["branching"], dim)
        if cost > self._max_cluster:
            raise BundleLimitError(f"{p}: {w}: needs {cost} bytes (sections decoded + descent tables), over this reader's "
                                   f"per-cluster limit of {self._max_cluster} (open with a larger max_cluster_bytes if you trust it)")
        return ClusterInfo(start, count, f["n_words"], f["n_nodes"], f["nnz"], f["branching"], f["depth"], f["score_mean"],
                           f["score_std"], decoded, cost, g, g_nnz)

    def cluster(self, i: int) -> ClusterIndex:
        """Cluster ``i`` with its tree and inverted file (decoded lazily, LRU-cached)."""
        return self._cluster(self._cluster_index(i))

    @_guard("cluster")
    def _cluster(self, i: int) -> ClusterIndex:
        info = self.cluster_info(i)  # shapes and the per-cluster byte cap were checked from the metadata
        w = f"cluster {i}"
        tree_kind, centres_dtype = TREE_OF_LAYOUT[self.local_config.descriptor_layout]
        layout = V.cluster_layout(info.n_nodes, info.n_words, info.nnz, info.branching, info.image_count,
                                  self.local_config.descriptor_dim, centres_dtype)
        arrays = {}
        for name, ref in self._cluster_refs(i).items():  # one section at a time
            dt, shape = layout[name]
            arrays[name] = self.array(ref, f"{w} {name}", dtype=dt, ndim=len(shape))
        centres, children, node_word = arrays["tree.centres"], arrays["tree.children"], arrays["tree.node_word"]
        idf, offsets, images, weights = arrays["idf"], arrays["inverted.offsets"], arrays["inverted.images"], arrays["inverted.weights"]
        l1, l2 = arrays["norms_l1"], arrays["norms_l2"]
        key = f"checked{i}"
        if key not in self._memo:  # semantic check once per cluster (arrays are cached or immutable)
            self._fail(w, V.check_cluster_arrays(info.branching, centres, children, node_word, info.n_words, idf, offsets, images,
                                                 weights, l1, l2, info.image_count, depth=info.depth))
            self._memo[key] = True
        guests = self._guests(i, info, idf) if info.guest_count else None
        tree = VocabularyTree(info.branching, info.depth, centres, children, node_word, kind=tree_kind)
        return ClusterIndex(tree, idf, InvertedFile(offsets, images, weights), info.image_start, info.image_count, l1, l2,
                            info.score_mean, info.score_std, guests=guests)

    def _guests(self, i: int, info: ClusterInfo, idf: np.ndarray) -> ClusterGuests:
        """Cluster ``i``'s guests (format 1.5), decoded one section at a time and checked once: images strictly
        increasing outside the cluster's range, postings over guest-local indices in the host's words, norms."""
        w = f"cluster {i} guests"
        f = self._cluster_fields(i)
        arrays = {}
        for name, (dt, shape) in V.guest_layout(info.n_words, info.guest_count, info.guest_nnz).items():
            arrays[name] = self.array(f[name], f"cluster {i} {name}", dtype=dt, ndim=len(shape))
        images = arrays["guests.images"]
        offsets, posted, weights = arrays["guests.inverted.offsets"], arrays["guests.inverted.images"], arrays["guests.inverted.weights"]
        l1, l2 = arrays["guests.norms_l1"], arrays["guests.norms_l2"]
        key = f"guests_checked{i}"
        if key not in self._memo:
            self._fail(w, V.check_guest_images(images, info.image_start, info.image_count, self.n_images))
            self._fail(w, V.check_postings(info.n_words, idf, offsets, posted, weights, l1, l2, info.guest_count))
            self._memo[key] = True
        return ClusterGuests(images, InvertedFile(offsets, posted, weights), l1, l2)

    # ------------------------------------------------ geometry (format >= 1.1)
    def cluster_geometry(self, i: int) -> Optional["GeometryView"]:
        """Cluster ``i``'s geometric record (blocks decoded lazily), or None for a bundle without one (format 1.0)."""
        i = self._cluster_index(i)
        key = f"geo{i}"
        if key not in self._memo:
            self._memo[key] = self._read_geometry(i)
        return self._memo[key]

    @_guard("cluster geometry")
    def _read_geometry(self, i: int) -> Optional["GeometryView"]:
        from .geometry_reader import read_cluster_geometry

        return read_cluster_geometry(self, i)

    def guest_geometry(self, i: int) -> Optional["GeometryView"]:
        """The geometric record of cluster ``i``'s guests (format 1.5; guest-local indices, the host's words), or
        None when the cluster has no guests or no geometric record."""
        i = self._cluster_index(i)
        key = f"guestgeo{i}"
        if key not in self._memo:
            self._memo[key] = self._read_guest_geometry(i)
        return self._memo[key]

    @_guard("cluster guests geometry")
    def _read_guest_geometry(self, i: int) -> Optional["GeometryView"]:
        from .geometry_reader import read_guest_geometry

        return read_guest_geometry(self, i)

    @property
    def n_guests(self) -> int:
        """Guests over all clusters (format 1.5; 0 for older bundles): images indexed by a cluster besides their own."""
        return sum(self.cluster_info(c).guest_count for c in range(self.n_clusters))

    @property
    def has_geometry(self) -> bool:
        """Whether every cluster carries a geometric record (bundles written by format >= 1.1 builders)."""
        return self._memoize("has_geo", self._has_geometry)

    @_guard("metadata: cluster geometry")
    def _has_geometry(self) -> bool:
        return all(self._fb_cluster(c).Geometry() is not None for c in range(self.n_clusters))

    @property
    def verification(self) -> Optional[VerificationModel]:
        """The verification / fusion / confidence parameters fitted at build time, or None."""
        key = "verification"
        if key not in self._memo:
            self._memo[key] = self._read_verification()
        return self._memo[key]

    @_guard("metadata: verification")
    def _read_verification(self) -> Optional[VerificationModel]:
        from .geometry_reader import read_verification

        return read_verification(self)

    # ---------------------------------------------------------------- images
    @property
    def n_images(self) -> int:
        return self._memoize("n_images", self._n_images)

    @_guard("metadata: images")
    def _n_images(self) -> int:
        return int(self._table(self._fb.Images(), "images").Count())

    def _image_columns(self) -> dict[str, np.ndarray]:
        return self._memoize("imgcols", self._load_image_columns)

    @_guard("images")
    def _load_image_columns(self) -> dict[str, np.ndarray]:
        im = self._table(self._fb.Images(), "images")
        n = self.n_images
        si = lambda v, name: self._sec_index(v, f"images.{name}")  # noqa: E731
        cols = {
            "cluster": self.array(si(im.ClusterSection(), "cluster_section"), "images.cluster", dtype="<i4", ndim=1),
            "flags": self.array(si(im.FlagsSection(), "flags_section"), "images.flags", dtype="|u1", ndim=1),
            "position": self.array(si(im.PositionSection(), "position_section"), "images.position", dtype="<f4", ndim=2),
            "heading": self.array(si(im.HeadingSection(), "heading_section"), "images.heading", dtype="<f4", ndim=1),
            "offsets": self.array(si(im.StringOffsetsSection(), "string_offsets_section"), "images.string_offsets", dtype="<u8", ndim=1),
            "data": self.array(si(im.StringDataSection(), "string_data_section"), "images.string_data", dtype="|u1", ndim=1),
        }
        for name, shape in (("cluster", (n,)), ("flags", (n,)), ("position", (n, 3)), ("heading", (n,)), ("offsets", (3 * n + 1,))):
            if cols[name].shape != shape:
                raise CorruptBundleError(f"{self.path}: images.{name}: shape {cols[name].shape}, expected {shape} for {n} images")
        self._fail("images", V.check_image_columns(cols["flags"], cols["position"], cols["heading"], cols["offsets"], cols["data"]))
        infos = [self.cluster_info(c) for c in range(self.n_clusters)]
        self._fail("images.cluster", V.check_image_clusters(cols["cluster"], [i.image_start for i in infos], [i.image_count for i in infos]))
        return cols

    def _image_record(self, cols: dict[str, np.ndarray], i: int, data: Union[bytes, np.ndarray]) -> ImageRecord:
        off = cols["offsets"]
        o = [int(x) for x in off[3 * i : 3 * i + 4]]
        nbytes = len(data)
        if not (o[0] <= o[1] <= o[2] <= o[3] <= nbytes):
            raise CorruptBundleError(f"{self.path}: image {i}: string offsets {o} not rising within the {nbytes}-byte string pool")
        s = []
        for j, what in enumerate(("image_id", "place", "source")):
            raw = data[o[j] : o[j + 1]]
            s.append(self._text(raw if isinstance(raw, bytes) else raw.tobytes(), f"image {i} {what}"))
        cl = int(cols["cluster"][i])
        if not 0 <= cl < self.n_clusters:
            raise CorruptBundleError(f"{self.path}: image {i}: cluster {cl} outside 0..{self.n_clusters - 1}")
        flags = int(cols["flags"][i])
        pos = tuple(float(v) for v in cols["position"][i]) if flags & 1 else None
        heading = float(cols["heading"][i]) if flags & 2 else None
        return ImageRecord(image_id=s[0], place=s[1], source=s[2], cluster=cl, position=pos, heading=heading)  # type: ignore[arg-type]

    def image(self, i: int) -> ImageRecord:
        """Record of image ``i`` (global index, bundle order)."""
        i, n = int(i), self.n_images
        if not 0 <= i < n:
            raise IndexError(f"image {i} out of range (bundle has {n})")
        return self._image(i)

    @_guard("images")
    def _image(self, i: int) -> ImageRecord:
        cached = self._memo.get("images")
        if cached is not None:
            return cached[i]
        cols = self._image_columns()
        return self._image_record(cols, i, cols["data"])

    @_guard("images")
    def images(self) -> list[ImageRecord]:
        """All image records (built once, then cached)."""
        def build() -> list[ImageRecord]:
            cols = self._image_columns()  # string offsets checked there
            data = cols["data"].tobytes()
            return [self._image_record(cols, i, data) for i in range(self.n_images)]

        return self._memoize("images", build)

    @property
    def image_descriptors(self) -> np.ndarray:
        """(n_images, dim) float16 read-only view."""
        return self._memoize("descriptors", self._descriptors)

    @_guard("image_descriptors")
    def _descriptors(self) -> np.ndarray:
        i = self._sec_index(self._fb.ImageDescriptorsSection(), "image_descriptors_section")
        arr = self.array(i, "image_descriptors", dtype="<f2", ndim=2)
        if arr.shape[0] != self.n_images:
            raise CorruptBundleError(f"{self.path}: image_descriptors: {arr.shape[0]} rows for {self.n_images} images")
        if arr.shape[1] != self.global_config.dim:
            raise CorruptBundleError(f"{self.path}: image_descriptors: dimension {arr.shape[1]} != global_config.dim {self.global_config.dim}")
        self._fail("image_descriptors", V.check_finite("image_descriptors", arr))
        return arr

    # ------------------------------------------------------------- hierarchy
    @property
    def hierarchy(self) -> Optional[Hierarchy]:
        """Hierarchical places (format 1.1), or None when the bundle has none (1.0 bundles)."""
        if "hierarchy" not in self._memo:
            self._memo["hierarchy"] = self._hierarchy()
        return self._memo["hierarchy"]

    def _strings(self, off_ref: int, data_ref: int, where: str, max_count: int) -> tuple[str, ...]:
        # declared sizes first: a crafted table must not make the reader decode gigabytes to refuse it
        s_off = self._declared(off_ref, f"{where} offsets", "<u8", (None,))
        if not 1 <= s_off.uncompressed_length // 8 <= max_count + 1:
            raise CorruptBundleError(f"{self.path}: {where}: {s_off.uncompressed_length // 8 - 1} strings, expected 0..{max_count}")
        s_data = self._declared(data_ref, f"{where} data", "|u1", (None,))
        if s_data.uncompressed_length > max(max_count, 1) * V.MAX_IMAGE_STRING_BYTES:
            raise CorruptBundleError(f"{self.path}: {where}: {s_data.uncompressed_length} bytes for at most {max_count} "
                                     f"strings, over {V.MAX_IMAGE_STRING_BYTES} bytes per string")
        off = self.array(s_off.index, f"{where} offsets", dtype="<u8", ndim=1)
        data = self.array(s_data.index, f"{where} data", dtype="|u1", ndim=1)
        o = off.astype(np.int64, copy=False) if int(off.max(initial=0)) < (1 << 62) else None
        if o is None or o[0] != 0 or (np.diff(o) < 0).any() or int(o[-1]) > data.size:
            raise CorruptBundleError(f"{self.path}: {where}: string offsets not rising from 0 within the {data.size}-byte pool")
        raw = data.tobytes()
        return tuple(self._text(raw[o[j]:o[j + 1]], f"{where} string {j}") for j in range(len(o) - 1))

    @_guard("hierarchy")
    def _hierarchy(self) -> Optional[Hierarchy]:
        h = self._fb.Hierarchy()
        if h is None:
            return None
        n = self.n_images
        nl = int(h.LevelsLength())
        if not 1 <= nl <= MAX_LEVELS:
            raise CorruptBundleError(f"{self.path}: hierarchy: {nl} levels (1..{MAX_LEVELS} allowed)")
        names, values, rel = [], [], []
        for lv in range(nl):
            t = self._table(h.Levels(lv), f"hierarchy level {lv}")
            names.append(self._text(t.Name(), f"hierarchy level {lv} name"))
            values.append(self._strings(t.ValueOffsetsSection(), t.ValueDataSection(), f"hierarchy level {lv} values", max(n, 1)))
            r = float(t.Reliability())
            if not 0.0 <= r <= 1.0:
                raise CorruptBundleError(f"{self.path}: hierarchy level {lv}: reliability {r} outside [0, 1]")
            rel.append(r)
        if len(set(names)) != nl or not all(names):
            raise CorruptBundleError(f"{self.path}: hierarchy: level names must be distinct and non-empty")
        # every per-image section's declared shape is checked before a byte of it is decoded
        s_iv = self._declared(h.ImageValuesSection(), "hierarchy.image_values", "<u4", (n, nl))
        s_fl = self._declared(h.ImageFlagsSection(), "hierarchy.image_flags", "|u1", (n,))
        s_iw = self._declared(h.ImageWalkSection(), "hierarchy.image_walk", "<i4", (n, 2))
        iv = self.array(s_iv.index, "hierarchy.image_values", dtype="<u4", ndim=2)
        for lv in range(nl):
            if n and int(iv[:, lv].max()) >= len(values[lv]):
                raise CorruptBundleError(f"{self.path}: hierarchy.image_values: level {lv} index outside 0..{len(values[lv]) - 1}")
        fl = self.array(s_fl.index, "hierarchy.image_flags", dtype="|u1", ndim=1)
        walks = self._strings(h.WalkOffsetsSection(), h.WalkDataSection(), "hierarchy walks", max(n, 1))
        iw = self.array(s_iw.index, "hierarchy.image_walk", dtype="<i4", ndim=2)
        if n and (int(iw[:, 0].min()) < -1 or int(iw[:, 0].max()) >= len(walks)):
            raise CorruptBundleError(f"{self.path}: hierarchy.image_walk: walk id outside -1..{len(walks) - 1}")
        alpha = float(h.WalkEvidenceExponent())  # 1.0 in bundles before 1.3
        if not 0.0 < alpha <= 1.0:  # also NaN
            raise CorruptBundleError(f"{self.path}: hierarchy: walk_evidence_exponent {alpha} outside (0, 1]")
        return Hierarchy(tuple(names), tuple(values), iv, fl, walks, iw, tuple(rel), alpha)

    # --------------------------------------------------------------- routing
    @property
    def routing(self) -> Optional[Routing]:
        """The router, local aggregate and auto-visit parameters (format 1.2), or None (1.0 / 1.1 bundles,
        or built without); the aggregate's sections are decoded and checked on first access."""
        if "routing" not in self._memo:
            self._memo["routing"] = self._read_routing()
        return self._memo["routing"]

    @_guard("routing")
    def _read_routing(self) -> Optional[Routing]:
        return read_routing(self)

    # --------------------------------------------------------------- content
    def content_header(self) -> BundleContent:
        """Everything except the clusters and image records (``clusters=[]``, ``images=[]``); arrays are views."""
        return BundleContent(
            producer=self.producer,
            created_unix=self.created_unix,
            model=self.model,
            global_config=self.global_config,
            local_config=self.local_config,
            decomposition=self.decomposition,
            clusters=[],
            images=[],
            image_descriptors=self.image_descriptors,
            onnx_model=self.onnx_model_bytes(),
            build_report_json=self.build_report_json,
            verification=self.verification,
            hierarchy=self.hierarchy,
            routing=self.routing,
        )

    def to_content(self) -> BundleContent:
        """The complete BundleContent (decodes every cluster); ``write_bundle`` of it reproduces the file."""
        c = self.content_header()
        c.clusters = [self.cluster(i) for i in range(self.n_clusters)]
        for i, cl in enumerate(c.clusters):
            g = self.cluster_geometry(i)
            cl.geometry = g.materialize() if g is not None else None
            if cl.guests is not None:
                gg = self.guest_geometry(i)
                cl.guests.geometry = gg.materialize() if gg is not None else None
        c.images = list(self.images())
        return c

    # ---------------------------------------------------------------- verify
    @_guard("verify")
    def verify_checksums(self) -> None:
        """Check every section's CRC-32 now (no decoding), so damage anywhere is refused before first use.  Each
        section's pages leave the resident set once checked (:meth:`_release_pages`), so this pass does not leave
        the whole file counted against the process."""
        for s in self.sections:
            self._verify_section(s)
            self._release_pages(s.offset, s.length)

    @_guard("verify")
    def verify(self) -> None:
        """Check every section checksum and the consistency of everything; raises BundleError."""
        for s in self.sections:
            self._check_section(s, "verify", None, None)
            self._verified.discard(s.index)
            self._verify_section(s)
            if s.codec == "zstd":
                self._decode(s, "verify")
        # The open checks already ran; these run the content checks of every part (the same functions
        # the SDK's first use of each part runs, so inspect refuses exactly what a query would).
        self.model, self.global_config, self.local_config, self.producer, self.build_report_json  # noqa: B018
        self.decomposition, self.image_descriptors  # noqa: B018
        self.onnx_model_bytes()
        self.hierarchy  # noqa: B018  (checks its sections and bounds)
        self.images()
        for c in range(self.n_clusters):
            self.cluster(c)
            for g in (self.cluster_geometry(c), self.guest_geometry(c)):
                if g is not None:
                    g.materialize()  # decodes and checks every block
        self.verification  # noqa: B018
        self.routing  # noqa: B018  (decodes and checks the aggregate's sections)
