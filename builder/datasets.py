"""Dataset adapters for evaluation: which images form the gallery, which are queries,
and which gallery images are correct answers for a query.

Data is read in place from the data root (``--data-root``, else ``$VFOREST_DATA``,
else ``../shared/datasets`` beside the project root); nothing is copied.

Datasets and their relevance definitions
----------------------------------------
``ie_tower``
    Images under ``ie_tower/data/``, metadata ``data/metadata/dataset.csv``.
    A place is the pair ``(label, area)``; gallery/query come from the CSV's
    ``split`` column (2,373 / 504).  The clip id is the file stem before
    ``_frame_NNNNNN``.

    * protocol ``given``: a gallery image is correct for a query when it has the
      same place.  Nothing is excluded.
    * protocol ``cross-clip``: the realistic case.  Gallery images from the
      query's *own clip* are **excluded from the ranking** (removed from the
      result list before ranks are counted, so they neither help nor take a
      rank); a gallery image is correct when it has the same place and comes
      from a different clip.  Queries whose place has no gallery image from
      another clip cannot be answered at all and are **dropped** (their number
      is reported as ``n_dropped_queries``).

``ukbench_subset``
    56 images ``ukbenchNNNNN.jpg``; group = number // 4.  Every image is both
    a gallery image and a query ("query with the database images").  For
    Recall@k and mAP the query image itself is excluded from the ranking and
    the other three group members are the correct answers.  The UKBench score
    is computed on the *unfiltered* ranking: the number of images of the
    query's group (the query itself included) among the top 4, averaged over
    queries (0..4).

``vprbench_corridor``
    ``datasets/corridor/ref`` is the gallery, ``query`` the queries (111 each).
    Ground truth ``ground_truth_new.npy`` is an object array (111, 2): row i =
    [i, list of correct ref indices].  It is read with a restricted unpickler
    that only admits numpy's array reconstruction (no arbitrary code), and the
    contents are validated to be integers.

Generic CSV (your own installation)
    ``load_dataset("/path/to/places.csv")``: a CSV with a header row and columns

    ========  =========  ===========================================================
    column    required   meaning
    ========  =========  ===========================================================
    image     yes        image path, relative to the CSV's folder (or absolute)
    place     yes        place label; images with the same label are correct answers
    split     yes        ``gallery`` (in the bundle) or ``query``
    x, y, z   no         position (metres, any fixed frame); enables the φ measure
    clip      no         capture session / video id (else the file stem before ``_frame_N``, as the build
                         reads a walk); enables ``cross-clip`` and the walk protocol
    heading   no         degrees
    ========  =========  ===========================================================

    The file is read as the builder reads its metadata CSV (UTF-8, no NUL bytes, each column
    name at most once); heading, like x, y, z, must be a finite number.

    A query is correct at rank k when one of the top k gallery images has its
    place.  With positions, the position measure φ (acceptance within d_max) is
    also reported.
"""

from __future__ import annotations

import csv
import io
import os
import pickle
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional, Sequence

import numpy as np

from .hierarchy import walk_of

PROJECT_ROOT = Path(__file__).resolve().parents[1]
BUILTIN = ("ie_tower", "ukbench_subset", "vprbench_corridor")
PROTOCOLS = ("given", "cross-clip")

IE_TOWER_LEVELS = ("floor", "area")  # a place is (floor = the CSV's label, area)
_UKB_RE = re.compile(r"^ukbench(\d+)$")


class DatasetError(ValueError):
    """A dataset is missing, malformed, or asked for with an unknown name or protocol."""


@dataclass(frozen=True)
class Item:
    """One image of a dataset."""

    index: int  # position in its list (gallery or queries)
    path: str  # absolute path of the image file
    source: str  # path relative to the dataset's image root (what a bundle stores as ImageRecord.source)
    place: str
    split: str  # "gallery" | "query"
    clip: Optional[str] = None
    position: Optional[tuple[float, float, float]] = None
    heading: Optional[float] = None
    group: Optional[int] = None  # ukbench group
    key: str = ""  # dataset-wide identity (same image in gallery and queries => same key)
    levels: tuple[str, ...] = ()  # place hierarchy values, coarse to fine (Dataset.level_names)


