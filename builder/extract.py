"""Input side of the build: finding images, reading the metadata CSV, extracting features.

Metadata CSV
------------
UTF-8, comma separated, **header row required**.  Columns (order free, names
case-insensitive, each name at most once, unknown columns ignored):

* ``image``   (required) image file, relative to the IMAGES folder (``/`` separators),
* ``place``   (required) place label; images with the same label are the same place (cells are trimmed of
  leading and trailing spaces: each trimmed name, and names that become one place, are listed as warnings),
* ``x,y,z``   (optional, all three or none) position in metres, any site frame,
* ``heading`` (optional) degrees.

Empty x/y/z/heading cells mean "unknown" for that row.  When a CSV is given
only the images it lists are built (files in the folder that it does not list
are counted as ``unlisted``); without a CSV every image file under IMAGES
(recursively, sorted by relative path) is its own place.

Image ids are the relative path without its extension (``floor1/a.jpg`` ->
``floor1/a``); two files that map to the same id (``a.jpg`` and ``a.png``)
are a ``duplicate_id`` problem.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import math
import os
from concurrent.futures import ProcessPoolExecutor
import dataclasses
from dataclasses import asdict, dataclass, field
from pathlib import Path, PurePosixPath
from typing import Iterable, Optional, Sequence

import numpy as np

from vforest.format.atomic import atomic_output, remove_stale_temporaries_in
from vforest.format.model import LocalFeatureConfig, ModelDescriptor
from vforest.format.validate import CNN_INPUTS, MAX_IMAGE_STRING_BYTES
from vforest.sdk.features import ImageError, ImageTooLargeError, cnn_input, make_extractor, prepare_image

from .errors import BuildError, MetadataError, ModelFileError
from .hierarchy import compile_transit_pattern, levels_of_row, transit_of_row, walk_of

IMAGE_EXTENSIONS = frozenset({".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp", ".pgm", ".ppm", ".pbm"})

# a metadata CSV larger than this is refused before it is read into memory
MAX_METADATA_CSV_BYTES = 256 << 20

# issue kinds that remove an image from the build (errors) vs. keep it (warnings)
SKIP_KINDS = ("unreadable", "too_large", "empty_file", "missing_file", "duplicate_id", "bad_row", "cnn_failed")
WARN_KINDS = ("no_keypoints", "place_trimmed", "places_merged")


@dataclass
class Issue:
    kind: str  # one of SKIP_KINDS / WARN_KINDS
    file: str  # relative path (or the CSV name for bad rows)
    message: str
    line: Optional[int] = None  # CSV line number when it comes from the metadata

    def to_dict(self) -> dict:
        d = {"kind": self.kind, "file": self.file, "message": self.message}
        if self.line is not None:
            d["line"] = self.line
        return d

    def __str__(self) -> str:
        where = f"{self.file}" + (f" (CSV line {self.line})" if self.line is not None else "")
        return f"{where}: {self.message}"


def on_disk_names(files: Sequence[str]):
    """name -> the listed file it names: itself when listed, else the file equal to it under Unicode NFC (a CSV
    typed on one system names "café" in NFC, a folder copied from macOS holds it in NFD), else itself."""
    import unicodedata

    listed = set(files)
    by_nfc: dict[str, str] = {}
    for f in sorted(files):
        by_nfc.setdefault(unicodedata.normalize("NFC", f), f)
    return lambda name: name if name in listed else by_nfc.get(unicodedata.normalize("NFC", name), name)


@dataclass
class ImageEntry:
    source: str  # relative posix path
    image_id: str
    place: str
    position: Optional[tuple[float, float, float]] = None
    heading: Optional[float] = None
    levels: tuple[str, ...] = ()  # place hierarchy values, coarse to fine (builds with levels)
    transit: bool = False  # a stairs/lift place: coarser levels may change here
    walk: Optional[str] = None  # capture video (clip) id


@dataclass
class InputSet:
    entries: list[ImageEntry]
    issues: list[Issue] = field(default_factory=list)
    n_unlisted: int = 0  # image files in the folder not listed by the CSV
    n_non_image: int = 0  # files without an image extension (ignored)
    n_held_back: int = 0  # CSV rows with split = query (held back for evaluation, not built)


# The optional ``split`` column of the metadata CSV: rows in a database split are built, rows in a
# held-back split are left out of the bundle (the same CSV then drives `vforest eval --dataset CSV`).
DATABASE_SPLITS = ("", "gallery", "database", "db")
HELD_BACK_SPLITS = ("query", "test")


def relpath_posix(path: Path, root: Path) -> str:
    return PurePosixPath(*path.relative_to(root).parts).as_posix()


def image_id_of(source: str) -> str:
    p = PurePosixPath(source)
    return p.with_suffix("").as_posix() if p.suffix else p.as_posix()


def scan_images(images_dir: Path) -> tuple[list[str], int]:
    """All image files under ``images_dir`` (relative posix paths, sorted) and the count of other files."""
    files: list[str] = []
    other = 0
    for dirpath, dirnames, filenames in os.walk(images_dir):
        dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
        for name in filenames:
            if name.startswith("."):
                continue
            p = Path(dirpath) / name
            if p.suffix.lower() in IMAGE_EXTENSIONS:
                files.append(relpath_posix(p, images_dir))
            else:
                other += 1
    files.sort()
    return files, other


def parse_metadata_number(text: str, name: str, where: str) -> Optional[float]:
    """A CSV number cell: None when empty, else a finite float; MetadataError naming ``where`` otherwise.

    Shared by the build's reader and the eval CSV reader (builder/datasets.py)."""
    t = text.strip()
    if t == "":
        return None
    try:
        v = float(t)
    except ValueError:
        raise MetadataError(f"{where}: column {name!r} is not a number: {text!r}") from None
    if not math.isfinite(v):
        raise MetadataError(f"{where}: column {name!r} must be finite, got {text!r}")
    return v


