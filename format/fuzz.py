"""Structure-aware fuzzing of bundles: mutate with every checksum recomputed, run open + query in children.

A case takes a valid seed bundle apart (:class:`~vforest.format.testing.BundleParts`), applies one
to three structure-aware mutations (metadata fields, section values, shapes, references, codecs,
size bombs, tree and inverted-file edits), reassembles it with valid CRCs, and runs it through
``Index.open`` + two queries (one with keypoints visiting every cluster, one without), then uses
every cluster and image record (so every first-use check runs) and, when accepted, runs
``inspect``'s full verify.  Cases run in batches inside child processes under
an address-space limit; the parent restarts a child after a hang (a timeout, retried once in a
child of its own before it counts), a crash or a case over the RSS threshold, so each is
attributed to one case.

Outcomes per case: ``accepted``, ``refused`` (a BundleError), ``refused_project`` (another
vforest ValueError, e.g. the SDK's ModelMismatchError), ``foreign`` (any other exception: a
traceback), ``inspect_refuses`` (accepted by open + query, refused by inspect), ``changed``
(a mutation that must not change answers did), ``hang``, ``crash``; ``peak_mb`` is the child's
peak RSS after the case.

Used by tests/test_fuzz_bundles.py (a few hundred cases) and benchmarks/fuzz_bundles.py (the long run).
"""

from __future__ import annotations

import json
import os
import select
import struct
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional, Sequence

import numpy as np

from . import layout as L
from .testing import BundleParts, zstd_rle_frame

# --------------------------------------------------------------------------- seeds
SEED_SPECS = {  # name -> make_queryable_content kwargs; k3 carries a format 1.2 Routing (k1, k4b2 none: 1.2 without one)
    # k2g: every cluster hosts guests with geometry (format 1.5 Cluster.guests); named to sort before k3, so the
    # cases of the regression tests below keep their seeds
    "k2g": dict(n_images=16, n_clusters=2, dim=8, seed=14, branching=3, depth=3, words_per_image=12, guests=3),
    "k3": dict(n_images=24, n_clusters=3, dim=16, seed=11, branching=4, depth=3, words_per_image=30, routing=True,
               hierarchy=True),
    # k1 extracts three scale-space views (format 1.4 view_scales)
    "k1": dict(n_images=10, n_clusters=1, dim=8, seed=12, branching=3, depth=2, words_per_image=12,
               view_scales=(1.0, 0.7071, 0.5)),
    "k4b2": dict(n_images=20, n_clusters=4, dim=8, seed=13, branching=2, depth=4, words_per_image=10),
    # k2o: ORB local features (binary trees of packed bits, a bit-width aggregate), routing, guests and the CNN input of
    # format 1.6 (GlobalDescriptorConfig.cnn_input): the default build
    "k2o": dict(n_images=20, n_clusters=2, dim=8, seed=15, branching=4, depth=3, words_per_image=20, routing=True, guests=3,
                local_kind="orb", cnn_input="feature_image"),
}


def make_seeds(workdir: Path, names: Optional[Sequence[str]] = None) -> dict[str, str]:
    """Write the seed bundles (queryable: real tiny ONNX model embedded); name -> path.  ``names``: only those of
    :data:`SEED_SPECS` (a case's seed and mutations depend on the set: a found case is replayed with the set it was
    found with)."""
    unknown = sorted(set(names or ()) - set(SEED_SPECS))
    if unknown:
        raise ValueError(f"unknown fuzz seeds {unknown}; known: {sorted(SEED_SPECS)}")
    from .testing import make_queryable_content
    from .writer import write_bundle

    workdir.mkdir(parents=True, exist_ok=True)
    out = {}
    for name, kw in SEED_SPECS.items():
        if names is not None and name not in names:
            continue
        p = workdir / f"seed_{name}.vfb"
        if not p.exists():
            kw = dict(kw)
            views = kw.pop("view_scales", ())
            cnn_input = kw.pop("cnn_input", "frame")
            content = make_queryable_content(**kw)
            content.local_config.view_scales = tuple(views)
            content.global_config.cnn_input = cnn_input
            write_bundle(p, content, zstd_level=3)
        out[name] = str(p)
    return out