@dataclass
class Dataset:
    name: str
    protocol: str
    image_root: str  # folder the sources are relative to (the folder to build a bundle from)
    gallery: list[Item]
    queries: list[Item]
    relevance: str  # one-line human description of the relevance definition
    metadata_csv: Optional[str] = None  # CSV to hand to the builder, when the dataset has one
    n_dropped_queries: int = 0
    _truth: Optional[dict[int, frozenset[int]]] = field(default=None, repr=False)  # explicit ground truth
    _gallery_by_source: Optional[dict[str, int]] = field(default=None, repr=False)
    level_names: tuple[str, ...] = ()  # place hierarchy (ie_tower: floor, area); empty = flat places

    # ---- relevance ---------------------------------------------------------------------------
    def is_excluded(self, query: Item, g: Item) -> bool:
        """True when ``g`` is removed from the ranking for ``query`` (counts neither way)."""
        if query.key and query.key == g.key:
            return True  # the query image itself (ukbench: every image is also a query)
        if self.protocol == "cross-clip" and query.clip is not None and query.clip == g.clip:
            return True
        return False

    def is_correct(self, query: Item, g: Item) -> bool:
        if self.is_excluded(query, g):
            return False
        if self._truth is not None:
            return g.index in self._truth.get(query.index, frozenset())
        return query.place == g.place

    def relevant(self, query: Item) -> list[int]:
        """Gallery indices that are correct answers for ``query``."""
        if self._truth is not None:
            return sorted(i for i in self._truth.get(query.index, ()) if not self.is_excluded(query, self.gallery[i]))
        return [g.index for g in self._by_place().get(query.place, []) if self.is_correct(query, g)]

    def excluded(self, query: Item) -> list[int]:
        """Gallery indices removed from the ranking for ``query``."""
        out = []
        if query.key:
            j = self._by_key().get(query.key)
            if j is not None:
                out.append(j)
        if self.protocol == "cross-clip" and query.clip is not None:
            out.extend(g.index for g in self._by_clip().get(query.clip, []) if g.index not in out)
        return sorted(out)

    def same_group(self, query: Item, g: Item) -> bool:
        """UKBench: same object group, the query itself included."""
        return query.group is not None and query.group == g.group

    # ---- matching bundle images to dataset items ----------------------------------------------
    def gallery_index_of_source(self, source: str) -> int:
        """Gallery index of a bundle ImageRecord.source (relative path); -1 when unknown."""
        if self._gallery_by_source is None:
            m: dict[str, int] = {}
            for g in self.gallery:
                m[_norm(g.source)] = g.index
                m.setdefault(_norm(os.path.basename(g.source)), g.index)
            self._gallery_by_source = m
        s = _norm(source)
        j = self._gallery_by_source.get(s)
        if j is None and os.path.isabs(source):
            try:
                j = self._gallery_by_source.get(_norm(os.path.relpath(source, self.image_root)))
            except ValueError:
                j = None
        if j is None:
            # sources may be relative to a sub-folder of the image root (e.g. "floor1/x.jpg")
            for cand, idx in self._gallery_by_source.items():
                if cand.endswith("/" + s) or s.endswith("/" + cand):
                    j = idx
                    break
        return -1 if j is None else j

    def map_bundle_sources(self, sources: Sequence[str]) -> np.ndarray:
        """(n_bundle,) int64: gallery index of every bundle image (-1 = not in this dataset's gallery)."""
        return np.array([self.gallery_index_of_source(s) for s in sources], dtype=np.int64)

    # ---- helpers ---------------------------------------------------------------------------------
    def _by_place(self) -> dict[str, list[Item]]:
        if not hasattr(self, "_place_cache"):
            d: dict[str, list[Item]] = {}
            for g in self.gallery:
                d.setdefault(g.place, []).append(g)
            self._place_cache = d
        return self._place_cache

    def _by_clip(self) -> dict[str, list[Item]]:
        if not hasattr(self, "_clip_cache"):
            d: dict[str, list[Item]] = {}
            for g in self.gallery:
                if g.clip is not None:
                    d.setdefault(g.clip, []).append(g)
            self._clip_cache = d
        return self._clip_cache

    def _by_key(self) -> dict[str, int]:
        if not hasattr(self, "_key_cache"):
            self._key_cache = {g.key: g.index for g in self.gallery if g.key}
        return self._key_cache

    @property
    def has_positions(self) -> bool:
        return bool(self.gallery) and all(g.position is not None for g in self.gallery) and all(
            q.position is not None for q in self.queries
        )

    def limit(self, n: Optional[int], seed: int = 0) -> "Dataset":
        """A copy with at most ``n`` queries, evenly spread (deterministic), gallery unchanged."""
        if n is None or n >= len(self.queries):
            return self
        if n <= 0:
            raise DatasetError(f"--limit must be positive, got {n}")
        pick = np.unique(np.linspace(0, len(self.queries) - 1, n).round().astype(int))
        qs = [self.queries[i] for i in pick]
        truth = self._truth
        if truth is not None:
            truth = {new: truth.get(q.index, frozenset()) for new, q in enumerate(qs)}
        qs = [_reindex(q, new) for new, q in enumerate(qs)]
        return Dataset(self.name, self.protocol, self.image_root, self.gallery, qs, self.relevance,
                       self.metadata_csv, self.n_dropped_queries, truth, level_names=self.level_names)

    def restrict_gallery(self, keep: Sequence[int]) -> "Dataset":
        """A copy whose gallery is only ``keep`` (e.g. the images a bundle actually holds), re-indexed;
        queries left without any correct answer are dropped (counted in ``n_dropped_queries``)."""
        keep = sorted(set(int(i) for i in keep))
        if len(keep) == len(self.gallery):
            return self
        new_of = {old: new for new, old in enumerate(keep)}
        gallery = [_reindex(self.gallery[old], new) for new, old in enumerate(keep)]
        truth = None
        if self._truth is not None:
            truth = {q.index: frozenset(new_of[i] for i in self._truth.get(q.index, ()) if i in new_of)
                     for q in self.queries}
        ds = Dataset(self.name, self.protocol, self.image_root, gallery, list(self.queries), self.relevance,
                     self.metadata_csv, self.n_dropped_queries, truth, level_names=self.level_names)
        kept = [q for q in ds.queries if ds.relevant(q)]
        if not kept:
            raise DatasetError(f"dataset {self.name!r}: no query has a correct answer among the {len(keep)} "
                               f"gallery images kept")
        if len(kept) < len(ds.queries):
            if truth is not None:
                truth = {new: truth.get(q.index, frozenset()) for new, q in enumerate(kept)}
            ds = Dataset(self.name, self.protocol, self.image_root, gallery,
                         [_reindex(q, i) for i, q in enumerate(kept)], self.relevance, self.metadata_csv,
                         self.n_dropped_queries + len(ds.queries) - len(kept), truth, level_names=self.level_names)
        return ds

    def summary(self) -> dict:
        return {
            "name": self.name,
            "protocol": self.protocol,
            "n_gallery": len(self.gallery),
            "n_queries": len(self.queries),
            "n_dropped_queries": self.n_dropped_queries,
            "n_places": len({g.place for g in self.gallery}),
            "has_positions": self.has_positions,
            "relevance": self.relevance,
        }


