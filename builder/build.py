"""`vforest build`: images (+ metadata CSV) + ONNX model -> one self-contained vocabulary-forest bundle.

Pipeline (each stage timed; progress bars on stderr when it is a TTY):

1. **inputs**    -- scan IMAGES (recursive, sorted), read the metadata CSV
   (``image,place[,x,y,z][,heading]``, header required; see :mod:`vforest.builder.extract`).
2. **extract**   -- per image: decode, CNN raw descriptor (onnxruntime, the SDK's GlobalDescriber),
   local features of the configured kind, RootSIFT or ORB (:func:`vforest.sdk.features.make_extractor`);
   ``workers > 1`` uses a process pool.
3. **global**    -- final global descriptors (:mod:`vforest.builder.globaldesc`): ``paper`` = raw
   (pool5 flattened), L1; ``compact`` = GeM + PCA-whitening learned here + L2 normalisation.
   Rounded to float16 as stored in the bundle; everything downstream uses the rounded values.
4. **decompose** -- k-means / k-means++ / mini-batch k-means, k fixed or ``auto``
   (:mod:`vforest.builder.decompose`).  ``k=1`` is the flat bag-of-words baseline.
5. **vocabulary** -- per cluster: hierarchical k-means tree on that cluster's descriptors
   (:func:`vforest.builder.vocabulary.train_vocabulary_tree`; for ORB a binary k-majority tree,
   :func:`vforest.builder.binary_vocabulary.train_binary_tree`) and its tf-idf inverted file
   (:func:`~vforest.builder.vocabulary.build_cluster_index`).  Images are numbered in cluster
   order, so cluster c owns a contiguous image range.
6. **write**     -- :func:`vforest.format.write_bundle` (atomic: an interrupted build never leaves a
   partial file at the output path).

Bad input (unreadable / truncated / non-image / zero-size file, CSV row whose file is missing, bad CSV
row, duplicate id) is skipped and listed in the report; ``strict=True`` stops with :class:`BuildError`
instead.  Images without SIFT keypoints are kept (empty bag of words, still findable by the global
descriptor) and listed as warnings.

Determinism: for the same inputs and config the bundle is byte-identical.  ``created_unix`` is
``SOURCE_DATE_EPOCH`` when set, else the newest mtime among the inputs (images, CSV, model);
the bundle's ``build_report_json`` holds no timings, paths outside the image folder or wall-clock values
(timings live in the returned :class:`BuildReport` and in ``--report``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional, Union

import numpy as np

from vforest.format.model import (
    BundleContent,
    ClusterIndex,
    ImageRecord,
    ROUTERS,
    InvertedFile,
    LocalFeatureConfig,
    VocabularyTree,
)

from .decompose import ALGORITHMS, run_decomposition
from .errors import BuildError
from .extract import (CNN_INPUT, CNN_INPUTS, DEFAULT_FEATURES, MAX_SIDE_RANGE, FEATURE_KINDS, SKIP_KINDS, Issue, collect_inputs, extract_all,
                      load_model, local_feature_config)
from .globaldesc import apply_global_config, learn_global_config
from .routing_fit import AUTO_REACH
from .hierarchy import DEFAULT_TRANSIT_PATTERN, calibrate_bundle, make_hierarchy, parse_level_names
from .report import StageTimes, env_source_date_epoch, human_bytes, make_bar, progress_enabled

PRESETS = ("compact", "paper")


def _producer() -> str:
    try:
        from importlib.metadata import version

        return f"vforest-builder {version('vforest')}"
    except Exception:
        return "vforest-builder"


@dataclass
class BuildConfig:
    """All the knobs of a build. ``BuildConfig.preset("compact" | "paper", **overrides)``."""

    global_preset: str = "compact"  # global descriptor: "compact" (GeM + whitening, L2) | "paper" (raw pool5, L1)
    clusters: Union[int, str] = "auto"  # k, or "auto" (measured reach and images searched; elbow for the centroid router)
    algorithm: str = "kmeans++"  # "kmeans" (random init) | "kmeans++" | "minibatch"
    branching: int = 10  # vocabulary tree branching factor
    # vocabulary tree depth (<= branching**depth words per tree), or "auto": 4, or 5 for ORB when held-out gallery
    # frames measure it better (builder/fit_depth.py)
    depth: Union[int, str] = "auto"
    # local features; None = the kind's default (vforest.builder.extract.FEATURE_DEFAULTS)
    features: str = DEFAULT_FEATURES  # "orb" (binary vocabulary tree) | "rootsift" (SIFT, float vocabulary tree)
    max_features: Optional[int] = None  # keypoints per image
    max_side: Optional[int] = None  # images downscaled so the longer side is <= this before local features
    rootsift: Optional[bool] = None  # SIFT only: False = plain SIFT descriptors
    orb_scale_factor: Optional[float] = None  # ORB only
    orb_n_levels: Optional[int] = None
    orb_fast_threshold: Optional[int] = None
    view_scales: tuple = ()  # rootsift only: scale-space views, e.g. (1.0, 0.7071, 0.5); () = one view
    cnn_input: str = CNN_INPUT  # what the CNN input is resized from: "feature_image" | "frame" (SPEC.md §3.8)
    whiten: bool = True  # compact only: PCA-whitening learned from the database
    whiten_dim: Optional[int] = None  # compact only: kept dimensions (None: max(32, n_images // 8), see globaldesc)
    whiten_shrink: float = 0.1
    max_train_descriptors: int = 200_000  # per tree, a seeded subset beyond this
    k_min: int = 2  # auto-k range
    k_max: int = 50
    k_step: int = 1
    min_cluster_images: int = 20  # auto-k: at least this many images per cluster on average
    balance_floor: float = 0.25  # auto-k: minimum balance n / (k * largest)
    workers: int = 1  # processes for SIFT + CNN extraction
    seed: int = 0
    strict: bool = False  # stop on the first bad input instead of skipping it
    embed_model: bool = True  # embed the ONNX bytes in the bundle
    zstd_level: int = 19
    verify_top_n: int = 10  # candidates verified per query (stored in the bundle; the SDK's default)
    verify_threshold_px: float = 4.0  # USAC inlier threshold, pixels of the feature image
    self_test_queries: int = 300  # held-out gallery frames that fit fusion + confidence (0: do not fit)
    levels: tuple = ()  # place hierarchy level names, coarse to fine (e.g. ("site", "deck", "area")); () = flat places
    transit_pattern: str = DEFAULT_TRANSIT_PATTERN  # finest-level values where coarser levels may change (no transit column)
    level_calibration_queries: int = 240  # held-out gallery frames (walk segments) queried to calibrate the per-level probabilities and the walk model
    router: str = "images"  # "images": clusters of the nearest images (fitted, format 1.2) | "centroids": nearest centroid
    route_aggregate: bool = True  # images router: also route by a VLAD aggregate of the local features
    routing_self_test: int = 1000  # held-out gallery frames that fit "auto" visiting and give the self-check
    auto_reach: float = AUTO_REACH  # "auto" visits enough clusters to reach this share of held-out frames
    redundancy: object = "auto"  # images router: guests per image's nearest neighbours ("auto": fitted knee; 0: none)

    @classmethod
    def preset_names(cls) -> tuple[str, ...]:
        return PRESETS

    @classmethod
    def preset(cls, name: str, **overrides) -> "BuildConfig":
        """Named presets. ``compact`` (default): GeM + PCA-whitening + L2, k-means++, auto k, B=10, depth auto, ORB.
        ``paper`` (the DCNN-vForest paper): flattened pool5, L1, no whitening, k-means (random init), SIFT."""
        if name == "compact":
            cfg = cls()
        elif name == "paper":
            cfg = cls(global_preset="paper", algorithm="kmeans", whiten=False, features="rootsift")
        else:
            raise BuildError(f"unknown preset {name!r}; use one of {', '.join(PRESETS)}")
        unknown = set(overrides) - set(cls.__dataclass_fields__)
        if unknown:
            raise BuildError(f"unknown BuildConfig field(s): {', '.join(sorted(unknown))}")
        return dataclasses.replace(cfg, **overrides)

    def validate(self) -> None:
        def need(cond: bool, msg: str):
            if not cond:
                raise BuildError(msg)

        need(self.global_preset in PRESETS, f"unknown preset {self.global_preset!r}; use one of {', '.join(PRESETS)}")
        need(self.algorithm in ALGORITHMS, f"unknown algorithm {self.algorithm!r}; use one of {', '.join(ALGORITHMS)}")
        if isinstance(self.clusters, str):
            need(self.clusters == "auto", f"clusters must be a positive integer or 'auto', got {self.clusters!r}")
        else:
            need(isinstance(self.clusters, (int, np.integer)) and self.clusters >= 1, f"clusters must be >= 1, got {self.clusters!r}")
        from vforest.format.validate import MAX_BRANCHING

        need(isinstance(self.branching, int) and 2 <= self.branching <= MAX_BRANCHING,
             f"branching must be an integer in 2..{MAX_BRANCHING} (the bundle format's limit), got {self.branching!r}")
        need(self.depth == "auto" or (isinstance(self.depth, int) and 1 <= self.depth <= 12),
             f"depth must be an integer in 1..12 or 'auto', got {self.depth!r}")
        need(self.max_features is None or (isinstance(self.max_features, int) and 1 <= self.max_features <= 100_000), f"max_features must be in 1..100000, got {self.max_features!r}")
        need(self.max_side is None or (isinstance(self.max_side, int) and MAX_SIDE_RANGE[0] <= self.max_side <= MAX_SIDE_RANGE[1]),
             f"max_side must be in {MAX_SIDE_RANGE[0]}..{MAX_SIDE_RANGE[1]} pixels, got {self.max_side!r}")
        need(isinstance(self.workers, int) and 1 <= self.workers <= 256, f"workers must be in 1..256, got {self.workers!r}")
        need(self.max_train_descriptors >= 1, "max_train_descriptors must be >= 1")
        need(1 <= self.k_min <= self.k_max and self.k_step >= 1, f"bad auto-k range k_min={self.k_min} k_max={self.k_max} k_step={self.k_step}")
        need(0.0 <= self.balance_floor <= 1.0, f"balance_floor must be in [0, 1], got {self.balance_floor}")
        need(self.whiten_dim is None or self.whiten_dim >= 1, f"whiten_dim must be >= 1, got {self.whiten_dim}")
        need(1 <= self.zstd_level <= 22, f"zstd_level must be in 1..22, got {self.zstd_level}")
        need(isinstance(self.level_calibration_queries, int) and self.level_calibration_queries >= 0,
             f"level_calibration_queries must be >= 0, got {self.level_calibration_queries!r}")
        need(isinstance(self.verify_top_n, int) and 0 <= self.verify_top_n <= 1000, f"verify_top_n must be in 0..1000, got {self.verify_top_n!r}")
        need(0 < float(self.verify_threshold_px) <= 100, f"verify_threshold_px must be in (0, 100], got {self.verify_threshold_px!r}")
        need(isinstance(self.self_test_queries, int) and self.self_test_queries >= 0, f"self_test_queries must be >= 0, got {self.self_test_queries!r}")
        need(self.router in ROUTERS, f"unknown router {self.router!r}; use one of {', '.join(ROUTERS)}")
        need(self.cnn_input in CNN_INPUTS, f"unknown cnn_input {self.cnn_input!r}; use one of {', '.join(CNN_INPUTS)}")
        need(isinstance(self.auto_reach, (int, float)) and 0.5 <= float(self.auto_reach) <= 1.0,
             f"auto_reach must be in [0.5, 1], got {self.auto_reach!r}")
        need(self.redundancy == "auto" or (isinstance(self.redundancy, (int, np.integer)) and not isinstance(self.redundancy, bool)
                                           and 0 <= int(self.redundancy) <= 64),
             f"redundancy must be 'auto' or neighbours per image in 0..64, got {self.redundancy!r}")
        need(isinstance(self.routing_self_test, int) and self.routing_self_test >= 0,
             f"routing_self_test must be >= 0, got {self.routing_self_test!r}")
        self._check_words_per_tree(self.local_config().descriptor_layout)

    def _check_words_per_tree(self, layout: str) -> None:
        from .fit_depth import DEPTH_CANDIDATES, MAX_WORDS_PER_TREE, candidate_depths, deepest_fitting

        b = self.branching
        if isinstance(self.depth, int):
            if b ** self.depth > MAX_WORDS_PER_TREE:
                raise BuildError(f"branching**depth = {b}**{self.depth} = {b ** self.depth:,} words per tree is too many "
                                 f"(max {MAX_WORDS_PER_TREE:,}); use --depth {deepest_fitting(b)} or less")
        elif not candidate_depths(layout, b):
            tried = DEPTH_CANDIDATES.get(layout, (4,))
            which = f"depth {tried[0]} gives" if len(tried) == 1 else f"depths {', '.join(map(str, tried))} all give"
            raise BuildError(f"--depth auto: at branching {b} {which} over {MAX_WORDS_PER_TREE:,} words per tree; "
                             f"give --depth {deepest_fitting(b)} or less, or a smaller --branching")

    def local_config(self) -> LocalFeatureConfig:
        """The bundle's local-feature config; refuses settings of another kind (BuildError)."""
        return local_feature_config(self)

    def to_dict(self) -> dict:
        """The config with the local-feature settings resolved to what the bundle uses."""
        d = dataclasses.asdict(self)
        lc = self.local_config()
        d.update(max_features=lc.max_features, max_side=lc.max_side)
        if lc.kind == "sift":
            d["rootsift"] = lc.rootsift
            d["view_scales"] = list(lc.view_scales)
        else:
            d.update(rootsift=None, orb_scale_factor=lc.orb_scale_factor, orb_n_levels=lc.orb_n_levels,
                     orb_fast_threshold=lc.orb_fast_threshold)
        return d