# --------------------------------------------------------------------------- mutations
_INT_LIMITS = {"<H": (0, 0xFFFF), "<I": (0, 0xFFFFFFFF), "<Q": (0, (1 << 64) - 1), "<i": (-(1 << 31), (1 << 31) - 1),
               "<q": (-(1 << 63), (1 << 63) - 1), "<B": (0, 255)}
_SECTION_FIELDS_SUFFIX = "_section"


def _interesting_int(rng: np.random.Generator, v: int, lo: int, hi: int) -> int:
    cands = [0, 1, v - 1, v + 1, 2 * v, v // 2, hi, lo, v + int(rng.integers(-3, 4)), int(rng.integers(lo, min(hi, 1 << 40) + 1)),
             1 << int(rng.integers(1, 63)), v * 1000, -1]
    for _ in range(20):
        x = int(cands[int(rng.integers(len(cands)))])
        if lo <= x <= hi and x != v:
            return x
    return lo if v != lo else hi


def _interesting_float(rng: np.random.Generator, v: float) -> float:
    cands = [0.0, -0.0, float("nan"), float("inf"), -float("inf"), -v, v * 1e6, v * 1e-6, 1e-300, 1e300, v + 1.0, float(rng.standard_normal())]
    return float(cands[int(rng.integers(len(cands)))])


def mutate_field(rng: np.random.Generator, bp: BundleParts) -> str:
    fields = [f for f in bp.fields() if not f.kind.startswith("vec")]
    f = fields[int(rng.integers(len(fields)))]
    v = bp.get_field(f.path)
    if f.kind == "str":
        n = len(v)
        if n == 0:
            return f"field {f.path}: empty string left alone"
        choice = int(rng.integers(5))
        if choice == 0:
            new = bytes(rng.integers(0, 256, n, dtype=np.uint8))
        elif choice == 1:
            new = (b"\xff\xfe" + v)[:n]
        elif choice == 2:
            new = (b"\x1b[2J\x07" + v)[:n]
        elif choice == 3:
            b = bytearray(v)
            b[int(rng.integers(n))] = int(rng.integers(32, 127))
            new = bytes(b)
        else:
            new = bytes(reversed(v))
        bp.set_field(f.path, new)
        return f"field {f.path}: string {v[:24]!r} -> {new[:24]!r}"
    if f.kind == "<d":
        new = _interesting_float(rng, v)
        bp.set_field(f.path, new)
        return f"field {f.path}: {v!r} -> {new!r}"
    lo, hi = _INT_LIMITS[f.kind]
    if f.path.endswith(_SECTION_FIELDS_SUFFIX) and rng.random() < 0.6:  # a reference: point it elsewhere
        new = int(rng.integers(-2, len(bp.payloads) + 2))
    else:
        new = _interesting_int(rng, int(v), lo, hi)
    bp.set_field(f.path, new)
    return f"field {f.path}: {v} -> {new}"


def mutate_vector(rng: np.random.Generator, bp: BundleParts) -> str:
    paths = ["model/mean", "model/std"]
    if any(f.path == "local_config/view_scales" for f in bp.fields()):  # format 1.4 multi-view bundles
        paths.append("local_config/view_scales")
    path = paths[int(rng.integers(len(paths)))]
    v = bp.get_field(path)
    j = int(rng.integers(len(v)))
    new = list(v)
    new[j] = _interesting_float(rng, v[j])
    bp.set_field(path, new)
    return f"field {path}[{j}]: {v[j]!r} -> {new[j]!r}"


def _pick_section(rng: np.random.Generator, bp: BundleParts, nonempty: bool = True) -> int:
    idx = [i for i in range(len(bp.payloads)) if not nonempty or int(bp.entries[i]["uncompressed_length"]) > 0]
    return int(idx[int(rng.integers(len(idx)))])


