"""`vforest sweep`: distortion, balance and routing reach of the decomposition over k for the three algorithms.

The paper's Fig. 5: for k = k_min..k_max (step k_step) and each of k-means (random init), k-means++ and
mini-batch k-means, the k-means distortion (inertia, in the final global-descriptor space) and the balance
n / (k * largest cluster).  Writes a PNG (matplotlib, Agg) and a JSON file with the numbers (``--json``,
default: the PNG's name with ``.json``), plus the k that ``--clusters auto`` would pick for each algorithm.
When places are known (``--metadata``), each k also gets the routing self-check of its partition (held-out
gallery frames, CNN descriptor, images router: reach@1 and the images a query searches at the fitted "auto"
rule), and ``--clusters auto`` picks by it, as the build does.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from vforest.format.text import strict_json

from .build import PRESETS, BuildConfig, write_text_atomic
from .decompose import ALGORITHMS, choose_k, sweep
from .errors import BuildError
from .extract import SKIP_KINDS, collect_inputs, extract_all, load_model
from .routing_fit import attach_reach, choose_k_by_reach
from .globaldesc import apply_global_config, learn_global_config
from .report import make_bar, progress_enabled


def global_descriptors(
    images_dir,
    *,
    model_path,
    metadata_csv=None,
    config: Optional[BuildConfig] = None,
    progress: bool = True,
) -> tuple[np.ndarray, list[str], list, list[str], str]:
    """Final (float16-rounded, as in a bundle) global descriptors of the usable images: (X, sources, issues, places,
    routing distance)."""
    config = config or BuildConfig()
    onnx_bytes, model = load_model(Path(model_path))
    inputs = collect_inputs(Path(images_dir), Path(metadata_csv) if metadata_csv else None)
    if not inputs.entries:
        raise BuildError(f"no images to sweep in {images_dir}")
    bar = make_bar(len(inputs.entries), "describe", progress_enabled(progress), unit="img")
    try:
        res = extract_all(
            Path(images_dir), [e.source for e in inputs.entries], config.local_config(), onnx_bytes, Path(model_path), model,
            workers=config.workers, sift=False, progress_bar=bar,
        )
    finally:
        bar.close()
    issues = list(inputs.issues) + [r.issue for r in res if r.issue is not None]
    kept = [r for r in res if r.issue is None or r.issue.kind not in SKIP_KINDS]
    if not kept:
        raise BuildError(f"none of the {len(res)} images could be described")
    raw = np.stack([r.global_raw for r in kept])
    gcfg = learn_global_config(raw, model, config.global_preset, whiten=config.whiten, whiten_dim=config.whiten_dim, shrink=config.whiten_shrink)
    x = apply_global_config(raw, gcfg).astype(np.float16).astype(np.float32)
    return (x, [inputs.entries[r.index].source for r in kept], issues,
            [inputs.entries[r.index].place for r in kept], gcfg.distance)


def run_sweep(x: np.ndarray, ks: Sequence[int], algorithms: Sequence[str] = ALGORITHMS, *, seed: int = 0, balance_floor: float = 0.25,
              progress: bool = True, places: Optional[Sequence[str]] = None, distance: str = "l2",
              held_out_queries: int = 1000) -> dict:
    n = x.shape[0]
    ks = [int(k) for k in ks if 1 <= int(k) <= n]
    if not ks:
        raise BuildError(f"no k in the requested range fits {n} images (k must be <= {n})")
    bar = make_bar(len(ks) * len(algorithms), "sweep", progress_enabled(progress), unit="fit")
    held = None
    if places is not None:
        from .fit_verification import sample_held_out

        held = sample_held_out(places, held_out_queries, seed)
        held = held if len(held) else None
    try:
        points = sweep(x, ks, algorithms, seed=seed, progress=bar, keep_labels=held is not None)
    finally:
        bar.close()
    if held is not None:
        attach_reach(points, x, places, held, distance=distance)
    chosen = {}
    for a in algorithms:
        pts = [p for p in points if p.algorithm == a]
        by_reach = choose_k_by_reach(pts) if held is not None else None
        k, rule = by_reach if by_reach is not None else choose_k(pts, balance_floor=balance_floor)
        chosen[a] = {"k": k, "rule": rule}
    return {"n_images": n, "dim": int(x.shape[1]), "ks": ks, "seed": seed, "points": [p.to_dict() for p in points], "auto_k": chosen}


def plot_sweep(result: dict, png_path: Path, title: str = "") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with_reach = any("reach" in p for p in result["points"])
    fig, axes = plt.subplots(1, 3 if with_reach else 2, figsize=(16.5 if with_reach else 11, 4.2), dpi=110)
    ax1, ax2 = axes[0], axes[1]
    styles = {"kmeans": ("tab:blue", "o"), "kmeans++": ("tab:orange", "s"), "minibatch": ("tab:green", "^")}
    for a in dict.fromkeys(p["algorithm"] for p in result["points"]):
        pts = sorted((p for p in result["points"] if p["algorithm"] == a), key=lambda p: p["k"])
        color, marker = styles.get(a, (None, "."))
        ks = [p["k"] for p in pts]
        ax1.plot(ks, [p["distortion"] for p in pts], marker=marker, ms=3, color=color, label=a)
        ax2.plot(ks, [p["balance"] for p in pts], marker=marker, ms=3, color=color, label=a)
        if with_reach:
            axes[2].plot(ks, [p["reach"].get("reach_at_1", np.nan) for p in pts], marker=marker, ms=3, color=color, label=a)
            share = [p["reach"].get("mean_images_auto", np.nan) / result["n_images"] for p in pts]
            axes[2].plot(ks, share, ls="--", marker=marker, ms=2, color=color, label=f"{a}: share of images searched (auto)")
        ka = result["auto_k"].get(a, {}).get("k")
        if ka is not None:
            ax1.axvline(ka, color=color, ls=":", lw=1)
    ax1.set_xlabel("k (clusters)")
    ax1.set_ylabel("distortion (sum of squared distances)")
    ax1.set_title("distortion vs k (dotted: auto k)")
    ax2.set_xlabel("k (clusters)")
    ax2.set_ylabel("balance  n / (k * largest)")
    ax2.set_ylim(0, 1.05)
    ax2.set_title("balance vs k")
    from matplotlib.ticker import MaxNLocator

    if with_reach:
        axes[2].set_xlabel("k (clusters)")
        axes[2].set_ylim(0, 1.05)
        axes[2].set_title("routing self-check: reach@1 (solid), images searched (dashed)")
    for ax in axes:
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.grid(alpha=0.3)
        ax.legend()
    fig.suptitle(title or f"decomposition sweep: {result['n_images']} images, {result['dim']}-D")
    fig.tight_layout()
    from vforest.format.atomic import atomic_output

    try:
        with atomic_output(png_path) as fh:
            fig.savefig(fh, format="png", metadata={"Software": None})
    finally:
        plt.close(fig)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="vforest sweep", description="Distortion / balance of k-means, k-means++ and mini-batch k-means over k (PNG + JSON).")
    p.add_argument("images", metavar="IMAGES")
    p.add_argument("--model", required=True, metavar="MODEL.onnx")
    p.add_argument("--metadata", metavar="CSV",
                   help="only the images this CSV lists (image,place,...); when a place has two or more images, each k "
                        "also gets its routing reach, plotted, and the auto k is picked by it as --clusters auto does")
    p.add_argument("--preset", choices=PRESETS, default="compact")
    p.add_argument("--no-whiten", action="store_true")
    p.add_argument("--k-min", type=int, default=5)
    p.add_argument("--k-max", type=int, default=50)
    p.add_argument("--k-step", type=int, default=1)
    p.add_argument("--algorithms", default=",".join(ALGORITHMS), help=f"comma list (default {','.join(ALGORITHMS)})")
    p.add_argument("--balance-floor", type=float, default=0.25)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("-o", "--output", required=True, metavar="SWEEP.png")
    p.add_argument("--json", metavar="SWEEP.json", help="default: the PNG path with .json")
    p.add_argument("--quiet", action="store_true")
    return p


def main(argv: Optional[list[str]] = None) -> int:
    args = _parser().parse_args(argv)
    if args.k_min < 1 or args.k_max < args.k_min or args.k_step < 1:
        raise BuildError(f"bad k range: --k-min {args.k_min} --k-max {args.k_max} --k-step {args.k_step}")
    algorithms = [a.strip() for a in args.algorithms.split(",") if a.strip()]
    bad = [a for a in algorithms if a not in ALGORITHMS]
    if bad or not algorithms:
        raise BuildError(f"unknown algorithm(s) {bad}; choose from {', '.join(ALGORITHMS)}")
    from vforest.format.atomic import check_output_path

    out = check_output_path(args.output)
    json_path = check_output_path(args.json if args.json else out.with_suffix(".json"))
    if json_path.resolve() == out.resolve():
        raise BuildError(f"--json {json_path} is the plot's own path")
    if not 0.0 <= args.balance_floor <= 1.0:  # also refuses nan
        raise BuildError(f"--balance-floor must be in 0..1, got {args.balance_floor}")
    over = {"workers": args.workers, "seed": args.seed}
    if args.no_whiten:
        over["whiten"] = False
    config = BuildConfig.preset(args.preset, **over)
    config.validate()
    x, sources, issues, places, distance = global_descriptors(args.images, model_path=args.model, metadata_csv=args.metadata, config=config, progress=not args.quiet)
    ks = list(range(args.k_min, args.k_max + 1, args.k_step))
    with_places = args.metadata is not None and len(set(places)) < len(places)
    result = run_sweep(x, ks, algorithms, seed=args.seed, balance_floor=args.balance_floor, progress=not args.quiet,
                       places=places if with_places else None, distance=distance)
    result["preset"] = args.preset
    result["skipped"] = [i.to_dict() for i in issues if i.kind in SKIP_KINDS]
    plot_sweep(result, out)
    write_text_atomic(json_path, strict_json(result, indent=2) + "\n")
    if not args.quiet:
        for a, v in result["auto_k"].items():
            print(f"{a:<10} auto k = {v['k']:<3} ({v['rule']})")
        print(f"wrote {out} and {json_path}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