@dataclass
class BuildReport:
    out_path: str
    n_candidates: int  # images considered (listed by the CSV, or found in the folder)
    n_images: int  # images in the bundle
    skipped: list[Issue]
    warnings: list[Issue]
    notes: list[str]
    n_unlisted: int
    n_non_image: int
    k: int
    k_rule: str
    algorithm: str
    balance: float
    distortion: float
    cluster_sizes: list[int]
    route_agreement: float
    words_per_tree: list[int]
    descriptors_per_cluster: list[int]
    global_dim: int
    model: dict
    config: dict
    bundle_bytes: int = 0
    created_unix: int = 0
    stages: dict = field(default_factory=dict)
    sweep: list[dict] = field(default_factory=list)
    n_held_back: int = 0  # CSV rows with split = query: left out of the bundle on purpose
    verification: dict = field(default_factory=dict)  # fit of fusion + confidence (fit_verification report)
    geometry_bytes: int = 0  # stored bytes of the geometric records
    hierarchy: dict = field(default_factory=dict)  # place levels: names, values per level, transit images, walks
    level_calibration: dict = field(default_factory=dict)  # per-level reliability fitted on held-out gallery frames
    routing: dict = field(default_factory=dict)  # the router's fit: aggregate, fitted auto rule, self-check (routing_fit)
    depth: int = 0  # the trees' depth (config's, or chosen by --depth auto)
    depth_choice: dict = field(default_factory=dict)  # --depth auto: candidates, held-out R@1 per depth, rule (fit_depth)

    def deterministic_dict(self) -> dict:
        """What goes into the bundle: no timings, no output path, nothing from the wall clock."""
        return {
            "producer": _producer(),
            # the worker count cannot change the output, so it is left out: same bundle for any --workers
            "config": {k: v for k, v in self.config.items() if k != "workers"},
            "model": self.model,
            "inputs": {
                "candidates": self.n_candidates,
                "images": self.n_images,
                "unlisted": self.n_unlisted,
                "held_back": self.n_held_back,
                "non_image_files": self.n_non_image,
            },
            "skipped": [i.to_dict() for i in self.skipped],
            "warnings": [i.to_dict() for i in self.warnings],
            "notes": list(self.notes),
            "decomposition": {
                "algorithm": self.algorithm,
                "k": self.k,
                "k_rule": self.k_rule,
                "balance": self.balance,
                "distortion": self.distortion,
                "cluster_sizes": self.cluster_sizes,
                "route_agreement": self.route_agreement,
                "sweep": [{k: v for k, v in p.items() if k != "seconds"} for p in self.sweep],
            },
            "global_dim": self.global_dim,
            "words_per_tree": self.words_per_tree,
            "depth": self.depth,
            "depth_choice": self.depth_choice,
            "descriptors_per_cluster": self.descriptors_per_cluster,
            "verification": self.verification,
            "routing": self.routing,
        }

    def to_dict(self) -> dict:
        d = self.deterministic_dict()
        d["config"] = dict(self.config)
        d["out_path"] = self.out_path
        d["bundle_bytes"] = self.bundle_bytes
        d["bytes_per_image"] = round(self.bundle_bytes / max(1, self.n_images), 1)
        d["geometry_bytes_per_image"] = round(self.geometry_bytes / max(1, self.n_images), 1)
        d["created_unix"] = self.created_unix
        d["stages"] = self.stages
        d["decomposition"]["sweep"] = self.sweep
        d["hierarchy"] = self.hierarchy
        d["level_calibration"] = self.level_calibration
        return d

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=False)

    def summary(self) -> str:
        w = self.words_per_tree
        wtxt = f"{min(w)}..{max(w)} (median {int(np.median(w))})" if w else "-"
        lines = [
            f"bundle      {self.out_path}  ({human_bytes(self.bundle_bytes)}, {human_bytes(self.bundle_bytes / max(1, self.n_images))}/image)",
            f"images      {self.n_images} built, {len(self.skipped)} skipped, {len(self.warnings)} warnings"
            + (f", {self.n_unlisted} not in the CSV" if self.n_unlisted else "")
            + (f", {self.n_held_back} held back (split=query)" if self.n_held_back else ""),
            f"global      {self.config['global_preset']}: {self.global_dim}-D, {self.model.get('architecture')} {self.model.get('pooling')}"
            + (" (RANDOM-INIT weights)" if str(self.model.get("weights", "")).startswith("random-init") else ""),
            f"clusters    k={self.k} ({self.algorithm}; {self.k_rule}), balance {self.balance:.3f}, sizes {min(self.cluster_sizes)}..{max(self.cluster_sizes)}",
            f"words/tree  {wtxt}  (B={self.config['branching']}, L={self.depth or self.config['depth']})",
        ]
        if self.depth_choice:
            lines.append(f"depth       auto: {self.depth_choice['rule']}")
        if self.geometry_bytes:
            lines.append(f"geometry    {human_bytes(self.geometry_bytes / max(1, self.n_images))}/image (keypoints + words, zstd)")
        v = self.verification
        if v.get("fitted"):
            fc = ", ".join(f"{k} {val:+.3g}" for k, val in v.get("fusion_coefficients", {}).items())
            lines.append(f"verify      {v['geometric_model']}, top {v['top_n']}, {v['threshold_px']:g} px; self-test {v['self_test_queries']} "
                         f"held-out frames: R@1 {100 * v['r1_merged']:.1f} merged -> {100 * v['models'][v['geometric_model']]['r1_fused_oof']:.1f} fused")
            if v.get("geometric_model_rule"):
                lines.append(f"            model {v['geometric_model_rule']}")
            if v.get("self_test_walk_excluded"):
                lines.append(f"            of them {v['self_test_walk_excluded']} searched with their whole walk left out (R@1 "
                             f"{100 * v['r1_walk_excluded']:.1f}; {100 * v['r1_self_excluded']:.1f} with only the frame left out)")
            lines.append(f"fusion      {fc}")
            if "confidence_coefficients" in v:
                cc = ", ".join(f"{k} {val:+.3g}" for k, val in v["confidence_coefficients"].items())
                lines.append(f"confidence  {cc}; out-of-fold ECE {v['confidence_ece_oof']:.3f} over {v['confidence_answers']} answers")
        elif v:
            lines.append(f"verify      not fitted: {v.get('reason', '?')}")
        r = self.routing
        if r:
            agg = r.get("aggregate")
            sc = r.get("self_check", {})
            if r.get("auto_fitted", True):
                auto = f"auto: the clusters of the best {r['auto_images']} images, at most {r['auto_max_visit']}"
            else:
                auto = (f"auto: no rule fitted (no held-out frame has another image of its place to fit on), so "
                        f"\"auto\" visits the {r['auto_max_visit']} nearest cluster(s)")
            lines.append(f"routing     {r['router']} (CNN" + (f" + {agg['kind']} {agg['words']} words -> {agg['dim']}-D" if agg else "")
                         + f"); {auto}")
            red = r.get("redundancy")
            if red:
                lines.append(f"redundancy  {red['guests']} guests; {red['rule']}")
                if red["curve"]:
                    lines.append("            reach@1 by neighbours: " + ", ".join(
                        f"{c['neighbours']}: {100 * c['reach_at_1']:.1f} (+{c['guests_per_image']:.2f}/image)" for c in red["curve"]))
            if sc.get("queries"):
                r1 = f", R@1 {100 * sc['r_at_1']:.1f}" if "r_at_1" in sc else ""
                lines.append(f"self-check  {sc['queries']} held-out frames: reach@1 {100 * sc['reach_at_1']:.1f}, auto reach "
                             f"{100 * sc['reach_auto']:.1f} visiting {sc['mean_visit_auto']:.2f} clusters on average{r1}")
            if sc.get("new_walk_queries"):
                r1 = f", R@1 {100 * sc['new_walk_r_at_1']:.1f}" if "new_walk_r_at_1" in sc else ""
                lines.append(f"            {sc['new_walk_queries']} of them with their walk left out (new walks): reach@1 "
                             f"{100 * sc['new_walk_reach_at_1']:.1f}, auto reach {100 * sc['new_walk_reach_auto']:.1f} "
                             f"visiting {sc['new_walk_mean_visit_auto']:.2f} clusters{r1}")
        if self.hierarchy:
            h = self.hierarchy
            lines.append(f"levels      {'/'.join(h['levels'])}: {', '.join(str(v) for v in h['values'])} values; "
                         f"{h['transit_images']} transit images; {h['walks']} walks")
        if self.level_calibration:
            c = self.level_calibration
            lines.append(f"calibration per-level reliability {c['reliability']} from {c['queries']} held-out gallery frames "
                         f"(their walk excluded); held-out top-1 {c['held_out_top1']}")
            if "walk_evidence_exponent" in c:
                lines.append(f"walk model  evidence exponent {c['walk_evidence_exponent']} fitted on {c['walk_segments']} "
                             "held-out gallery walk segments (1 = every frame counts as independent evidence)")
        if self.stages:
            lines.append("stages      " + ", ".join(f"{k} {v['seconds']:.2f}s" for k, v in self.stages.items()))
        for i in self.skipped[:10]:
            lines.append(f"skipped     [{i.kind}] {i}")
        if len(self.skipped) > 10:
            lines.append(f"skipped     ... and {len(self.skipped) - 10} more (see the report)")
        for i in self.warnings[:5]:
            lines.append(f"warning     [{i.kind}] {i}")
        if len(self.warnings) > 5:
            lines.append(f"warning     ... and {len(self.warnings) - 5} more (see the report)")
        for n in self.notes:
            lines.append(f"note        {n}")
        return "\n".join(lines)


