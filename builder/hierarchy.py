"""Hierarchical places: level parsing from the metadata CSV, walks, transit marking, and the
build-time calibration of the per-level probabilities.

A place label may have levels, coarse to fine (``--levels site,deck,area``).  Each row gives them

* as columns named like the levels (``site,deck,area`` columns; ``place`` may then be omitted and
  becomes the path ``site/deck/area``), or
* as a path in the ``place`` column (``A/4/pump room``), split on ``/`` into exactly that many parts.

Transit places (stairs, lifts: where a walk may change the coarser levels) come from an optional
``transit`` column (``1``/``yes``/``true`` or ``0``/``no``/``false``); without it, a row is transit
when its finest level matches ``transit_pattern`` (case-insensitive regex; default stairs, lifts,
elevators, escalators, ladders).  Walks (capture videos) come from an optional ``clip`` column, else
from a file stem ``<clip>_frame_<N>``; a walk's frames are ordered by their file name.
"""

from __future__ import annotations

import re
from pathlib import PurePosixPath
from typing import Mapping, Optional, Sequence

import numpy as np

from vforest.format.model import FLAG_TRANSIT, MAX_LEVELS, Hierarchy

from .errors import MetadataError

DEFAULT_TRANSIT_PATTERN = r"stair|lift|elevator|escalator|ladder"
_FRAME_RE = re.compile(r"^(.*)_frame_\d+$")
_TRUE = ("1", "yes", "true", "y")
_FALSE = ("0", "no", "false", "n", "")


def parse_level_names(text: str | Sequence[str] | None) -> tuple[str, ...]:
    """``"site,deck,area"`` or ``"site/deck/area"`` (or a sequence) -> level names, coarse to fine."""
    if text is None:
        return ()
    parts = re.split(r"[,/]", text) if isinstance(text, str) else list(text)
    names = tuple(str(p).strip() for p in parts if str(p).strip())
    if not names:
        return ()
    if len(names) > MAX_LEVELS:
        raise MetadataError(f"at most {MAX_LEVELS} place levels, got {len(names)}")
    if len({n.lower() for n in names}) != len(names):
        raise MetadataError(f"place level names must be distinct, got {list(names)}")
    reserved = {"image", "place", "split", "x", "y", "z", "heading", "clip", "transit"}
    bad = [n for n in names if n.lower() in reserved]
    if bad:
        raise MetadataError(f"place level name(s) {bad} clash with metadata CSV columns; pick other names")
    return names


def levels_of_row(level_names: Sequence[str], cells: Mapping[str, str], place: str, where: str) -> tuple[str, ...]:
    """The level values of one CSV row: from the level columns when all are present, else from the place path.

    ``cells`` maps lower-cased column names to stripped cell text.
    """
    keys = [n.lower() for n in level_names]
    if all(k in cells for k in keys):
        vals = tuple(cells[k] for k in keys)
        empty = [n for n, v in zip(level_names, vals) if not v]
        if empty:
            raise MetadataError(f"{where}: empty place level cell(s) {', '.join(empty)}")
        bad = [n for n, v in zip(level_names, vals) if "/" in v]
        if bad:
            raise MetadataError(f"{where}: place level value(s) of {', '.join(bad)} contain '/', the path separator")
        return vals
    parts = tuple(p.strip() for p in place.split("/"))
    if len(parts) != len(level_names) or not all(parts):
        raise MetadataError(
            f"{where}: place {place!r} is not a path of {len(level_names)} non-empty levels "
            f"({'/'.join(level_names)}) and the CSV has no columns {', '.join(level_names)}")
    return parts


def transit_of_row(cells: Mapping[str, str], levels: Sequence[str], pattern: Optional[re.Pattern], where: str) -> bool:
    if "transit" in cells:
        t = cells["transit"].lower()
        if t in _TRUE:
            return True
        if t in _FALSE:
            return False
        raise MetadataError(f"{where}: transit must be 1/yes/true or 0/no/false, got {cells['transit']!r}")
    return bool(pattern is not None and levels and pattern.search(levels[-1]))


def walk_of(source: str, clip: Optional[str]) -> Optional[str]:
    """The walk (video) an image belongs to: the ``clip`` cell, else the stem before ``_frame_<N>``."""
    if clip:
        return clip
    m = _FRAME_RE.match(PurePosixPath(source).stem)
    return m.group(1) if m else None


def walk_mates(walks: Sequence[Optional[str]]) -> list[Optional[np.ndarray]]:
    """Per image, the indices (int64) of every image of its walk, itself included; None where the walk is unknown."""
    members: dict[str, list[int]] = {}
    for i, w in enumerate(walks):
        if w:
            members.setdefault(w, []).append(i)
    groups = {w: np.asarray(m, np.int64) for w, m in members.items()}
    return [groups[w] if w else None for w in walks]