def _reindex(item: Item, index: int) -> Item:
    from dataclasses import replace

    return replace(item, index=index)


def _norm(p: str) -> str:
    return p.replace("\\", "/").lstrip("./") if not p.startswith("../") else p.replace("\\", "/")


def clip_of(path: str) -> str:
    """Clip (video) id of an ie_tower frame: the build's walk of the file (the stem before ``_frame_NNNNNN``), else the
    file's own stem."""
    return walk_of(path, None) or Path(path).stem


def default_data_root() -> Path:
    env = os.environ.get("VFOREST_DATA")
    if env:
        return Path(env)
    return PROJECT_ROOT.parent / "shared" / "datasets"


def load_dataset(name_or_csv: str | os.PathLike, data_root: str | os.PathLike | None = None, *,
                 protocol: str = "given", levels: Sequence[str] | str | None = None) -> Dataset:
    """Load a built-in dataset by name or a generic CSV by path."""
    if protocol not in PROTOCOLS:
        raise DatasetError(f"unknown protocol {protocol!r}; choose one of {', '.join(PROTOCOLS)}")
    name = os.fspath(name_or_csv)
    root = Path(data_root) if data_root is not None else default_data_root()
    if name in BUILTIN:
        folder = root / name
        if not folder.is_dir():
            raise DatasetError(f"dataset {name!r} not found at {folder} (use --data-root DIR or set VFOREST_DATA)")
        loader: Callable[[Path, str], Dataset] = {
            "ie_tower": _load_ie_tower,
            "ukbench_subset": _load_ukbench,
            "vprbench_corridor": _load_corridor,
        }[name]
        return loader(folder, protocol)
    if name.lower().endswith(".csv") or os.path.isfile(name):
        return load_csv_dataset(name, protocol=protocol, levels=levels)
    raise DatasetError(f"unknown dataset {name!r}: use one of {', '.join(BUILTIN)} or a path to a CSV file")