def _id_list(ids: list[int], most: int = 8) -> str:
    return ", ".join(map(str, ids[:most])) + (f", ... {len(ids) - most} more" if len(ids) > most else "")


def _strict_stop(issues: list[Issue]) -> None:
    bad = [i for i in issues if i.kind in SKIP_KINDS]
    if bad:
        more = f" (and {len(bad) - 1} more)" if len(bad) > 1 else ""
        raise BuildError(f"--strict: bad input [{bad[0].kind}] {bad[0]}{more}")


def _created_unix(images_dir: Path, sources: list[str], extra: list[Optional[Path]]) -> int:
    env = env_source_date_epoch()
    if env is not None:
        return env
    best = 0
    for p in [images_dir / s for s in sources] + [e for e in extra if e is not None]:
        try:
            best = max(best, int(os.stat(p).st_mtime))
        except OSError:
            pass
    return best


def _leaf_tree(branching: int, depth: int, lcfg: LocalFeatureConfig) -> VocabularyTree:
    """A one-word tree (root is the only leaf) for a cluster whose images have no local descriptors."""
    binary = lcfg.descriptor_layout == "bits-u8"
    return VocabularyTree(
        branching=int(branching),
        depth=int(depth),
        centres=np.zeros((1, int(lcfg.descriptor_dim)), np.uint8 if binary else np.float16),
        children=np.full((1, branching), -1, np.int32),
        node_word=np.zeros(1, np.int32),
        kind="binary" if binary else "float",
    )