def with_walk_mates(frames: Sequence[int], mates: Sequence[Optional[np.ndarray]]) -> list[int]:
    """The ``frames`` whose walk (``mates``, from :func:`walk_mates`) has other images: those a "new walk" self-test
    can search with their whole walk left out."""
    return [int(i) for i in frames if mates[int(i)] is not None and len(mates[int(i)]) > 1]


def compile_transit_pattern(text: Optional[str]) -> Optional[re.Pattern]:
    if text is None or text == "":
        return None
    try:
        return re.compile(text, re.IGNORECASE)
    except re.error as exc:
        raise MetadataError(f"bad transit pattern {text!r}: {exc}") from None


def make_hierarchy(level_names: Sequence[str], image_levels: Sequence[Sequence[str]], transit: Sequence[bool],
                   walks: Sequence[Optional[str]], sources: Sequence[str]) -> Hierarchy:
    """The bundle's :class:`Hierarchy` for images in bundle order (reliability 1.0 until calibrated)."""
    n, nl = len(image_levels), len(level_names)
    values = tuple(tuple(sorted({lv[j] for lv in image_levels})) for j in range(nl))
    pos = [{v: i for i, v in enumerate(vals)} for vals in values]
    iv = np.zeros((n, nl), np.uint32)
    for i, lv in enumerate(image_levels):
        if len(lv) != nl:
            raise MetadataError(f"image {sources[i]!r}: {len(lv)} place levels, expected {nl}")
        iv[i] = [pos[j][lv[j]] for j in range(nl)]
    flags = np.array([FLAG_TRANSIT if t else 0 for t in transit], np.uint8).reshape(n)
    names = tuple(sorted({w for w in walks if w}))
    wid = {w: i for i, w in enumerate(names)}
    image_walk = np.zeros((n, 2), np.int32)
    image_walk[:, 0] = [wid[w] if w else -1 for w in walks]
    for w in range(len(names)):  # step = rank of the frame's file name within its walk
        members = np.flatnonzero(image_walk[:, 0] == w)
        order = sorted(members.tolist(), key=lambda i: sources[i])
        image_walk[order, 1] = np.arange(len(order), dtype=np.int32)
    return Hierarchy(tuple(level_names), values, iv, flags, names, image_walk, (1.0,) * nl)


# ------------------------------------------------------------------------------ calibration
def fit_reliability(votes: Sequence[np.ndarray], truth: Sequence[int], share: np.ndarray) -> float:
    """Reliability r in [0, 1] maximising the held-out log-likelihood of ``r * vote + (1 - r) * share``.

    ``votes[q]`` is query q's vote distribution over the level's values, ``truth[q]`` the true value.
    One parameter, so it cannot overfit a few hundred queries; a grid of 101 values is exact enough.
    """
    if not votes:
        return 1.0
    v = np.array([vq[t] for vq, t in zip(votes, truth)], np.float64)
    s = np.array([share[t] for t in truth], np.float64)
    grid = np.linspace(0.0, 1.0, 101)
    ll = np.log(np.maximum(grid[:, None] * v[None, :] + (1 - grid[:, None]) * s[None, :], 1e-12)).mean(axis=1)
    return float(grid[int(np.argmax(ll))])


#: consecutive frames per held-out walk segment: long enough for the walk model to settle or not
CALIBRATION_SEGMENT = 12
#: candidate walk evidence exponents (1 = every frame counts as independent evidence)
EXPONENT_GRID = (1.0, 0.7, 0.5, 0.35, 0.25, 0.18, 0.12, 0.08, 0.05)


def calibration_segments(hier: Hierarchy, max_queries: int, seed: int = 0,
                         segment: int = CALIBRATION_SEGMENT) -> list[list[int]]:
    """Bundle image indices to hold out for calibration, as runs of consecutive frames: walks in a seeded
    random order, from each a run of at most ``segment`` frames (seeded start) in walk order; images
    without a walk come as single frames.  At most ``max_queries`` frames in all."""
    n = hier.image_values.shape[0]
    if n < 2 or max_queries < 1:
        return []
    rng = np.random.default_rng([int(seed), 15])
    walk = hier.image_walk[:, 0] if hier.image_walk is not None else np.full(n, -1)
    units = []
    for w in np.unique(walk[walk >= 0]):
        members = np.flatnonzero(walk == w)
        units.append(members[np.argsort(hier.image_walk[members, 1], kind="stable")])
    units += [np.array([i]) for i in np.flatnonzero(walk < 0)]
    out, total = [], 0
    for u in rng.permutation(len(units)):
        run = units[int(u)]
        if len(run) > segment:
            s = int(rng.integers(0, len(run) - segment + 1))
            run = run[s:s + segment]
        run = run[:max_queries - total]
        out.append([int(i) for i in run])
        total += len(run)
        if total >= max_queries:
            break
    return out