def _interesting_values(rng: np.random.Generator, a: np.ndarray, k: int) -> np.ndarray:
    if a.dtype.kind == "f":
        pool = np.array([np.nan, np.inf, -np.inf, 0.0, -1.0, 1e30, 65504.0, 1e-8], dtype=np.float64)
        vals = pool[rng.integers(len(pool), size=k)]
        scale = rng.random() < 0.3
        if scale:
            flat = a.reshape(-1).astype(np.float64)
            vals = flat[rng.integers(flat.size, size=k)] * rng.choice([-1.0, 0.5, 2.0, 1.0001], size=k)
        with np.errstate(all="ignore"):
            return vals.astype(a.dtype)
    info = np.iinfo(a.dtype)
    flat = a.reshape(-1).astype(np.int64)
    pool = [0, -1, 1, int(info.max), int(info.min), int(flat.max()) + 1, int(flat.max()), int(flat.min()) - 1]
    vals = np.array([pool[int(rng.integers(len(pool)))] if rng.random() < 0.6 else int(flat[int(rng.integers(flat.size))]) + int(rng.integers(-2, 3))
                     for _ in range(k)], dtype=np.int64)
    return np.clip(vals, int(info.min), int(info.max)).astype(a.dtype)


def mutate_section_values(rng: np.random.Generator, bp: BundleParts) -> str:
    i = _pick_section(rng, bp)
    a = bp.array(i)
    if a.dtype == np.uint8 and bp.name(i) == "model.onnx":
        flat = a.reshape(-1)
        j = int(rng.integers(flat.size))
        flat[j] ^= 1 << int(rng.integers(8))
        bp.set_array(i, a)
        return f"section {bp.name(i)}: bit flip at {j}"
    flat = a.reshape(-1)
    k = int(min(flat.size, 1 + rng.integers(3)))
    where = rng.choice(flat.size, size=k, replace=False)
    flat[where] = _interesting_values(rng, a, k)
    bp.set_array(i, a)
    return f"section {bp.name(i)}: {k} values at {where.tolist()[:3]}"


def mutate_section_shape(rng: np.random.Generator, bp: BundleParts) -> str:
    i = _pick_section(rng, bp, nonempty=False)
    a = bp.array(i)
    choice = int(rng.integers(6))
    if choice == 0 and a.ndim >= 1 and a.shape[0] > 0:
        b = a[:-1]
    elif choice == 1 and a.ndim >= 1:
        b = np.concatenate([a, a[:1]]) if a.shape[0] else np.zeros((1,) + a.shape[1:], a.dtype)
    elif choice == 2 and a.ndim == 2:
        b = np.ascontiguousarray(a.T)
    elif choice == 3:
        b = a.reshape(-1)
    elif choice == 4 and a.ndim >= 1:
        b = np.concatenate([a, np.zeros(a.shape[:-1] + (1,), a.dtype)], axis=-1) if a.ndim == 2 else a.reshape(-1, 1)
    else:
        b = a[:0]
    bp.set_array(i, b)
    return f"section {bp.name(i)}: shape {a.shape} -> {b.shape}"


def mutate_codec(rng: np.random.Generator, bp: BundleParts) -> str:
    """Store every section with the other codec: a valid bundle that must answer exactly as before."""
    for i in range(len(bp.payloads)):
        a = bp.array(i)
        if a.size:
            bp.set_array(i, a, codec="raw" if int(bp.entries[i]["codec"]) == L.CODEC_ZSTD else "zstd")
    return "codec: every section re-stored with the other codec (must not change answers)"