def _tracer_call(tracer, name: str, *args, **kwargs) -> None:
    fn = getattr(tracer, name, None) if tracer is not None else None
    if fn is None:
        return
    try:
        fn(*args, **kwargs)
    except OSError:
        raise
    except Exception:  # tracing must never break a build
        pass


def _write_bundle(path: Path, content: BundleContent, zstd_level: int) -> None:
    try:
        from vforest.format import write_bundle
    except ImportError:
        from vforest.format.writer import write_bundle
    write_bundle(path, content, zstd_level=zstd_level)


def _geometry_bytes(path: Path) -> int:
    from vforest.format import open_bundle

    with open_bundle(path) as b:
        return int(sum(s.length for s in b.sections if s.name.startswith("geometry/")))


def _fit_verification(out_path: Path, content: BundleContent, config: BuildConfig, final: np.ndarray,
                      local: list, keypoints: list, model_path: Path, walks: Optional[list] = None):
    """Self-test on held-out gallery frames through the SDK's search (bundle written once more, fast, beside the
    output), then the logistic fits of :mod:`vforest.builder.fit_verification`.

    Each held-out frame is searched with itself left out; a frame whose walk (``walks``, bundle order; None where
    unknown) has other gallery images is searched a second time with its whole walk left out, as a photo from a new
    walk would be, and the fits see both.  Fitted on the first kind alone, the confidence was far too high for new
    walks (benchmarks/results/eval_confidence_walks.md)."""
    import time

    from vforest.sdk import Index
    from vforest.sdk.query import QueryFeatures

    from .fit_verification import fit_verification, run_self_test, sample_held_out
    from .hierarchy import walk_mates, with_walk_mates

    places = [r.place for r in content.images]
    held = sample_held_out(places, config.self_test_queries, config.seed)
    if held.size == 0:
        return None, {"fitted": False, "reason": "no place has two gallery images (no positives to fit on)"}
    tmp = out_path.with_name(f".{out_path.name}.selftest-{os.getpid()}")
    empty = np.zeros((1, 1, 3), np.uint8)
    try:
        _write_bundle(tmp, content, 1)
        with Index.open(tmp, model_path=model_path, threads=1) as index:
            def features_of(i: int) -> QueryFeatures:
                return QueryFeatures(image_bgr=empty, global_descriptor=np.asarray(final[i], np.float32),
                                     keypoints=np.asarray(keypoints[i], np.float32), scale=1.0,
                                     descriptors=np.asarray(local[i]), timings={}, started=time.perf_counter())

            qs = run_self_test(index, features_of, held, places, top_n=config.verify_top_n, threshold_px=config.verify_threshold_px)
            mates = walk_mates(walks) if walks else [None] * len(places)
            held_walk = with_walk_mates(held, mates)
            qs_walk = run_self_test(index, features_of, held_walk, places, top_n=config.verify_top_n,
                                    threshold_px=config.verify_threshold_px,
                                    exclusions=lambda i: mates[i]) if held_walk else []
    finally:
        try:
            os.unlink(tmp)
        except OSError:
            pass
    vm, rep = fit_verification(qs + qs_walk, top_n=config.verify_top_n, threshold_px=config.verify_threshold_px)
    rep["self_test_walk_excluded"] = len(qs_walk)
    rep["r1_self_excluded"] = float(np.mean([q.candidate_places[0] == q.place for q in qs])) if qs else None
    if qs_walk:
        rep["r1_walk_excluded"] = float(np.mean([q.candidate_places[0] == q.place for q in qs_walk]))
    return vm, rep


def _names_of(path: Path) -> set:
    """What a path can mean on disk: its name in its (resolved) folder, and its resolved target."""
    parent = path.parent if str(path.parent) else Path(".")
    names = {parent.resolve() / path.name}
    try:
        names.add(path.resolve())
    except (OSError, RuntimeError):  # a symlink loop
        pass
    return names