# ---------------------------------------------------------------------------------------------------
def _read_csv(path: Path) -> list[dict[str, str]]:
    """The CSV's rows keyed by header name, read and checked by the builder's own CSV intake
    (size, UTF-8, NUL bytes, record separators, duplicate columns)."""
    from .errors import MetadataError
    from .extract import csv_columns, read_csv_text

    try:
        # newline="": only CSV line ends split records (not U+2028 and friends), as the builder reads
        reader = csv.DictReader(io.StringIO(read_csv_text(path), newline=""))
        if reader.fieldnames is not None:
            csv_columns(reader.fieldnames, f"CSV {path}")  # before any row: a dict keeps a repeated name's last cell
        rows = list(reader)
    except MetadataError as exc:
        raise DatasetError(str(exc)) from None
    except csv.Error as exc:  # e.g. a field over the csv module's size limit
        raise DatasetError(f"cannot read CSV {path}: {exc}") from None
    if not rows:
        raise DatasetError(f"CSV {path} has no data rows")
    return rows


def _finish(name: str, protocol: str, root: Path, gallery: list[Item], queries: list[Item], relevance: str,
            metadata_csv: Optional[str] = None, truth=None, level_names: tuple[str, ...] = ()) -> Dataset:
    if not gallery:
        raise DatasetError(f"dataset {name!r} has no gallery images")
    if not queries:
        raise DatasetError(f"dataset {name!r} has no query images")
    ds = Dataset(name, protocol, str(root), gallery, queries, relevance, metadata_csv, 0, truth, level_names=level_names)
    if protocol == "cross-clip":
        if any(q.clip is None for q in queries):
            raise DatasetError(f"dataset {name!r} has no clip ids, so the cross-clip protocol is undefined")
        kept = [q for q in queries if ds.relevant(q)]
        ds.n_dropped_queries = len(queries) - len(kept)
        if not kept:
            raise DatasetError(f"dataset {name!r}: no query has a correct answer from another clip")
        if truth is not None:
            truth = {new: truth.get(q.index, frozenset()) for new, q in enumerate(kept)}
        ds.queries = [_reindex(q, i) for i, q in enumerate(kept)]
        ds._truth = truth
    return ds


def _load_ie_tower(folder: Path, protocol: str) -> Dataset:
    data = folder / "data"
    csv_path = data / "metadata" / "dataset.csv"
    rows = _read_csv(csv_path)
    need = {"image_path", "label", "split", "area"}
    if not need <= set(rows[0]):
        raise DatasetError(f"{csv_path}: expected columns {sorted(need)}, got {sorted(rows[0])}")
    gallery: list[Item] = []
    queries: list[Item] = []
    for r in rows:
        src = r["image_path"].strip()
        split = r["split"].strip().lower()
        if split not in ("gallery", "query"):
            raise DatasetError(f"{csv_path}: unknown split {split!r} for {src}")
        lst = gallery if split == "gallery" else queries
        floor, area = r["label"].strip(), r["area"].strip()
        lst.append(Item(len(lst), str(data / src), src, f"{floor}/{area}", split,
                        clip=clip_of(src), key=src, levels=(floor, area)))
    rel = ("same (label, area)" if protocol == "given" else
           "same (label, area) from a different clip; the query's own clip is excluded from the ranking")
    return _finish("ie_tower", protocol, data, gallery, queries, rel, str(csv_path), level_names=IE_TOWER_LEVELS)