def fit_walk_evidence_exponent(ph, segments: Sequence[tuple[Optional[str], Sequence[Mapping[str, float]], Sequence[str]]]
                               ) -> tuple[float, dict[float, float]]:
    """The exponent of :data:`EXPONENT_GRID` maximising the mean log filtered probability of the true place.

    ``segments``: (walk name or None, each frame's ``QueryResult.votes``, each frame's true place), frames in
    walk order, each queried with its own walk excluded.  The walk model of a segment learns nothing from its
    own walk, as in use.  Log-likelihood is a proper score, so the fitted filter's probabilities stay honest:
    frames that repeat one wrong answer push the exponent down.  Ties go to the larger exponent.
    """
    from vforest.sdk.smoothing import PlaceFilter

    runs = [(w, v, t) for w, v, t in segments if len(v) >= 2]
    if not runs:
        return 1.0, {}
    filters = [PlaceFilter.from_hierarchy(ph, exclude_walks=[w] if w else (), evidence_exponent=1.0) for w, _, _ in runs]
    truth = [[f.places.index(t) for t in truths] for f, (_, _, truths) in zip(filters, runs)]
    scores = {}
    for a in EXPONENT_GRID:
        total, count = 0.0, 0
        for f, (_, votes, _), where in zip(filters, runs, truth):
            f.reset()
            f.evidence_exponent = a
            for v, t in zip(votes, where):
                f.update_levels(v)
                total += float(np.log(max(f.belief[t], 1e-12)))
                count += 1
        scores[a] = total / count
    best = max(EXPONENT_GRID, key=lambda a: (round(scores[a], 9), a))
    return float(best), scores


def held_out_exclusion(hier: Hierarchy, i: int) -> np.ndarray:
    """Images a held-out gallery frame must not see: its whole walk (near-duplicates), or itself."""
    w = int(hier.image_walk[i, 0]) if hier.image_walk is not None else -1
    if w < 0:
        return np.array([i], np.int64)
    return np.flatnonzero(hier.image_walk[:, 0] == w).astype(np.int64)


def calibrate_bundle(bundle_path, image_paths: Sequence[str], *, max_queries: int = 240, seed: int = 0,
                     model_path=None, progress=None) -> tuple[tuple[float, ...], dict]:
    """Fit each level's reliability, then the walk model's evidence exponent, by querying held-out gallery
    walk segments through the SDK (``Index.query``, the frame's own walk excluded), and rewrite the bundle
    with them.  Returns (reliabilities, report)."""
    import dataclasses

    from vforest.format import open_bundle, write_bundle
    from vforest.sdk import Index
    from vforest.sdk.hierarchy import PlaceHierarchy

    with Index.open(bundle_path, model_path=model_path) as index:
        hier = index.bundle.hierarchy
        if hier is None:
            raise MetadataError(f"{bundle_path}: the bundle has no place hierarchy to calibrate")
        ph = PlaceHierarchy.from_bundle(index.bundle)
        places = [r.place for r in index.images]
        segments = calibration_segments(hier, max_queries, seed)
        sample = [i for run in segments for i in run]
        votes: list[list[np.ndarray]] = [[] for _ in range(hier.n_levels)]
        truth: list[list[int]] = [[] for _ in range(hier.n_levels)]
        runs = []
        for run in segments:
            w = int(hier.image_walk[run[0], 0]) if hier.image_walk is not None else -1
            run_votes = []
            for i in run:
                res = index.query(image_paths[i], exclude=held_out_exclusion(hier, i).tolist())
                run_votes.append(dict(res.votes))
                raw = ph.level_votes(res.votes)
                for lv in range(hier.n_levels):
                    votes[lv].append(raw[lv])
                    truth[lv].append(int(hier.image_values[i, lv]))
                if progress is not None:
                    progress(len(truth[0]), len(sample))
            runs.append((hier.walk_names[w] if w >= 0 else None, run_votes, [places[i] for i in run]))
    rel = tuple(fit_reliability(votes[lv], truth[lv], ph.shares[lv]) for lv in range(hier.n_levels))
    ph.reliability = np.asarray(rel, np.float64)  # this builder-local copy: the exponent is fitted on calibrated votes
    alpha, alpha_scores = fit_walk_evidence_exponent(ph, runs)
    acc = [float(np.mean([np.argmax(v) == t for v, t in zip(votes[lv], truth[lv])])) if sample else None
           for lv in range(hier.n_levels)]
    with open_bundle(bundle_path) as b:
        content = b.to_content()
    content.hierarchy = dataclasses.replace(content.hierarchy, reliability=rel, walk_evidence_exponent=alpha)
    write_bundle(bundle_path, content)
    report = {"queries": len(sample), "reliability": dict(zip(hier.level_names, rel)),
              "held_out_top1": dict(zip(hier.level_names, acc)),
              "walk_segments": sum(len(r[1]) >= 2 for r in runs), "walk_evidence_exponent": alpha,
              "walk_log_likelihood": {str(a): round(s, 4) for a, s in alpha_scores.items()}}
    return rel, report