def _same_file(a: Path, b: Path) -> bool:
    try:
        if os.path.samefile(a, b):
            return True
    except OSError:  # one of them does not exist (yet)
        pass
    return bool(_names_of(a) & _names_of(b))


def _inside(path: Path, folder: Path) -> bool:
    folder = folder.resolve()
    return any(n.is_relative_to(folder) for n in _names_of(path))


def check_build_paths(images_dir, out_path, *, metadata_csv=None, model_path, report_path=None, feature_cache=None,
                      trace_path=None) -> None:
    """Refuse (BuildError), before any work, an output the build cannot write (check_output_path) or one that would
    replace an input (the metadata CSV, the model or its sidecar, an image the build reads) or another output."""
    from vforest.format.atomic import OutputPathError, check_output_path

    from .extract import IMAGE_EXTENSIONS, sidecar_candidates

    outputs = [(label, Path(p)) for label, p in (("output", out_path), ("report", report_path), ("trace", trace_path))
               if p is not None]
    for label, p in outputs:
        try:
            check_output_path(p)
        except OutputPathError as exc:
            raise BuildError(f"{label}: {exc}") from None
    inputs = []
    if metadata_csv is not None:
        inputs.append(("the metadata CSV", Path(metadata_csv)))
    if model_path is not None:
        inputs.append(("the model", Path(model_path)))
        inputs += [("the model's sidecar", c) for c in sidecar_candidates(Path(model_path)) if c.is_file()]
    others = list(outputs)
    if feature_cache is not None:
        cache = Path(feature_cache)
        if cache.exists() and not cache.is_dir():
            raise BuildError(f"feature cache {cache} is a file, not a folder")
        others.append(("feature cache", cache))
    images_dir = Path(images_dir)
    for i, (label, p) in enumerate(others):
        for what, q in inputs:
            if _same_file(p, q):
                raise BuildError(f"{label} {p} is {what} {q}: choose another path (the build would overwrite it)")
        for other, q in others[i + 1:]:
            if _same_file(p, q):
                raise BuildError(f"{label} {p} and {other} {q} are the same file: give them different paths")
        if label != "feature cache" and p.suffix.lower() in IMAGE_EXTENSIONS and _inside(p, images_dir):
            raise BuildError(f"{label} {p} is an image file in the image folder {images_dir}: choose another path "
                             f"(the build would overwrite or later read it)")