def read_csv_text(csv_path: Path) -> str:
    """The CSV file's text (UTF-8, BOM dropped), refused with a MetadataError when missing, too large,
    not UTF-8, unreadable or binary.  Shared by the build's reader and the eval CSV reader."""
    csv_path = Path(csv_path)
    if not csv_path.is_file():
        raise MetadataError(f"metadata CSV not found: {csv_path}")
    size = csv_path.stat().st_size
    if size > MAX_METADATA_CSV_BYTES:
        raise MetadataError(f"metadata CSV {csv_path} is {size} bytes, over the {MAX_METADATA_CSV_BYTES}-byte limit")
    try:
        text = csv_path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError as exc:
        raise MetadataError(f"metadata CSV {csv_path} is not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    except OSError as exc:
        raise MetadataError(f"cannot read metadata CSV {csv_path}: {exc.strerror or exc}") from None
    if "\x00" in text:
        raise MetadataError(f"metadata CSV {csv_path} contains NUL bytes (a binary file?)")
    return text


def csv_records(text: str):
    """A csv.reader over ``text`` that splits records only at CSV line ends (\\n, \\r, \\r\\n outside quotes);
    str.splitlines would also split at U+2028, U+0085, \\x0b, \\x0c, \\x1c-\\x1e inside a cell."""
    return csv.reader(io.StringIO(text, newline=""))


def csv_columns(header: Sequence[str], where: str) -> dict[str, int]:
    """Header name (stripped, lower-cased) -> column index; a name given twice is a MetadataError.

    Empty names (trailing commas) may repeat: no column is looked up by an empty name."""
    cols: dict[str, int] = {}
    for i, h in enumerate(header):
        key = h.strip().lower()
        if key and key in cols:
            raise MetadataError(f"{where}: column {h.strip()!r} appears twice in the header "
                                f"(columns {cols[key] + 1} and {i + 1})")
        cols[key] = i
    return cols


def read_metadata(csv_path: Path, levels: tuple[str, ...] = (), transit_pattern: Optional[str] = None
                  ) -> tuple[list[tuple[int, ImageEntry]], list[Issue], list[str]]:
    """Parse the metadata CSV.

    Returns ``((line, entry) rows to build, row issues, sources of held-back rows)``; a row is held
    back when its optional ``split`` column says ``query``/``test``.  Raises MetadataError for a bad
    header.
    """
    csv_path = Path(csv_path)
    name = csv_path.name
    reader = csv_records(read_csv_text(csv_path))
    try:
        header = next(reader)
    except StopIteration:
        raise MetadataError(f"metadata CSV {csv_path} is empty; expected a header row 'image,place[,x,y,z][,heading]'") from None
    except csv.Error as exc:
        raise MetadataError(f"metadata CSV {csv_path}: unreadable header row: {exc}") from None
    cols = csv_columns(header, f"metadata CSV {csv_path}")
    level_cols = bool(levels) and all(n.lower() in cols for n in levels)  # levels as columns: place optional
    missing = [c for c in ("image", "place") if c not in cols and not (c == "place" and level_cols)]
    if missing:
        raise MetadataError(
            f"metadata CSV {csv_path}: header {header!r} lacks column(s) {', '.join(missing)}; "
            "expected a header row 'image,place[,x,y,z][,heading]'"
        )
    xyz = [c for c in ("x", "y", "z") if c in cols]
    if xyz and len(xyz) != 3:
        raise MetadataError(f"metadata CSV {csv_path}: give all of x,y,z or none (found only {','.join(xyz)})")
    rows: list[tuple[int, ImageEntry]] = []
    issues: list[Issue] = []
    held_back: list[str] = []
    pattern = compile_transit_pattern(transit_pattern) if levels else None
    raw_places: dict[str, list[int]] = {}  # the place cell as written -> lines of the rows built
    for lineno, rec in enumerate(_records(reader, name), start=2):
        if isinstance(rec, MetadataError):  # a row the csv module cannot parse (e.g. a field over its size limit)
            issues.append(Issue("bad_row", name, f"{name} line {lineno}: {rec}", line=lineno))
            continue
        if not rec or all(not c.strip() for c in rec):
            continue
        try:
            if len(rec) < len(header):
                rec = rec + [""] * (len(header) - len(rec))
            image = rec[cols["image"]].strip().replace("\\", "/")
            place = rec[cols["place"]].strip() if "place" in cols else ""
            lv: tuple[str, ...] = ()
            if levels:
                cells = {c: rec[i].strip() for c, i in cols.items()}
                where = f"{name} line {lineno}"
                lv = levels_of_row(levels, cells, place, where)
                place = place or "/".join(lv)
                transit = transit_of_row(cells, lv, pattern, where)
            if not image:
                raise MetadataError(f"{name} line {lineno}: empty 'image' cell")
            if image.startswith("/") or ".." in PurePosixPath(image).parts:
                raise MetadataError(f"{name} line {lineno}: image path {image!r} must be relative to the image folder")
            if not place:
                raise MetadataError(f"{name} line {lineno}: empty 'place' cell for {image!r}")
            for what, text in (("place", place), ("image path", image)):
                size = len(text.encode("utf-8"))
                if size > MAX_IMAGE_STRING_BYTES:
                    raise MetadataError(f"{name} line {lineno}: {what} is {size} bytes of UTF-8, over the bundle's "
                                        f"limit of {MAX_IMAGE_STRING_BYTES}")
            position = None
            if xyz:
                vals = [parse_metadata_number(rec[cols[c]], c, f"{name} line {lineno}") for c in ("x", "y", "z")]
                if all(v is not None for v in vals):
                    position = (vals[0], vals[1], vals[2])
                elif any(v is not None for v in vals):
                    raise MetadataError(f"{name} line {lineno}: x, y, z must be all given or all empty")
            heading = (parse_metadata_number(rec[cols["heading"]], "heading", f"{name} line {lineno}")
                       if "heading" in cols else None)
            image = PurePosixPath(image).as_posix()
            if "split" in cols:
                split = rec[cols["split"]].strip().lower()
                if split in HELD_BACK_SPLITS:
                    held_back.append(image)
                    continue
                if split not in DATABASE_SPLITS:
                    raise MetadataError(
                        f"{name} line {lineno}: split {rec[cols['split']].strip()!r} for {image!r}: expected "
                        f"gallery (or empty) to build it, or query to hold it back"
                    )
            clip = rec[cols["clip"]].strip() if "clip" in cols else None
            entry = ImageEntry(source=image, image_id=image_id_of(image), place=place, position=position, heading=heading,
                               walk=walk_of(image, clip))
            if levels:
                entry = dataclasses.replace(entry, levels=lv, transit=transit)
            rows.append((lineno, entry))
            if "place" in cols:
                raw_places.setdefault(rec[cols["place"]], []).append(lineno)
        except MetadataError as exc:
            issues.append(Issue("bad_row", name, str(exc), line=lineno))
    return rows, issues + trimmed_place_issues(raw_places, name), held_back


def trimmed_place_issues(raw_places: dict[str, list[int]], name: str) -> list[Issue]:
    """Warnings for place cells the reader trimmed (CSV convention): one per name changed, and one per place that
    several differently written names became.  ``raw_places``: cell as written -> CSV lines."""
    by_place: dict[str, list[str]] = {}
    for raw in raw_places:
        by_place.setdefault(raw.strip(), []).append(raw)
    merged, trimmed = [], []
    for place, raws in by_place.items():
        if len(raws) > 1:
            n = sum(len(raw_places[r]) for r in raws)
            merged.append(Issue("places_merged", name, f"places {' and '.join(repr(r) for r in raws)} differ only in "
                                f"leading or trailing spaces: all {n} rows are the one place {place!r}",
                                line=min(raw_places[r][0] for r in raws)))
        for raw in raws:
            if raw != place:
                lines = raw_places[raw]
                trimmed.append(Issue("place_trimmed", name, f"place {raw!r} has leading or trailing spaces: read as "
                                     f"{place!r} ({len(lines)} row{'s' if len(lines) > 1 else ''})", line=lines[0]))
    return merged + trimmed


def _file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def identical_images(images_dir: Path, entries: Sequence[ImageEntry]) -> list[tuple[ImageEntry, ImageEntry]]:
    """(image, earlier byte-identical image of another place) pairs: no query can tell those places apart.
    Only files whose sizes collide are hashed."""
    by_size: dict[int, list[ImageEntry]] = {}
    for e in entries:
        try:
            by_size.setdefault(os.stat(Path(images_dir) / e.source).st_size, []).append(e)
        except OSError:
            pass  # reported by extraction
    pairs = []
    for group in by_size.values():
        if len(group) < 2 or len({e.place for e in group}) < 2:
            continue
        first: dict[str, ImageEntry] = {}
        for e in group:
            try:
                digest = _file_sha256(Path(images_dir) / e.source)
            except OSError:
                continue
            other = first.setdefault(digest, e)
            if other.place != e.place:
                pairs.append((e, other))
    return pairs


def _records(reader, name: str):
    """The reader's rows; a row that csv cannot parse is yielded as a MetadataError (and reading goes on)."""
    while True:
        try:
            yield next(reader)
        except StopIteration:
            return
        except csv.Error as exc:
            yield MetadataError(str(exc))


def collect_inputs(images_dir: Path, metadata_csv: Optional[Path] = None, *, levels: tuple[str, ...] = (),
                   transit_pattern: Optional[str] = None) -> InputSet:
    """Resolve the list of images to build (sorted by relative path) and the input problems found so far."""
    images_dir = Path(images_dir)
    if not images_dir.exists():
        raise MetadataError(f"image folder not found: {images_dir}")
    if not images_dir.is_dir():
        raise MetadataError(f"not a folder: {images_dir} (pass the folder that holds the images)")
    files, n_other = scan_images(images_dir)
    issues: list[Issue] = []
    if metadata_csv is None:
        entries = [ImageEntry(source=f, image_id=image_id_of(f), place=image_id_of(f)) for f in files]
        n_unlisted = 0
        held_back: list[str] = []
    else:
        rows, issues, held_back = read_metadata(Path(metadata_csv), levels, transit_pattern)
        present = set(files)
        on_disk = on_disk_names(files)
        held_back = [on_disk(h) for h in held_back]
        seen: dict[str, int] = {}
        entries = []
        for lineno, e in rows:
            if on_disk(e.source) != e.source:  # the CSV spells a name in another Unicode normal form than the file
                e = dataclasses.replace(e, source=on_disk(e.source))
            if e.source in seen:
                issues.append(
                    Issue("duplicate_id", e.source, f"listed twice in the metadata CSV (lines {seen[e.source]} and {lineno}); the first row is used", line=lineno)
                )
                continue
            seen[e.source] = lineno
            if e.source not in present:
                p = images_dir / e.source
                why = "is not an image file (unknown extension)" if p.is_file() else "does not exist"
                # the folder itself is not named: the report goes into the bundle, which holds no path outside it
                issues.append(Issue("missing_file", e.source, f"listed in the metadata CSV but {why} in the image folder", line=lineno))
                continue
            entries.append(e)
        entries.sort(key=lambda e: e.source)
        n_unlisted = len(present - set(seen) - set(held_back))
    # two files with the same id (a.jpg / a.png)
    by_id: dict[str, ImageEntry] = {}
    unique: list[ImageEntry] = []
    for e in entries:
        if e.image_id in by_id:
            issues.append(Issue("duplicate_id", e.source, f"image id {e.image_id!r} is already used by {by_id[e.image_id].source}; ids are file names without extension"))
            continue
        by_id[e.image_id] = e
        unique.append(e)
    return InputSet(entries=unique, issues=issues, n_unlisted=n_unlisted, n_non_image=n_other,
                    n_held_back=len(held_back))


# --------------------------------------------------------------------------------------------
# local-feature kinds

#: ``vforest build --features`` -> what it extracts.  The kind is recorded in the bundle.
FEATURE_KINDS = ("rootsift", "orb")
DEFAULT_FEATURES = "orb"  # more accurate in time at every latency budget measured (benchmarks/results/query_budget.md)
# what the CNN input is resized from (format 1.6, SPEC.md §3.8): "feature_image" decodes a JPEG reduced and resizes
# the image the local features run on, cheaper than resizing the frame (benchmarks/results/query_cnn_input.md)
CNN_INPUT = "feature_image"
MAX_SIDE_RANGE = (16, 16384)  # the --max-side values a build (and export-model's calibration) accepts, in pixels
#: per-kind defaults of the settings a build leaves unset (chosen by benchmarks/sweep_features.py)
FEATURE_DEFAULTS = {
    "rootsift": {"max_features": 1000, "max_side": 640},
    "orb": {"max_features": 1000, "max_side": 640, "orb_scale_factor": 1.2, "orb_n_levels": 8, "orb_fast_threshold": 20},
}
_ORB_ONLY = ("orb_scale_factor", "orb_n_levels", "orb_fast_threshold")


def _view_scales(values) -> tuple[float, ...]:
    """Scale-space views as floats; a lone 1.0 is one view, written as none (the pre-1.4 config)."""
    try:
        views = tuple(float(v) for v in values)
    except (TypeError, ValueError):
        raise BuildError(f"view_scales must be numbers such as (1.0, 0.7071, 0.5), got {values!r}") from None
    return () if views == (1.0,) else views


def local_feature_config(cfg) -> LocalFeatureConfig:
    """The bundle's :class:`LocalFeatureConfig` from a build config's ``features`` and settings.

    Settings of another kind are refused, not ignored: ``rootsift`` with ``orb``, ``orb_*`` with ``rootsift``.
    """
    kind = cfg.features
    if kind not in FEATURE_KINDS:
        raise BuildError(f"unknown local features {kind!r}; use one of {', '.join(FEATURE_KINDS)}")
    dflt = FEATURE_DEFAULTS[kind]
    common = {
        "max_features": int(cfg.max_features if cfg.max_features is not None else dflt["max_features"]),
        "max_side": int(cfg.max_side if cfg.max_side is not None else dflt["max_side"]),
    }
    views = _view_scales(getattr(cfg, "view_scales", ()) or ())
    if kind == "rootsift":
        given = [f for f in _ORB_ONLY if getattr(cfg, f) is not None]
        if given:
            raise BuildError(f"{', '.join(given)}: ORB settings, but the features are rootsift (use --features orb)")
        lc = LocalFeatureConfig(kind="sift", rootsift=True if cfg.rootsift is None else bool(cfg.rootsift),
                                descriptor_dim=128, descriptor_layout="float32", view_scales=views, **common)
    else:
        if cfg.rootsift is not None:
            raise BuildError("rootsift / --no-rootsift is a SIFT setting; ORB descriptors are binary (drop it, or use --features rootsift)")
        if views:
            raise BuildError("view_scales / --views is a SIFT setting; ORB builds its own pyramid (--orb-levels, --orb-scale-factor); "
                                 "for views use --features rootsift")
        orb = {f: (getattr(cfg, f) if getattr(cfg, f) is not None else dflt[f]) for f in _ORB_ONLY}
        lc = LocalFeatureConfig(kind="orb", rootsift=False, descriptor_dim=32, descriptor_layout="bits-u8",
                                orb_scale_factor=float(orb["orb_scale_factor"]), orb_n_levels=int(orb["orb_n_levels"]),
                                orb_fast_threshold=int(orb["orb_fast_threshold"]), **common)
    from vforest.format.validate import check_local_config

    problem = check_local_config(lc)
    if problem:
        raise BuildError(f"local features: {problem}")
    return lc


# --------------------------------------------------------------------------------------------
# model + sidecar


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def sidecar_candidates(model_path: Path) -> list[Path]:
    model_path = Path(model_path)
    return [model_path.with_name(model_path.name + ".json"), model_path.with_suffix(".json")]


def model_descriptor_from_dict(d: dict) -> ModelDescriptor:
    if not isinstance(d, dict):  # a sidecar holding [] or "text"
        raise ModelFileError(f"expected a JSON object, got {type(d).__name__}")
    for key in ("model_descriptor", "model", "descriptor"):
        if isinstance(d.get(key), dict):
            d = d[key]
            break
    fields = ModelDescriptor.__dataclass_fields__
    kw = {k: v for k, v in d.items() if k in fields}
    for k in ("mean", "std"):
        if k in kw:
            kw[k] = tuple(float(v) for v in kw[k])
    return ModelDescriptor(**kw)


def load_model(model_path: Path) -> tuple[bytes, ModelDescriptor]:
    """Read the ONNX bytes and its ModelDescriptor.

    The descriptor comes from the model's own metadata (``vforest.model``, written by
    ``vforest export-model``; read with :func:`vforest.sdk.cnn.read_model_descriptor`).  A model made
    elsewhere may instead carry a sidecar JSON (``model.onnx.json`` or ``model.json``) holding the
    ModelDescriptor fields; its ``onnx_sha256``, when given, must match the file.
    """
    from vforest.sdk.cnn import CnnError, ModelExternalDataError, check_self_contained, read_model_descriptor

    model_path = Path(model_path)
    if not model_path.is_file():
        raise ModelFileError(f"ONNX model not found: {model_path}")
    try:
        data = model_path.read_bytes()
    except OSError as exc:
        raise ModelFileError(f"cannot read ONNX model {model_path}: {exc.strerror or exc}") from None
    if not data:
        raise ModelFileError(f"ONNX model {model_path} is empty (0 bytes)")
    try:
        check_self_contained(data)  # a sidecar descriptor does not make an external-data model acceptable
    except ModelExternalDataError as exc:
        raise ModelFileError(f"{model_path}: {exc}") from None
    except CnnError:
        pass  # not parseable as ONNX: reported below, with the sidecar's say
    sha = sha256_bytes(data)
    sidecar = next((p for p in sidecar_candidates(model_path) if p.is_file()), None)
    try:
        return data, read_model_descriptor(data)
    except CnnError as exc:
        if sidecar is None:
            raise ModelFileError(f"{model_path}: {exc}") from None
    try:
        desc = model_descriptor_from_dict(json.loads(sidecar.read_text(encoding="utf-8")))
    except OSError as exc:
        raise ModelFileError(f"cannot read ModelDescriptor sidecar {sidecar}: {exc.strerror or exc}") from None
    except (ValueError, TypeError, KeyError, RecursionError) as exc:  # RecursionError: deeply nested JSON
        raise ModelFileError(f"ModelDescriptor sidecar {sidecar} is invalid: {exc}") from None
    if desc.onnx_sha256 and desc.onnx_sha256 != sha:
        raise ModelFileError(
            f"{model_path} does not match its ModelDescriptor sidecar {sidecar.name}: sha256 {sha[:16]}... != "
            f"{desc.onnx_sha256[:16]}... (the .onnx file was replaced without its sidecar)"
        )
    desc.onnx_sha256 = sha
    return data, desc


class RawCNN:
    """The ONNX model's pooled output before whitening, via the runtime's GlobalDescriber (same code path as queries)."""

    def __init__(self, onnx_bytes: bytes, model: ModelDescriptor, *, threads: int = 1):
        from vforest.sdk.cnn import CnnError, GlobalDescriber

        try:
            self.describer = GlobalDescriber(onnx_bytes, model, None, threads=threads)
        except CnnError as exc:
            raise ModelFileError(str(exc)) from None
        self.model = model

    def __call__(self, bgr: np.ndarray) -> np.ndarray:
        out = self.describer.raw(cnn_input(bgr, self.model)).reshape(-1)
        if out.shape[0] != self.model.output_dim:
            raise ModelFileError(f"ONNX model output has {out.shape[0]} values, its descriptor says output_dim={self.model.output_dim}")
        return out


# --------------------------------------------------------------------------------------------
# per-image extraction


@dataclass
class Extracted:
    index: int
    descriptors: Optional[np.ndarray] = None  # (n, 128) float32 (SIFT) or (n, 32) uint8 packed bits (ORB)
    keypoints: Optional[np.ndarray] = None  # (n, 4) float32 x, y, size, angle in the pixels the features ran on (downscaled image)
    global_raw: Optional[np.ndarray] = None  # (output_dim,) float32
    issue: Optional[Issue] = None


class Extractor:
    def __init__(self, images_dir: Path, local_config: LocalFeatureConfig, onnx_bytes: bytes, model: ModelDescriptor, *,
                 threads: int = 1, sift: bool = True, cnn_input: str = CNN_INPUT):
        self.images_dir = Path(images_dir)
        self.sift = make_extractor(local_config) if sift else None
        self.cnn = RawCNN(onnx_bytes, model, threads=threads)
        self.max_side = int(local_config.max_side)
        self.cnn_input = cnn_input

    def __call__(self, index: int, source: str) -> Extracted:
        path = self.images_dir / source
        try:
            # as the runtime's Index.describe does for the bundle this builder writes (format >= 1.7: EXIF upright)
            img = prepare_image(path, self.max_side, self.cnn_input, exif_orientation=True)
        except ImageTooLargeError as exc:  # refused from its header, before decoding
            return Extracted(index, issue=Issue("too_large", source, str(exc).replace(str(path), "file")))
        except ImageError as exc:
            kind = "empty_file" if "empty" in str(exc) else ("missing_file" if "not found" in str(exc) else "unreadable")
            return Extracted(index, issue=Issue(kind, source, str(exc).replace(str(path), "file")))
        except (OSError, MemoryError) as exc:
            return Extracted(index, issue=Issue("unreadable", source, f"cannot read: {exc}"))
        try:
            raw = self.cnn(img.cnn_image)
        except Exception as exc:  # a decodable image the CNN cannot take
            return Extracted(index, issue=Issue("cnn_failed", source, f"CNN descriptor failed: {exc}"))
        if not np.isfinite(raw).all():
            return Extracted(index, issue=Issue("cnn_failed", source, "CNN descriptor contains NaN or inf"))
        if self.sift is None:
            return Extracted(index, descriptors=None, global_raw=raw)
        feats = self.sift.extract(img.feature_image)
        issue = None
        if feats.descriptors.shape[0] == 0:
            issue = Issue("no_keypoints", source, f"no {local_config_kind(self.sift)} keypoints: kept with an empty bag of words (findable by its global descriptor only)")
        kp = np.asarray(feats.keypoints, np.float32)  # in the feature image's pixels (what the geometric record stores)
        return Extracted(index, descriptors=feats.descriptors, keypoints=kp, global_raw=raw, issue=issue)


def local_config_kind(extractor) -> str:
    return "ORB" if extractor.config.kind == "orb" else "SIFT"


_WORKER: Optional[Extractor] = None


def _init_worker(images_dir, local_config, model_path, model, sift, cnn_input):
    global _WORKER
    import cv2

    cv2.setNumThreads(1)
    _WORKER = Extractor(Path(images_dir), local_config, Path(model_path).read_bytes(), model, threads=1, sift=sift,
                        cnn_input=cnn_input)


def _work(item):
    return _WORKER(*item)


def _orientation_key(image: Path) -> str:
    """"" for an image used as stored (almost all: the key of entries before format 1.7 stays valid), else
    "|exif<o>": a JPEG that format 1.7 turns upright by its EXIF orientation o, which older entries did not."""
    from vforest.sdk.image_header import ImageHeaderError, read_image_header

    from vforest.sdk.features import MAX_IMAGE_FILE_BYTES

    try:
        with open(image, "rb") as fh:
            head = fh.read(256 << 10)  # the header of almost every file; else the whole file, as the decode reads it
            try:
                o = read_image_header(head).orientation
            except ImageHeaderError:
                o = read_image_header(head + fh.read(MAX_IMAGE_FILE_BYTES)).orientation
    except (OSError, ImageHeaderError):
        return ""  # an unreadable file is extracted anew (and fails there) whatever its key
    return "" if o == 1 else f"|exif{o}"


class FeatureCache:
    """Extraction results kept on disk between builds (``vforest build --feature-cache DIR``).

    An entry is keyed by the image's path, size and modification time, the model's sha256, the
    local-feature config and the CNN input (SPEC.md §3.8), so a rebuild with another k or vocabulary
    re-extracts nothing and a changed image, model or feature setting is extracted anew.  Results with a
    problem are not kept.
    """

    def __init__(self, folder: str | os.PathLike, model: ModelDescriptor, local_config: LocalFeatureConfig, sift: bool,
                 cnn_input: str = CNN_INPUT):
        self.folder = Path(folder)
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise BuildError(f"cannot create the feature cache folder {self.folder}: {exc}") from None
        remove_stale_temporaries_in(self.folder)  # entries of builds that were killed mid-write
        lc = asdict(local_config)
        if not lc.get("view_scales"):
            lc.pop("view_scales", None)  # one view: the key entries had before format 1.4, so they stay valid
        key = [model.onnx_sha256, lc, bool(sift)] + ([] if cnn_input == "frame" else [cnn_input])  # "frame": the key before 1.6
        salt = json.dumps(key, sort_keys=True, default=str)
        self._salt = hashlib.sha256(salt.encode()).hexdigest()

    def _file(self, image: Path) -> Optional[Path]:
        try:
            st = image.stat()
        except OSError:
            return None
        key = f"{self._salt}|{image.resolve()}|{st.st_size}|{st.st_mtime_ns}{_orientation_key(image)}"
        return self.folder / (hashlib.sha256(key.encode()).hexdigest()[:32] + ".npz")

    def get(self, index: int, image: Path) -> Optional[Extracted]:
        f = self._file(image)
        if f is None or not f.is_file():
            return None
        try:
            with np.load(f, allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
        except (OSError, ValueError, EOFError):
            return None  # a damaged entry is extracted anew
        if "descriptors" in arrays and arrays["descriptors"].dtype != np.bool_ and "keypoints" not in arrays:
            return None  # written before keypoints were kept (geometric records need them): extracted anew
        return Extracted(index, **{k: (v if v.dtype != np.bool_ else None) for k, v in arrays.items()})

    def put(self, image: Path, result: Extracted) -> None:
        f = self._file(image)
        if f is None or result.issue is not None:
            return
        arrays = {k: (v if v is not None else np.zeros(0, np.bool_))
                  for k, v in vars(result).items() if k not in ("index", "issue")}
        with atomic_output(f, clean_stale=False) as fh:  # the folder is cleaned once, in __init__
            np.savez(fh, **arrays)


def extract_all(
    images_dir: Path,
    sources: list[str],
    local_config: LocalFeatureConfig,
    onnx_bytes: bytes,
    model_path: Path,
    model: ModelDescriptor,
    *,
    workers: int = 1,
    sift: bool = True,
    progress_bar=None,
    stop_on=None,
    cache_dir: str | os.PathLike | None = None,
    cnn_input: str = CNN_INPUT,
) -> list[Extracted]:
    """Extract every image (results in input order, whatever the worker count).

    ``stop_on(result) -> bool``: stop early (pending work is cancelled) and return what was done,
    ending with that result -- used by ``--strict``.  ``cache_dir``: a :class:`FeatureCache` folder.
    ``cnn_input``: what the CNN input is resized from (SPEC.md §3.8).
    """
    if cache_dir is None:
        return _extract(images_dir, sources, local_config, onnx_bytes, model_path, model, workers=workers, sift=sift,
                        progress_bar=progress_bar, stop_on=stop_on, cnn_input=cnn_input)
    cache = FeatureCache(cache_dir, model, local_config, sift, cnn_input)
    found = [cache.get(i, Path(images_dir) / s) for i, s in enumerate(sources)]
    todo = [i for i, r in enumerate(found) if r is None]
    if progress_bar is not None:
        progress_bar.update(len(sources) - len(todo))
    fresh = _extract(images_dir, [sources[i] for i in todo], local_config, onnx_bytes, model_path, model,
                     workers=workers, sift=sift, progress_bar=progress_bar, stop_on=stop_on, cnn_input=cnn_input)
    for r in fresh:
        r.index = todo[r.index]
        cache.put(Path(images_dir) / sources[r.index], r)
        found[r.index] = r
    if stop_on is not None and len(fresh) < len(todo):  # stopped early: what was done, up to the stop
        last = fresh[-1].index if fresh else -1
        return [r for r in found[: last + 1] if r is not None]
    return [r for r in found if r is not None]


def _extract(
    images_dir: Path,
    sources: list[str],
    local_config: LocalFeatureConfig,
    onnx_bytes: bytes,
    model_path: Path,
    model: ModelDescriptor,
    *,
    workers: int = 1,
    sift: bool = True,
    progress_bar=None,
    stop_on=None,
    cnn_input: str = CNN_INPUT,
) -> list[Extracted]:
    items = list(enumerate(sources))
    results: list[Extracted] = []
    if workers <= 1 or len(items) < 2:
        ex = Extractor(images_dir, local_config, onnx_bytes, model, threads=1, sift=sift, cnn_input=cnn_input)
        for it in items:
            r = ex(*it)
            results.append(r)
            if progress_bar is not None:
                progress_bar.update(1)
            if stop_on is not None and stop_on(r):
                break
        return results
    import multiprocessing as mp

    # "spawn" (not fork): the parent may already run onnxruntime / OpenMP / torch thread pools, and a
    # forked child inheriting their locks can hang.  Workers re-open the model from model_path.
    # (spawn rather than forkserver so the workers are our own children: their peak RSS is measurable)
    ctx = mp.get_context("spawn")
    pool = ProcessPoolExecutor(
        max_workers=workers, mp_context=ctx, initializer=_init_worker, initargs=(str(images_dir), local_config, str(model_path), model, sift, cnn_input)
    )
    from concurrent.futures.process import BrokenProcessPool

    try:
        for r in pool.map(_work, items, chunksize=4):
            results.append(r)
            if progress_bar is not None:
                progress_bar.update(1)
            if stop_on is not None and stop_on(r):
                break
    except BrokenProcessPool:
        raise BuildError(
            "a feature-extraction worker process died (out of memory?, or the calling script lacks an "
            "`if __name__ == '__main__':` guard); retry with --workers 1"
        ) from None
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
    results.sort(key=lambda r: r.index)
    return results