def _load_ukbench(folder: Path, protocol: str) -> Dataset:
    if protocol != "given":
        raise DatasetError("ukbench_subset has only the 'given' protocol (no clips)")
    items: list[Item] = []
    for p in sorted(folder.iterdir()):
        m = _UKB_RE.match(p.stem)
        if not m or p.suffix.lower() not in (".jpg", ".jpeg", ".png"):
            continue
        num = int(m.group(1))
        items.append(Item(len(items), str(p), p.name, f"group{num // 4:05d}", "gallery", group=num // 4, key=p.name))
    if not items:
        raise DatasetError(f"no ukbenchNNNNN.jpg images in {folder}")
    queries = [Item(i.index, i.path, i.source, i.place, "query", group=i.group, key=i.key) for i in items]
    return _finish("ukbench_subset", protocol, folder, items, queries,
                   "same group (number // 4), the query itself excluded; UKBench score counts the query too")


class _NumpyOnlyUnpickler(pickle.Unpickler):
    _ALLOWED = {
        ("numpy.core.multiarray", "_reconstruct"),
        ("numpy._core.multiarray", "_reconstruct"),
        ("numpy", "ndarray"),
        ("numpy", "dtype"),
    }

    def find_class(self, module, name):  # noqa: D401
        if (module, name) in self._ALLOWED:
            import numpy.core.multiarray  # noqa: F401  (resolve both spellings)

            return super().find_class(module, name)
        raise DatasetError(f"ground truth pickle refers to {module}.{name}; only numpy arrays are accepted")


def load_object_npy(path: str | os.PathLike) -> np.ndarray:
    """Read an object-dtype .npy without executing arbitrary pickled code."""
    with open(path, "rb") as fh:
        try:
            version = np.lib.format.read_magic(fh)
            if version == (1, 0):
                shape, fortran, dtype = np.lib.format.read_array_header_1_0(fh)
            else:
                shape, fortran, dtype = np.lib.format.read_array_header_2_0(fh)
        except ValueError as exc:
            raise DatasetError(f"{path}: not a .npy file ({exc})") from None
        if dtype != np.dtype(object):
            fh.seek(0)
            return np.load(fh, allow_pickle=False)
        try:
            arr = _NumpyOnlyUnpickler(io.BytesIO(fh.read())).load()
        except DatasetError:
            raise
        except Exception as exc:  # malformed pickle stream
            raise DatasetError(f"{path}: cannot decode object array ({exc})") from None
    if not isinstance(arr, np.ndarray) or arr.shape != tuple(shape):
        raise DatasetError(f"{path}: decoded object is not an array of shape {shape}")
    return arr


def _load_corridor(folder: Path, protocol: str) -> Dataset:
    if protocol != "given":
        raise DatasetError("vprbench_corridor has only the 'given' protocol (no clips)")
    base = folder / "datasets" / "corridor"
    gt_path = base / "ground_truth_new.npy"
    if not gt_path.is_file():
        raise DatasetError(f"ground truth not found: {gt_path}")
    gt = load_object_npy(gt_path)
    if gt.ndim != 2 or gt.shape[1] != 2:
        raise DatasetError(f"{gt_path}: expected shape (n, 2), got {gt.shape}")
    refs = sorted(p for p in (base / "ref").iterdir() if p.suffix.lower() in (".jpg", ".png"))
    qs = sorted(p for p in (base / "query").iterdir() if p.suffix.lower() in (".jpg", ".png"))
    gallery = [Item(i, str(p), f"ref/{p.name}", f"ref{i}", "gallery", key=f"ref/{p.name}") for i, p in enumerate(refs)]
    queries = [Item(i, str(p), f"query/{p.name}", f"query{i}", "query", key=f"query/{p.name}") for i, p in enumerate(qs)]
    truth: dict[int, frozenset[int]] = {}
    for row in gt:
        try:
            qi = int(row[0])
            refs_ok = frozenset(int(v) for v in list(row[1]))
        except (TypeError, ValueError):
            raise DatasetError(f"{gt_path}: malformed row {row!r}") from None
        if not 0 <= qi < len(queries) or any(not 0 <= v < len(gallery) for v in refs_ok):
            raise DatasetError(f"{gt_path}: index out of range in row {qi}")
        truth[qi] = refs_ok
    # place labels: a query's place is the set of its correct refs (for display only)
    return _finish("vprbench_corridor", protocol, base, gallery, queries,
                   "ref index in ground_truth_new.npy row (ref i-2 .. i+2)", None, truth)


def load_csv_dataset(path: str | os.PathLike, *, protocol: str = "given",
                     levels: Sequence[str] | str | None = None) -> Dataset:
    """Generic CSV: columns image, place, split, optional x, y, z, clip, heading (see module doc).

    ``levels`` (e.g. ``"site,deck,area"``): the place hierarchy, read exactly as the builder reads it
    (columns of those names, or the place as a path)."""
    from .errors import MetadataError
    from .extract import parse_metadata_number
    from .hierarchy import levels_of_row, parse_level_names

    csv_path = Path(path)
    rows = _read_csv(csv_path)
    try:
        level_names = parse_level_names(levels)
    except MetadataError as exc:
        raise DatasetError(str(exc)) from None
    cols = set(rows[0])
    need = {"image", "place", "split"}
    if level_names and all(n.lower() in {c.lower() for c in cols} for n in level_names):
        need = {"image", "split"}
    if not need <= cols:
        raise DatasetError(f"{csv_path}: needs columns {sorted(need)} (optional x,y,z,clip,heading); got {sorted(cols)}")
    has_xyz = {"x", "y", "z"} <= cols
    root = csv_path.parent
    gallery: list[Item] = []
    queries: list[Item] = []
    for line, r in enumerate(rows, start=2):
        src = (r.get("image") or "").strip()
        if not src:
            raise DatasetError(f"{csv_path}:{line}: empty image path")
        split = (r.get("split") or "").strip().lower()
        if split not in ("gallery", "query"):
            raise DatasetError(f"{csv_path}:{line}: split must be 'gallery' or 'query', got {split!r}")
        pos = None
        if has_xyz:
            try:
                pos = tuple(float(r[c]) for c in ("x", "y", "z"))
            except (TypeError, ValueError):
                raise DatasetError(f"{csv_path}:{line}: x, y, z must be numbers") from None
            if not all(np.isfinite(pos)):
                raise DatasetError(f"{csv_path}:{line}: non-finite position")
        try:  # the build's check: empty is unknown, else a finite number
            heading = parse_metadata_number(r.get("heading") or "", "heading", f"{csv_path}:{line}")
        except MetadataError as exc:
            raise DatasetError(str(exc)) from None
        clip = walk_of(src, (r.get("clip") or "").strip() or None)  # as the build reads the walk: the cell, else the name
        lst = gallery if split == "gallery" else queries
        full = src if os.path.isabs(src) else str(root / src)
        place = (r.get("place") or "").strip()
        lv: tuple[str, ...] = ()
        if level_names:
            cells = {str(k).strip().lower(): (v or "").strip() for k, v in r.items() if k is not None}
            try:
                lv = levels_of_row(level_names, cells, place, f"{csv_path}:{line}")
            except MetadataError as exc:
                raise DatasetError(str(exc)) from None
            place = place or "/".join(lv)
        lst.append(Item(len(lst), full, src, place, split, clip=clip, position=pos,
                        heading=heading, key=src, levels=lv))
    return _finish(csv_path.stem, protocol, root, gallery, queries,
                   "same place label" + (" from a different clip" if protocol == "cross-clip" else ""), str(csv_path),
                   level_names=level_names)


def write_build_csv(dataset: Dataset, path: str | os.PathLike) -> int:
    """Write the builder's metadata CSV (``image,place[,x,y,z][,heading][,<levels>][,clip]``) for the gallery only.

    With a place hierarchy (ie_tower: ``floor,area``) build with ``--levels floor,area``.

    Build the bundle from ``dataset.image_root`` with it, e.g. for ie_tower::

        vforest eval --dataset ie_tower --write-build-csv gallery.csv
        vforest build ../shared/datasets/ie_tower/data --metadata gallery.csv --model m.onnx -o site.vfb

    Returns the number of rows written.
    """
    has_pos = all(g.position is not None for g in dataset.gallery)
    has_heading = all(g.heading is not None for g in dataset.gallery)
    import io

    from vforest.format.atomic import write_atomic

    levels = list(dataset.level_names) if all(len(g.levels) == len(dataset.level_names) for g in dataset.gallery) else []
    has_clip = all(g.clip is not None for g in dataset.gallery)
    fh = io.StringIO(newline="")
    w = csv.writer(fh)
    w.writerow(["image", "place"] + (["x", "y", "z"] if has_pos else []) + (["heading"] if has_heading else [])
               + levels + (["clip"] if has_clip else []))
    for g in dataset.gallery:
        w.writerow([g.source.replace("\\", "/"), g.place] + (list(g.position) if has_pos else [])
                   + ([g.heading] if has_heading else []) + (list(g.levels) if levels else [])
                   + ([g.clip] if has_clip else []))
    write_atomic(path, fh.getvalue())
    return len(dataset.gallery)