def build_bundle(
    images_dir: Union[str, os.PathLike],
    out_path: Union[str, os.PathLike],
    *,
    metadata_csv: Union[str, os.PathLike, None] = None,
    model_path: Union[str, os.PathLike],
    config: Optional[BuildConfig] = None,
    progress: bool = True,
    tracer: Any = None,
    features_out: Optional[dict] = None,
    feature_cache: Union[str, os.PathLike, None] = None,
    report_path: Union[str, os.PathLike, None] = None,
) -> BuildReport:
    """Build a bundle at ``out_path``; returns the :class:`BuildReport` (also on skips; raises BuildError to stop).

    ``features_out`` (for benchmarks): a dict that receives ``local`` (per-image local descriptors in
    bundle order), ``global`` (final descriptors, bundle order, float32) and ``starts`` (cluster image ranges).
    ``feature_cache``: a folder where extraction results are kept and reused by later builds
    (:class:`~vforest.builder.extract.FeatureCache`).  ``report_path``: also write the full report (JSON) there;
    it is published just before the bundle, so a failed build publishes neither.
    """
    from .vocabulary import build_cluster_index, tree_trainer

    config = config or BuildConfig()
    config.validate()
    lcfg = config.local_config()
    train_tree = tree_trainer(lcfg)
    images_dir = Path(images_dir)
    out_path = Path(out_path)
    csv_path = Path(metadata_csv) if metadata_csv is not None else None
    model_path = Path(model_path)
    check_build_paths(images_dir, out_path, metadata_csv=csv_path, model_path=model_path, report_path=report_path,
                      feature_cache=feature_cache)
    env_source_date_epoch()  # a malformed SOURCE_DATE_EPOCH is refused before any work
    bars = progress_enabled(progress)
    times = StageTimes()
    notes: list[str] = []

    with times.stage("inputs"):
        onnx_bytes, model = load_model(model_path)
        levels = parse_level_names(config.levels)
        if levels and csv_path is None:
            raise BuildError("--levels needs --metadata: the place levels come from the metadata CSV")
        inputs = collect_inputs(images_dir, csv_path, levels=levels, transit_pattern=config.transit_pattern)
        if config.strict:
            _strict_stop(inputs.issues)
        if not inputs.entries:
            if csv_path is None:
                why = "no image files (.jpg, .png, ...)"
            elif inputs.n_held_back and not any(i.kind in SKIP_KINDS for i in inputs.issues):
                why = (f"every image the metadata CSV lists ({inputs.n_held_back}) is held back as a query (split=query "
                       f"or test); give the gallery rows split=gallery or an empty split")
            else:
                why = "the metadata CSV lists none that exist"
            detail = f"; problems: {inputs.issues[0]}" if inputs.issues else ""
            raise BuildError(f"nothing to build in {images_dir}: {why}{detail}")
        if not isinstance(config.clusters, str) and config.clusters > len(inputs.entries):
            raise BuildError(
                f"--clusters {config.clusters} is larger than the number of usable images ({len(inputs.entries)} found); "
                f"use at most {len(inputs.entries)} or --clusters auto"
            )
        if config.global_preset == "paper" and model.pooling != "flatten":
            notes.append(f"preset 'paper' expects a pool5-flatten model; this model pools with {model.pooling!r}")
        if model.is_random_init:
            notes.append(f"the CNN has random-init weights ({model.weights}): global descriptors carry no learned semantics")

    entries = inputs.entries
    issues: list[Issue] = list(inputs.issues)
    if csv_path is not None:
        from .extract import identical_images

        same = identical_images(images_dir, entries)
        if same:
            shown = "; ".join(f"{e.source} = {o.source} ({e.place!r} / {o.place!r})" for e, o in same[:3])
            more = f"; ... {len(same) - 3} more" if len(same) > 3 else ""
            notes.append(f"{len(same)} image(s) are byte-identical to an image of another place ({shown}{more}): a query "
                         f"cannot tell those places apart")
    with times.stage("extract"):
        bar = make_bar(len(entries), "extract", bars, unit="img")
        try:
            results = extract_all(
                images_dir,
                [e.source for e in entries],
                lcfg,
                onnx_bytes,
                model_path,
                model,
                workers=config.workers,
                progress_bar=bar,
                stop_on=(lambda r: r.issue is not None and r.issue.kind in SKIP_KINDS) if config.strict else None,
                cache_dir=feature_cache,
                cnn_input=config.cnn_input,
            )
        finally:
            bar.close()
        kept = []
        for r in results:
            if r.issue is not None:
                issues.append(r.issue)
                if r.issue.kind in SKIP_KINDS:
                    if config.strict:
                        _strict_stop([r.issue])
                    continue
            kept.append(r)
        if not kept:
            raise BuildError(f"none of the {len(entries)} images could be used; first problem: {issues[0] if issues else '?'}")
        kept_entries = [entries[r.index] for r in kept]
        local = [r.descriptors for r in kept]
        keypoints = [r.keypoints for r in kept]
        raw = np.stack([r.global_raw for r in kept]).astype(np.float32)
        del results

    with times.stage("global"):
        gcfg = learn_global_config(
            raw, model, config.global_preset, whiten=config.whiten, whiten_dim=config.whiten_dim, shrink=config.whiten_shrink, notes=notes
        )
        gcfg.cnn_input = config.cnn_input
        final16 = apply_global_config(raw, gcfg).astype(np.float16)
        if not np.isfinite(final16).all():
            raise BuildError("global descriptors overflow float16 (the model output is out of range)")
        final = final16.astype(np.float32)

    n = len(kept)
    # held-out gallery frames (input order): the reach check of --clusters auto and --depth auto measure on them
    from .fit_verification import sample_held_out

    input_places = [e.place for e in kept_entries]
    held_in = sample_held_out(input_places, config.routing_self_test, config.seed)
    with times.stage("decompose"):
        k_req = config.clusters
        if not isinstance(k_req, str) and k_req > n:
            raise BuildError(
                f"--clusters {k_req} is larger than the number of usable images ({n}); use at most {n} or --clusters auto"
            )
        n_sweep = 0
        if k_req == "auto":
            from .decompose import auto_range

            n_sweep = len(auto_range(n, k_min=config.k_min, k_max=config.k_max, k_step=config.k_step, min_cluster_images=config.min_cluster_images))
        bar = make_bar(n_sweep, "choose k", bars and n_sweep > 0, unit="k")
        reach_check = {}
        if k_req == "auto" and config.router == "images" and config.routing_self_test > 0:
            reach_check = dict(places=input_places, auto_reach=float(config.auto_reach), held_out=held_in)
        try:
            dres = run_decomposition(
                final,
                k_req,
                algorithm=config.algorithm,
                distance=gcfg.distance,
                seed=config.seed,
                k_min=config.k_min,
                k_max=config.k_max,
                k_step=config.k_step,
                min_cluster_images=config.min_cluster_images,
                balance_floor=config.balance_floor,
                progress=bar,
                **reach_check,
            )
        finally:
            bar.close()
        notes.extend(dres.warnings)
        dec = dres.decomposition
        labels = dres.labels
        # bundle order: by cluster, then by (sorted) input order
        order = np.lexsort((np.arange(n), labels))
        starts = np.zeros(dec.k + 1, np.int64)
        starts[1:] = np.cumsum(dec.cluster_sizes)
        local_b, keypoints_b = [local[i] for i in order], [keypoints[i] for i in order]  # in bundle order

    depth, depth_choice = config.depth, {}
    if depth == "auto":
        with times.stage("depth"):
            from .fit_depth import choose_depth

            depth, depth_choice = choose_depth(
                local, input_places, held_in,
                local_config=lcfg, branching=config.branching, seed=config.seed,
                max_train_descriptors=config.max_train_descriptors)

    blind: dict[str, list[int]] = {}  # why BoW cannot rank inside a cluster -> those clusters
    with times.stage("vocabulary"):
        from vforest.format.geometry import units_per_pixel_for

        from .vocabulary import bow_blind_reason

        units = units_per_pixel_for(config.local_config().max_side)
        clusters: list[ClusterIndex] = []
        words: list[int] = []
        ndesc: list[int] = []
        bar = make_bar(dec.k, "vocabulary", bars, unit="tree")
        try:
            for c in range(dec.k):
                descs = local_b[starts[c] : starts[c + 1]]
                nonempty = [d for d in descs if d.shape[0] > 0]
                total = int(sum(d.shape[0] for d in nonempty))
                ndesc.append(total)
                tree_seed = int(np.random.SeedSequence([int(config.seed), c]).generate_state(1)[0])
                if total == 0:
                    tree = _leaf_tree(config.branching, depth, lcfg)
                    notes.append(f"cluster {c}: no local descriptors at all; its images are found by the global descriptor only")
                else:
                    tree = train_tree(
                        np.concatenate(nonempty),
                        config.branching,
                        depth,
                        seed=tree_seed,
                        max_train_descriptors=config.max_train_descriptors,
                    )
                clusters.append(build_cluster_index(tree, descs, int(starts[c]),
                                                    keypoints=keypoints_b[starts[c] : starts[c + 1]], units_per_pixel=units))
                why = bow_blind_reason(clusters[-1]) if total else None
                if why:
                    blind.setdefault(why, []).append(c)
                words.append(int(tree.n_words))
                bar.update(1)
        finally:
            bar.close()
    for why, cs in blind.items():
        which = f"cluster {cs[0]}: it" if len(cs) == 1 else f"clusters {_id_list(cs)}: each"
        notes.append(f"bag-of-words cannot rank the images of {which} {why}, so every idf is 0: those images get no "
                     f"bag-of-words score and are found only by the global-descriptor fallback (when no visited "
                     f"cluster shares a word with the query)")

    records = []
    bundle_entries = []
    for c in range(dec.k):
        for i in order[starts[c] : starts[c + 1]]:
            e = kept_entries[i]
            bundle_entries.append(e)
            records.append(ImageRecord(image_id=e.image_id, place=e.place, source=e.source, cluster=int(c), position=e.position, heading=e.heading))
    walks_b = [e.walk for e in bundle_entries]  # bundle order; None where unknown
    hierarchy = None
    if levels:
        hierarchy = make_hierarchy(levels, [e.levels for e in bundle_entries], [e.transit for e in bundle_entries],
                                   walks_b, [e.source for e in bundle_entries])

    created = _created_unix(images_dir, [e.source for e in kept_entries], [csv_path, model_path])
    skipped = [i for i in issues if i.kind in SKIP_KINDS]
    warns = [i for i in issues if i.kind not in SKIP_KINDS]
    model_info = dataclasses.asdict(model)
    model_info["mean"] = list(model_info["mean"])
    model_info["std"] = list(model_info["std"])
    model_info["embedded"] = bool(config.embed_model)
    model_info["onnx_bytes"] = len(onnx_bytes)
    report = BuildReport(
        out_path=str(out_path),
        n_candidates=len(entries) + sum(1 for i in inputs.issues if i.kind in SKIP_KINDS),
        n_images=n,
        skipped=skipped,
        warnings=warns,
        notes=notes,
        n_unlisted=inputs.n_unlisted,
        n_held_back=inputs.n_held_back,
        n_non_image=inputs.n_non_image,
        k=dec.k,
        k_rule=dres.rule,
        algorithm=dec.algorithm,
        balance=float(dec.balance),
        distortion=float(dec.distortion),
        cluster_sizes=[int(s) for s in dec.cluster_sizes],
        route_agreement=float(dres.route_agreement),
        words_per_tree=words,
        descriptors_per_cluster=ndesc,
        global_dim=int(gcfg.dim),
        model=model_info,
        config=config.to_dict(),
        created_unix=created,
        sweep=[p.to_dict() for p in dres.sweep],
        depth=int(depth),
        depth_choice=depth_choice,
    )
    content = BundleContent(
        producer=_producer(),
        created_unix=int(created),
        model=model,
        global_config=gcfg,
        local_config=lcfg,
        decomposition=dec,
        clusters=clusters,
        images=records,
        image_descriptors=np.ascontiguousarray(final16[order]),
        onnx_model=onnx_bytes if config.embed_model else None,
        build_report_json=json.dumps(report.deterministic_dict(), sort_keys=True, separators=(",", ":")),
        hierarchy=hierarchy,
    )
    if hierarchy is not None:
        report.hierarchy = {"levels": list(hierarchy.level_names), "values": [len(v) for v in hierarchy.values],
                            "transit_images": int((hierarchy.image_flags & 1).sum()), "walks": len(hierarchy.walk_names)}
    if config.router == "images" and dec.k > 1:
        with times.stage("fit_routing"):
            from .routing_fit import fit_routing, weak_routing_warning

            places = [r.place for r in records]
            held = sample_held_out(places, config.routing_self_test, config.seed)
            content.routing, report.routing, guests = fit_routing(
                final[order], local_b, lcfg.descriptor_layout, starts, places, seed=config.seed,
                held_out=held, with_aggregate=config.route_aggregate, distance=gcfg.distance,
                auto_reach=float(config.auto_reach), redundancy=config.redundancy,
                walks=walks_b)
        with times.stage("redundancy"):
            from .redundancy import guest_index

            for c, g in enumerate(guests):
                clusters[c].guests = guest_index(clusters[c], g, local_b, keypoints_b, units)
        warn = weak_routing_warning(report.routing["self_check"], dec.k)
        if warn:
            notes.append(warn)
        content.build_report_json = json.dumps(report.deterministic_dict(), sort_keys=True, separators=(",", ":"))
    # every write goes to a staged sibling, published to out_path only once complete: an interrupted or failed build
    # leaves neither a partial bundle nor a changed old one
    from vforest.format.atomic import staged_path

    with staged_path(out_path) as staged:
        with times.stage("write"):
            _write_bundle(staged, content, config.zstd_level)
        if config.self_test_queries > 0 and config.verify_top_n > 0:
            with times.stage("fit_verification"):
                vm, vrep = _fit_verification(staged, content, config, final[order], local_b, keypoints_b, model_path,
                                             walks=walks_b)
            report.verification = vrep
            content.verification = vm
            if content.routing is not None and vrep.get("r1_self_excluded") is not None:
                # the self-check's R@1: held-out frames through the shipped search, routed and visited "auto"
                check = {**report.routing["self_check"], "r_at_1": vrep["r1_self_excluded"]}
                if "r1_walk_excluded" in vrep and "new_walk_queries" in check:
                    check["new_walk_r_at_1"] = vrep["r1_walk_excluded"]
                if vrep.get("fitted") and not vrep.get("self_test_walk_excluded"):
                    check["r_at_1_verified"] = vrep["models"][vrep["geometric_model"]]["r1_fused_oof"]
                report.routing["self_check"] = check
                content.routing.self_check_json = json.dumps(check, sort_keys=True, separators=(",", ":"))
            content.build_report_json = json.dumps(report.deterministic_dict(), sort_keys=True, separators=(",", ":"))
            with times.stage("write_verified"):  # the same bundle again, now with the fitted model
                _write_bundle(staged, content, config.zstd_level)
        report.geometry_bytes = _geometry_bytes(staged)
        if hierarchy is not None:
            with times.stage("level_calibration"):
                _, report.level_calibration = calibrate_bundle(
                    staged, [str(images_dir / e.source) for e in bundle_entries],
                    max_queries=config.level_calibration_queries, seed=config.seed,
                    model_path=None if config.embed_model else model_path)
        report.bundle_bytes = staged.stat().st_size
        report.stages = times.stages
        if report_path is not None:
            # the report is published first, the bundle last (only its rename follows): a report that cannot be
            # written fails the build before the bundle is touched, so exit 0 means both are new
            from vforest.format.atomic import write_atomic

            write_atomic(Path(report_path), report.to_json() + "\n")
    if features_out is not None:
        features_out["local"] = local_b
        features_out["global"] = final[order]
        features_out["starts"] = starts.copy()

    if tracer is not None:
        _tracer_call(tracer, "log_descriptors", final[order], labels[order], centroids=dec.centroids)
        _tracer_call(tracer, "log_clusters", dec.cluster_sizes, dec.balance, dec.distortion, algorithm=dec.algorithm, k=dec.k)
        for c in range(dec.k):
            srcs = [str(images_dir / r.source) for r in records[starts[c] : starts[c + 1]]]
            _tracer_call(tracer, "log_thumbnails", c, srcs[:6], max_images=6)
        _tracer_call(tracer, "log_words_per_tree", words)
        _tracer_call(tracer, "log_stage_timings", {k: v["seconds"] * 1000.0 for k, v in times.stages.items()})
        for i in skipped + warns:
            _tracer_call(tracer, "log_text", f"[{i.kind}] {i}", level="WARN")
        _tracer_call(tracer, "log_report", report.to_dict())
    return report