def mutate_bomb(rng: np.random.Generator, bp: BundleParts) -> str:
    i = _pick_section(rng, bp, nonempty=False)
    e = bp.entries[i]
    dtype = L.DTYPE_CODES[int(e["dtype"])]
    item = np.dtype(dtype).itemsize
    shape = [int(x) for x in e["shape"][: int(e["ndim"])]] or [1]
    row = int(np.prod(shape[1:])) if len(shape) > 1 else 1
    target = int(rng.choice([64 << 20, 1 << 30, int(1.9 * (1 << 30)), 3 << 30, 1 << 40]))
    rows = max(1, target // (item * row))
    n = rows * row * item
    new_shape = tuple([rows] + shape[1:])
    kind = int(rng.integers(3))
    if kind == 0 and n > (4 << 30):
        kind = 1  # a valid frame of a terabyte is itself 32 MB: declare it with a broken one
    if kind == 0:  # a valid frame of zeros declaring n bytes
        stored, what = zstd_rle_frame(n), "valid RLE frame"
    elif kind == 1:  # a header that declares n bytes, then garbage
        stored, what = zstd_rle_frame(n, body=bytes(rng.integers(0, 256, max(64, n // L.ZSTD_MAX_RATIO + 16), dtype=np.uint8))), "broken frame"
    else:  # declares n, holds a tiny frame
        import zstandard

        stored, what = zstandard.ZstdCompressor(level=1).compress(b"\0" * 64), "small frame"
    bp.set_stored(i, stored, codec=L.CODEC_ZSTD, uncompressed_length=n, dtype=dtype, shape=new_shape)
    return f"bomb {bp.name(i)}: {what} declaring {n} bytes, shape {new_shape}"


def _cluster_count(bp: BundleParts) -> int:
    return int(bp.get_field("decomposition/k"))


def mutate_wide_tree(rng: np.random.Generator, bp: BundleParts) -> str:
    c = int(rng.integers(_cluster_count(bp)))
    ci = int(bp.get_field(f"clusters/{c}/tree/children_section"))
    ch = bp.array(ci)
    wide = int(rng.choice([ch.shape[1] + 1, 64, 65, 256, 4096, 1 << 16]))
    big = np.full((ch.shape[0], wide), -1, np.int32)
    big[:, : ch.shape[1]] = ch
    permuted = rng.random() < 0.5
    if permuted:
        big = big[:, rng.permutation(wide)]  # same children in other slots
    bp.set_array(ci, big, codec="zstd")
    bp.set_field(f"clusters/{c}/tree/branching", wide)
    # descent breaks ties by the lower slot (SPEC.md 3.3): moving children to other slots changes which child wins a
    # tie, and Hamming distances (binary trees) tie often; squared L2 between distinct float centres practically never
    binary = bp.array(int(bp.get_field(f"clusters/{c}/tree/centres_section"))).dtype == np.uint8
    neutral = wide <= 64 and not (permuted and binary)
    return (f"wide tree: cluster {c} branching {ch.shape[1]} -> {wide}" + (", slots permuted" if permuted else "")
            + (" (valid: must not change answers)" if neutral else ""))


def mutate_ranges(rng: np.random.Generator, bp: BundleParts) -> str:
    paths = [f.path for f in bp.fields() if f.path.endswith("/image_start") or f.path.endswith("/image_count")]
    path = paths[int(rng.integers(len(paths)))]
    v = int(bp.get_field(path))
    new = max(0, v + int(rng.choice([-2, -1, 1, 2])))
    bp.set_field(path, new)
    return f"range {path}: {v} -> {new}"


def mutate_tree(rng: np.random.Generator, bp: BundleParts) -> str:
    c = int(rng.integers(_cluster_count(bp)))
    ci = int(bp.get_field(f"clusters/{c}/tree/children_section"))
    wi = int(bp.get_field(f"clusters/{c}/tree/node_word_section"))
    ch, nw = bp.array(ci), bp.array(wi)
    choice = int(rng.integers(5))
    internal = np.flatnonzero(nw < 0)
    if choice == 0 and internal.size:  # child points back up or to a sibling
        r = int(rng.choice(internal))
        j = int(rng.choice(np.flatnonzero(ch[r] >= 0)))
        ch[r, j] = int(rng.integers(0, ch.shape[0]))
        what = f"children[{r},{j}] -> {ch[r, j]}"
    elif choice == 1 and internal.size:  # drop a child (orphan a subtree)
        r = int(rng.choice(internal))
        j = int(rng.choice(np.flatnonzero(ch[r] >= 0)))
        ch[r, j] = -1
        what = f"children[{r},{j}] -> -1"
    elif choice == 2:  # duplicate a word id
        leaves = np.flatnonzero(nw >= 0)
        if leaves.size >= 2:
            a, b = rng.choice(leaves, 2, replace=False)
            nw[b] = nw[a]
        what = "duplicate word id"
    elif choice == 3:  # swap two children within a row (valid: same tree, must not change answers... slot order is tie order)
        r = int(rng.choice(internal)) if internal.size else 0
        row = ch[r].copy()
        ch[r] = row[::-1]
        what = f"children of {r} reversed"
    else:  # make a leaf internal / an internal node a leaf
        j = int(rng.integers(nw.size))
        nw[j] = -1 if nw[j] >= 0 else int(nw.max()) + 1
        what = f"node_word[{j}] -> {nw[j]}"
    bp.set_array(ci, ch)
    bp.set_array(wi, nw)
    return f"tree cluster {c}: {what}"


def mutate_inverted(rng: np.random.Generator, bp: BundleParts) -> str:
    c = int(rng.integers(_cluster_count(bp)))
    p = f"clusters/{c}/"
    if any(f.path == p + "guests/inverted/offsets_section" for f in bp.fields()) and rng.random() < 0.5:
        p += "guests/"  # format 1.5: the cluster's guests' postings and norms (over guest-local indices)
    oi = int(bp.get_field(f"{p}inverted/offsets_section"))
    ii = int(bp.get_field(f"{p}inverted/images_section"))
    wi = int(bp.get_field(f"{p}inverted/weights_section"))
    off, img, w = bp.array(oi), bp.array(ii), bp.array(wi)
    choice = int(rng.integers(5))
    if choice == 0 and img.size > 1:
        j = int(rng.integers(img.size - 1))
        img[j + 1] = img[j]
        what = f"duplicate posting at {j + 1}"
    elif choice == 1 and off.size > 2:
        j = int(rng.integers(1, off.size - 1))
        off[j] = off[j] + int(rng.choice([-1, 1]))
        what = f"offsets[{j}] moved"
    elif choice == 2 and w.size:
        j = int(rng.integers(w.size))
        w[j] = w[j] * np.float32(rng.choice([1.01, 0.5, -1.0, 0.0]))
        what = f"weights[{j}] rescaled"
    elif choice == 3:
        ni = f"{p}norms_l{int(rng.integers(1, 3))}_section"
        k = int(bp.get_field(ni))
        a = bp.array(k)
        if a.size:
            a[int(rng.integers(a.size))] *= np.float32(rng.choice([0.0, 1.01, 2.0]))
        bp.set_array(k, a)
        what = f"{ni} edited"
    else:
        img = img[rng.permutation(img.size)] if img.size else img
        what = "postings shuffled"
    bp.set_array(oi, off)
    bp.set_array(ii, img)
    bp.set_array(wi, w)
    return f"inverted cluster {c}{' guests' if p.endswith('guests/') else ''}: {what}"


def mutate_bytes(rng: np.random.Generator, bp: BundleParts) -> str:
    """Flip stored bytes of one section, CRC recomputed (a zstd frame or raw values)."""
    i = _pick_section(rng, bp)
    b = bytearray(bp.payloads[i])
    for _ in range(int(rng.integers(1, 4))):
        j = int(rng.integers(len(b)))
        b[j] ^= 1 << int(rng.integers(8))
    bp.payloads[i] = bytes(b)
    return f"bytes {bp.name(i)}: bits flipped in the stored bytes"


MUTATORS: dict[str, Callable[[np.random.Generator, BundleParts], str]] = {
    "field": mutate_field,
    "vector": mutate_vector,
    "values": mutate_section_values,
    "shape": mutate_section_shape,
    "codec": mutate_codec,
    "bomb": mutate_bomb,
    "wide_tree": mutate_wide_tree,
    "ranges": mutate_ranges,
    "tree": mutate_tree,
    "inverted": mutate_inverted,
    "bytes": mutate_bytes,
}
_WEIGHTS = {"field": 6, "vector": 1, "values": 6, "shape": 3, "codec": 1, "bomb": 2, "wide_tree": 2, "ranges": 2, "tree": 3,
            "inverted": 3, "bytes": 2}
#: Mutations after which a valid bundle must still give the seed's answers.
NEUTRAL = ("codec: every section", "(valid: must not change answers)")


def make_case(seeds: dict[str, bytes], master_seed: int, case_id: int) -> tuple[str, str, bytes]:
    """(seed name, description, bundle bytes) of case ``case_id``; deterministic."""
    rng = np.random.default_rng([master_seed, case_id])
    names = sorted(seeds)
    name = names[int(rng.integers(len(names)))]
    bp = BundleParts(seeds[name])
    keys = list(MUTATORS)
    p = np.array([_WEIGHTS[k] for k in keys], dtype=np.float64)
    n_mut = int(rng.choice([1, 1, 1, 2, 3]))
    done = []
    for _ in range(n_mut):
        k = keys[int(rng.choice(len(keys), p=p / p.sum()))]
        try:
            done.append(f"[{k}] " + MUTATORS[k](rng, bp))
        except Exception as exc:  # noqa: BLE001 - this mutation does not apply to what earlier ones left
            done.append(f"[{k}] skipped ({type(exc).__name__})")
    return name, "; ".join(done), bp.to_bytes()


# --------------------------------------------------------------------------- the child
def _child_main(args: dict) -> None:  # pragma: no cover - runs in a subprocess
    import resource
    import traceback
    import warnings

    limit = int(args["limit_bytes"])
    resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
    warnings.simplefilter("ignore")
    from vforest.format import BundleError, open_bundle
    from vforest.format.inspect import describe
    from vforest.format.testing import query_image
    from vforest.sdk import Index

    seeds = {n: Path(p).read_bytes() for n, p in args["seeds"].items()}
    textured, flat = query_image(7, side=64), np.full((48, 48, 3), 128, np.uint8)
    workdir = Path(args["workdir"])

    def answers(path: str):
        with Index.open(path, threads=1) as idx:
            a = idx.query(textured, visit=idx.n_clusters)
            b = idx.query(flat, visit=idx.n_clusters)
            # then every part a query could use (a query without keypoints decodes no cluster), so that
            # "accepted" means every first-use check passed, as inspect's verify requires
            for c in range(idx.n_clusters):
                idx.bundle.cluster(c)
                for g in (idx.bundle.cluster_geometry(c), idx.bundle.guest_geometry(c)):
                    if g is not None:
                        g.materialize()  # what verifying a candidate of this cluster (or a guest of it) decodes
            idx.images  # noqa: B018
            idx.bundle.verification, idx.bundle.hierarchy, idx.bundle.routing  # noqa: B018
            return [h.image_index for h in a.hits], [h.image_index for h in b.hits]

    reference = {}
    for n, p in args["seeds"].items():
        reference[n] = answers(p)

    def reset_peak() -> bool:
        """Reset the kernel's peak-RSS mark (Linux clear_refs 5), so each case's peak is its own."""
        try:
            with open("/proc/self/clear_refs", "w") as f:
                f.write("5")
            return True
        except OSError:
            return False

    def peak_mb() -> float:
        try:
            with open("/proc/self/status") as f:
                for line in f:
                    if line.startswith("VmHWM:"):
                        return int(line.split()[1]) / 1024.0
        except OSError:
            pass
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0

    def emit(**kw) -> None:
        sys.stdout.write(json.dumps(kw) + "\n")
        sys.stdout.flush()

    emit(ready=True, peak_mb=peak_mb())
    for cid in args["cases"]:
        emit(start=cid)
        t0 = time.perf_counter()
        name, desc, data = make_case(seeds, int(args["master_seed"]), cid)
        path = str(workdir / f"case_{os.getpid()}.vfb")
        with open(path, "wb") as f:
            f.write(data)
        del data
        resettable = reset_peak()  # the peak measured below is the case's, not its generation's
        rec = {"case": cid, "seed": name, "mutation": desc}
        try:
            got = answers(path)
            rec["outcome"] = "accepted"
            if all(any(tag in part for tag in NEUTRAL) for part in desc.split("; ")) and got != reference[name]:
                rec["outcome"], rec["message"] = "changed", f"answers {got} != seed's {reference[name]}"
        except BundleError as exc:
            rec["outcome"], rec["type"], rec["message"] = "refused", type(exc).__name__, str(exc)[-300:]
        except ValueError as exc:
            mod = type(exc).__module__
            rec["outcome"] = "refused_project" if mod.startswith("vforest.") else "foreign"
            rec["type"], rec["message"] = f"{mod}.{type(exc).__name__}", str(exc)[-300:]
            if rec["outcome"] == "foreign":
                rec["traceback"] = traceback.format_exc()[-1500:]
        except BaseException as exc:  # noqa: BLE001 - the point is to catch what should never escape
            rec["outcome"], rec["type"], rec["message"] = "foreign", f"{type(exc).__module__}.{type(exc).__name__}", str(exc)[-300:]
            rec["traceback"] = traceback.format_exc()[-1500:]
        if rec["outcome"] in ("accepted", "changed"):
            try:
                with open_bundle(path) as b:
                    describe(b)
            except BundleError as exc:
                rec["outcome"], rec["message"] = "inspect_refuses", str(exc)[-300:]
            except BaseException as exc:  # noqa: BLE001
                rec["outcome"], rec["type"], rec["message"] = "foreign", f"inspect: {type(exc).__name__}", str(exc)[-300:]
                rec["traceback"] = traceback.format_exc()[-1500:]
        rec["ms"] = round((time.perf_counter() - t0) * 1000.0, 2)
        rec["peak_mb"] = round(peak_mb(), 1)
        emit(**rec)
        if rec["peak_mb"] > float(args["rss_limit_mb"]) and not resettable:
            return  # the peak cannot be reset here: the parent restarts a fresh child for the next case


# --------------------------------------------------------------------------- the parent
@dataclass
class FuzzReport:
    cases: int = 0
    counts: dict = field(default_factory=dict)
    over_rss: list = field(default_factory=list)
    findings: list = field(default_factory=list)  # every case that is not accepted / refused
    max_peak_mb: float = 0.0
    max_case_ms: float = 0.0
    mutations: dict = field(default_factory=dict)  # mutator -> outcome -> count
    baseline_peak_mb: float = 0.0
    refused_project_types: dict = field(default_factory=dict)
    seeds: dict = field(default_factory=dict)  # seed -> outcome -> count

    def add(self, rec: dict, rss_limit_mb: float) -> None:
        self.cases += 1
        o = rec["outcome"]
        self.counts[o] = self.counts.get(o, 0) + 1
        per_seed = self.seeds.setdefault(rec.get("seed", "?"), {})
        per_seed[o] = per_seed.get(o, 0) + 1
        pk = float(rec.get("peak_mb", 0.0))
        self.max_peak_mb = max(self.max_peak_mb, pk)
        self.max_case_ms = max(self.max_case_ms, float(rec.get("ms", 0.0)))
        if pk > rss_limit_mb:
            self.over_rss.append(rec)
        if o not in ("accepted", "refused", "refused_project"):
            self.findings.append(rec)
        if o == "refused_project":
            t = rec.get("type", "?")
            self.refused_project_types[t] = self.refused_project_types.get(t, 0) + 1
        for part in rec.get("mutation", "").split("; "):
            k = part[1:].split("]", 1)[0] if part.startswith("[") else "?"
            self.mutations.setdefault(k, {})
            self.mutations[k][o] = self.mutations[k].get(o, 0) + 1

    def bad(self) -> int:
        return len(self.findings) + len(self.over_rss)


def run_fuzz(
    n_cases: int,
    *,
    workdir: Optional[Path] = None,
    master_seed: int = 0,
    first_case: int = 0,
    batch: int = 200,
    timeout_s: float = 30.0,
    limit_bytes: int = 4 << 30,
    rss_limit_mb: float = 512.0,
    workers: int = 1,
    on_record: Optional[Callable[[dict], None]] = None,
    nice: int = 0,
    seed_names: Optional[Sequence[str]] = None,
) -> FuzzReport:
    """Run cases ``first_case .. first_case + n_cases - 1`` in child processes (``workers`` at once), over the seeds
    ``seed_names`` (default: every one of :data:`SEED_SPECS`)."""
    tmp = tempfile.TemporaryDirectory(prefix="vforest_fuzz_") if workdir is None else None
    wd = Path(tmp.name) if tmp is not None else Path(workdir)
    try:
        seeds = make_seeds(wd / "seeds", seed_names)
        report = FuzzReport()
        todo = list(range(first_case, first_case + n_cases))
        chunks = [todo[i : i + batch] for i in range(0, len(todo), batch)]
        running: list[tuple[subprocess.Popen, list[int], dict]] = []
        timed_out_once: set[int] = set()  # a timeout is retried once, alone: a starved child is not a hang

        def spawn(cases: list[int]) -> tuple[subprocess.Popen, list[int], dict]:
            args = {"cases": cases, "seeds": seeds, "master_seed": master_seed, "workdir": str(wd), "limit_bytes": limit_bytes,
                    "rss_limit_mb": rss_limit_mb}
            code = "import json, sys; from vforest.format.fuzz import _child_main; _child_main(json.loads(sys.argv[1]))"
            pre = (lambda: os.nice(nice)) if nice else None
            proc = subprocess.Popen([sys.executable, "-c", code, json.dumps(args)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                    text=True, preexec_fn=pre)
            return proc, cases, {"started": None, "deadline": time.monotonic() + timeout_s + 120.0, "ready": False, "done": set()}

        def finish(proc, cases, st, why: Optional[str]) -> None:
            if proc.poll() is None:
                proc.kill()
            proc.wait()
            err = proc.stderr.read()[-1500:] if proc.stderr else ""
            cur = st["started"]
            if why == "hang" and cur is not None and cur not in st["done"] and cur not in timed_out_once:
                timed_out_once.add(cur)
                st["done"].add(cur)  # not recorded yet: rerun below in a child of its own
                rest = [c for c in cases if c not in st["done"]]
                if rest:
                    chunks.insert(0, rest)
                chunks.insert(0, [cur])
                return
            if why is not None and cur is not None and cur not in st["done"]:
                rec = {"case": cur, "outcome": why, "message": f"rc {proc.returncode}; stderr: {err}"}
                try:
                    name, desc, _ = make_case({n: Path(p).read_bytes() for n, p in seeds.items()}, master_seed, cur)
                    rec.update(seed=name, mutation=desc)
                except Exception:  # noqa: BLE001
                    pass
                report.add(rec, rss_limit_mb)
                st["done"].add(cur)
                if on_record:
                    on_record(rec)
            rest = [c for c in cases if c not in st["done"]]
            if rest:
                chunks.insert(0, rest)

        while chunks or running:
            while chunks and len(running) < workers:
                running.append(spawn(chunks.pop(0)))
            fds = {p.stdout.fileno(): (p, c, st) for p, c, st in running}
            ready, _, _ = select.select(list(fds), [], [], 1.0)
            for fd in ready:
                proc, cases, st = fds[fd]
                line = proc.stdout.readline()
                if not line:  # EOF: the child ended
                    running.remove((proc, cases, st))
                    proc.wait()
                    if not st["ready"]:
                        raise RuntimeError(f"fuzz child failed before its first case (rc {proc.returncode}): {proc.stderr.read()[-2000:]}")
                    finish(proc, cases, st, "crash")  # "crash" only if a case had started and not finished
                    continue
                try:
                    msg = json.loads(line)
                except json.JSONDecodeError:
                    continue
                if msg.get("ready"):
                    st["ready"] = True
                    report.baseline_peak_mb = max(report.baseline_peak_mb, float(msg.get("peak_mb", 0)))
                    st["deadline"] = time.monotonic() + timeout_s
                elif "start" in msg:
                    st["started"] = int(msg["start"])
                    st["deadline"] = time.monotonic() + timeout_s
                elif "case" in msg:
                    st["done"].add(int(msg["case"]))
                    report.add(msg, rss_limit_mb)
                    if on_record:
                        on_record(msg)
            now = time.monotonic()
            for proc, cases, st in list(running):
                if now > st["deadline"]:
                    running.remove((proc, cases, st))
                    if not st["ready"]:
                        proc.kill()
                        raise RuntimeError("fuzz child did not start within its deadline")
                    finish(proc, cases, st, "hang")
        return report
    finally:
        if tmp is not None:
            tmp.cleanup()