# ------------------------------------------------------------------------------------------------ CLI


def _depth_arg(text: str):
    if text == "auto":
        return "auto"
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer or 'auto', got {text!r}") from None


def _clusters_arg(text: str):
    if text == "auto":
        return "auto"
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer or 'auto', got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {v}")
    return v


def _redundancy_arg(text: str):
    if text.strip().lower() == "auto":
        return "auto"
    try:
        m = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected 'auto' or a number of neighbours 0..64, got {text!r}") from None
    if not 0 <= m <= 64:
        raise argparse.ArgumentTypeError(f"neighbours per image must be in 0..64, got {m}")
    return m


def parse_view_scales(text: str) -> tuple[float, ...]:
    """``--views 1,0.7071,0.5`` -> (1.0, 0.7071, 0.5); the bounds are the bundle's (checked with the config)."""
    try:
        return tuple(float(v) for v in str(text).split(","))
    except ValueError:
        raise BuildError(f"--views must be comma-separated numbers such as 1,0.7071,0.5, got {text!r}") from None


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="vforest build",
        description="Build a vocabulary-forest bundle (.vfb) from a folder of images.",
        epilog="Metadata CSV: header row required; columns image,place[,x,y,z][,heading][,split] (image relative to IMAGES; rows with split=query are held back, "
        "so the CSV of `vforest eval --dataset CSV` builds its gallery). "
        "Without --metadata every image is its own place. Flags given explicitly override the preset.",
    )
    p.add_argument("images", metavar="IMAGES", help="folder of database images (searched recursively)")
    p.add_argument("--metadata", metavar="CSV", help="image,place[,x,y,z][,heading][,split] CSV (header required)")
    p.add_argument("--model", required=True, metavar="MODEL.onnx", help="ONNX model from `vforest export-model`")
    p.add_argument("-o", "--output", required=True, metavar="SITE.vfb")
    p.add_argument("--preset", choices=PRESETS, default="compact", help="compact (GeM+whitening, L2; default) or paper (pool5 flatten, L1)")
    p.add_argument("--clusters", type=_clusters_arg, default=None, metavar="K|auto", help="number of clusters k (1 = flat BoW) or auto (default)")
    p.add_argument("--algorithm", choices=ALGORITHMS, default=None, help="decomposition (compact: kmeans++, paper: kmeans = random init)")
    p.add_argument("--branching", type=int, default=None, metavar="B", help="vocabulary tree branching (default 10)")
    p.add_argument("--depth", type=_depth_arg, default=None, metavar="L|auto",
                   help="vocabulary tree depth (<= B^L words per tree); default auto: 4, or for orb 5 when held-out "
                        "gallery frames find their place measurably more often with it")
    p.add_argument("--features", choices=FEATURE_KINDS, default=None,
                   help=f"local features: rootsift (bundle kind sift with rootsift=True; float vocabulary tree) or orb "
                        f"(kind orb; binary vocabulary tree); default {DEFAULT_FEATURES}")
    p.add_argument("--max-features", type=int, default=None, metavar="N", help="local features per image (default: the kind's)")
    p.add_argument("--max-side", type=int, default=None, metavar="PX", help="longer image side for local features (default: the kind's)")
    p.add_argument("--no-rootsift", action="store_true", help="rootsift only: plain SIFT descriptors")
    p.add_argument("--orb-scale-factor", type=float, default=None, metavar="F", help="orb only: pyramid scale factor")
    p.add_argument("--orb-levels", type=int, default=None, metavar="N", help="orb only: pyramid levels")
    p.add_argument("--orb-fast-threshold", type=int, default=None, metavar="T", help="orb only: FAST threshold")
    p.add_argument("--views", default=None, metavar="S0,S1,...",
                   help="rootsift only: scale-space views SIFT runs on (`view_scales`, SPEC §3.6), e.g. 1,0.7071,0.5 "
                        "(first 1, strictly decreasing, at most 4; each view keeps up to --max-features; default: one view)")
    p.add_argument("--cnn-input", choices=CNN_INPUTS, default=None,
                   help=f"what the CNN input is resized from: feature_image (JPEGs decoded reduced; format 1.6) or frame "
                        f"(the full decode, as before 1.6); default {CNN_INPUT}")
    p.add_argument("--no-whiten", action="store_true", help="compact preset without PCA-whitening")
    p.add_argument("--whiten-dim", type=int, default=None, metavar="D")
    p.add_argument("--workers", type=int, default=None, metavar="N", help="processes for feature extraction (default 1)")
    p.add_argument("--seed", type=int, default=None, metavar="S", help="seed of k-means and tree training (default 0)")
    p.add_argument("--strict", action="store_true", help="stop at the first bad input instead of skipping it")
    p.add_argument("--no-embed-model", action="store_true", help="do not embed the ONNX model in the bundle")
    p.add_argument("--zstd-level", type=int, default=None, metavar="N", help="bundle compression level 1..22 (default 19)")
    p.add_argument("--levels", default=None, metavar="NAMES",
                   help="place hierarchy, coarse to fine, e.g. site,deck,area: CSV columns of those names, or the place "
                        "column as a path site/deck/area")
    p.add_argument("--transit-pattern", default=None, metavar="REGEX",
                   help="finest-level values where a walk may change the coarser levels (stairs, lifts) when the CSV has "
                        f"no transit column (default {DEFAULT_TRANSIT_PATTERN!r})")
    p.add_argument("--level-calibration-queries", type=int, default=None, metavar="N",
                   help="held-out gallery frames (runs of walk frames) queried to calibrate the per-level probabilities and the "
                        "walk model's evidence exponent (default 240)")
    p.add_argument("--router", choices=ROUTERS, default=None,
                   help="images (default): visit the clusters of the nearest images, fitted 'auto' visiting; centroids: "
                        "the nearest CNN centroid (format 1.1 behaviour)")
    p.add_argument("--no-route-aggregate", action="store_true", help="images router: route by the CNN descriptor only")
    p.add_argument("--auto-reach", type=float, default=None, metavar="R",
                   help="visit='auto' visits enough clusters to reach the answer for this share of held-out gallery "
                        f"frames (default {AUTO_REACH}; higher: more clusters, slower, fewer misses)")
    p.add_argument("--redundancy", type=_redundancy_arg, default=None, metavar="auto|M",
                   help="images router: also index each image in the clusters of its M nearest gallery neighbours "
                        "(boundary redundancy; default auto: the knee of self-check reach@1 against guests added; 0: none)")
    p.add_argument("--report", metavar="REPORT.json", help="write the full build report (with timings) here")
    p.add_argument("--feature-cache", metavar="DIR", default=None,
                   help="keep extracted features here and reuse them in later builds (same images, model, settings)")
    p.add_argument("--trace", metavar="BUILD.rrd", help="write a Rerun recording of the build (needs vforest[viewer])")
    p.add_argument("--quiet", action="store_true", help="no progress bars, no summary")
    return p


def config_from_args(args) -> BuildConfig:
    over: dict = {}
    for name, attr in (
        ("clusters", "clusters"),
        ("algorithm", "algorithm"),
        ("branching", "branching"),
        ("depth", "depth"),
        ("max_features", "max_features"),
        ("max_side", "max_side"),
        ("whiten_dim", "whiten_dim"),
        ("workers", "workers"),
        ("seed", "seed"),
        ("zstd_level", "zstd_level"),
        ("features", "features"),
        ("cnn_input", "cnn_input"),
        ("orb_scale_factor", "orb_scale_factor"),
        ("orb_levels", "orb_n_levels"),
        ("orb_fast_threshold", "orb_fast_threshold"),
        ("transit_pattern", "transit_pattern"),
        ("level_calibration_queries", "level_calibration_queries"),
        ("router", "router"),
        ("auto_reach", "auto_reach"),
        ("redundancy", "redundancy"),
    ):
        v = getattr(args, name, None)
        if v is not None:
            over[attr] = v
    if getattr(args, "views", None) is not None:
        over["view_scales"] = parse_view_scales(args.views)
    if getattr(args, "no_rootsift", False):
        over["rootsift"] = False
    if getattr(args, "no_whiten", False):
        over["whiten"] = False
    if getattr(args, "strict", False):
        over["strict"] = True
    if getattr(args, "levels", None):
        over["levels"] = parse_level_names(args.levels)
    if getattr(args, "no_embed_model", False):
        over["embed_model"] = False
    if getattr(args, "no_route_aggregate", False):
        over["route_aggregate"] = False
    return BuildConfig.preset(args.preset, **over)


def write_text_atomic(path: Path, text: str) -> None:
    from vforest.format.atomic import write_atomic

    write_atomic(path, text)


def main(argv: Optional[list[str]] = None) -> int:
    args = _parser().parse_args(argv)
    config = config_from_args(args)
    config.validate()
    check_build_paths(args.images, args.output, metadata_csv=args.metadata, model_path=args.model, report_path=args.report,
                      feature_cache=args.feature_cache, trace_path=args.trace)
    tracer = None
    if args.trace:
        try:
            from vforest.viewer import BuildTracer
        except ImportError as exc:
            raise BuildError(f"--trace needs the viewer extra (pip install 'vforest[viewer]'): {exc}") from None
        tracer = BuildTracer(args.trace, image_root=args.images)
    ok = False  # the trace replaces its target only when the build got through
    try:
        report = build_bundle(
            args.images,
            args.output,
            metadata_csv=args.metadata,
            model_path=args.model,
            config=config,
            progress=not args.quiet,
            tracer=tracer,
            feature_cache=args.feature_cache,
            report_path=args.report,
        )
        ok = True
    finally:
        if tracer is not None:
            tracer.close(success=ok)
    if not args.quiet:
        print(report.summary())
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
