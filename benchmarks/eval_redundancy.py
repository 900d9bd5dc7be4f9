"""Boundary redundancy (format 1.5): what the fitted guests cost in bytes and buy in reach, R@1 and search time.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/eval_redundancy.py [--reuse] [DATASET ...]

Per dataset (default: ie_tower, ukbench_subset, vprbench_corridor), three bundles of one gallery built by
``eval_routing.build`` with the feature cache: the forest with redundancy as ``vforest build`` fits it by default
(``_kauto_red``), the same forest with none (``redundancy=0``, ``_kauto_r0``; the same k sweep, so the same clusters) and flat BoW (``_k1``).  Reported:

* the build's fitted curve: self-check reach@1 for every candidate number of neighbours, with its guests per image;
* bundle bytes of the two forests, so bytes per guest;
* reach@1 / @2 on the real query sets (``eval_routing.reach_curves``, guests counted where they are hosted);
* R@1, coverage at 95 % precision, clusters visited, reach and the search / verify stage times of the three
  bundles through ``evaluate_searches``, interleaved query by query (``eval_auto_stop._measure``).

Writes ``benchmarks/results/eval_redundancy.{json,md}`` with the date and the load average.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

DATASETS = ("ie_tower", "ukbench_subset", "vprbench_corridor")


def main(argv=None) -> int:
    import eval_auto_stop
    import eval_routing as E
    from vforest.builder.datasets import load_dataset

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    E.add_bundle_arguments(ap)
    ap.add_argument("--reuse", action="store_true", help="reuse bundles already built in --workdir")
    ap.add_argument("--replot", action="store_true", help="only redraw eval_redundancy.png from the results JSON")
    ap.add_argument("datasets", nargs="*", default=list(DATASETS))
    args = ap.parse_args(argv)
    if args.replot:
        plot(json.loads((HERE / "results" / "eval_redundancy.json").read_text()))
        return 0
    E.REUSE = args.reuse
    args.workdir.mkdir(parents=True, exist_ok=True)
    started, load0 = dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"), os.getloadavg()
    fits, reach, rows = {}, {}, []
    describe_cache: dict = {}
    for name in args.datasets:
        red, red_info = E.build(name, "given", "auto", args.model, args.workdir, args.feature_cache, tag="_red")
        k = red_info["k"]
        plain, plain_info = E.build(name, "given", "auto", args.model, args.workdir, args.feature_cache, tag="_r0", redundancy=0)
        flat, _ = E.build(name, "given", 1, args.model, args.workdir, args.feature_cache)
        fit = red_info["routing"].get("redundancy", {})
        guests = int(fit.get("guests", 0))
        extra = os.path.getsize(red) - os.path.getsize(plain)
        fits[name] = {"k": k, "fit": fit, "bytes_redundant": os.path.getsize(red), "bytes_plain": os.path.getsize(plain),
                      "bytes_per_guest": round(extra / guests, 1) if guests else None}
        print(name, json.dumps(fits[name])[:400], flush=True)
        runs = {"forest, fitted redundancy": (red, {}), "forest, no redundancy": (plain, {}), "flat BoW": (flat, {})}
        for protocol in (("given", "cross-clip") if name == "ie_tower" else ("given",)):
            ds = load_dataset(name, E.data_root(), protocol=protocol)
            reach[f"{name} {protocol}"] = {
                tag: E.reach_curves(ds, path, describe_cache).get("images, fused", [])[:2]
                for tag, path in (("fitted redundancy", red), ("no redundancy", plain))}
            print(name, protocol, reach[f"{name} {protocol}"], flush=True)
            eval_auto_stop._measure(ds, name, protocol, runs, describe_cache, rows)
    _write(argv if argv is not None else sys.argv[1:], started, load0, fits, reach, rows)
    return 0


def plot(out: dict) -> None:
    """eval_redundancy.png: per dataset with a curve, self-check reach@1 against guests per image (the build's fit,
    the chosen point marked) and the query sets' reach@1 without and with the fitted guests."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    # a curve at 0 throughout had no held-out frame to measure (single-image places): nothing to draw
    fits = {k: f for k, f in out["fits"].items() if any(c["reach_at_1"] for c in f["fit"].get("curve", []))}
    if not fits:
        return
    fig, axes = plt.subplots(1, len(fits), figsize=(5.5 * len(fits), 4), squeeze=False)
    for ax, (name, f) in zip(axes[0], fits.items()):
        curve = f["fit"]["curve"]
        x = [c["guests_per_image"] for c in curve]
        ax.plot(x, [100 * c["reach_at_1"] for c in curve], "o-", label="self-check (held-out gallery frames)")
        for c in curve:
            ax.annotate(f"m={c['neighbours']}", (c["guests_per_image"], 100 * c["reach_at_1"]), fontsize=8)
        chosen = next((c for c in curve if c["neighbours"] == f["fit"]["neighbours"]), curve[0])
        for key, r in out["reach_at_1_2"].items():
            if key.split(" ", 1)[0] == name and r.get("no redundancy") and r.get("fitted redundancy"):
                ax.plot([0, chosen["guests_per_image"]], [100 * r["no redundancy"][0], 100 * r["fitted redundancy"][0]],
                        "s--", label=f"{key.split(' ', 1)[1]} queries")
        ax.axvline(chosen["guests_per_image"], color="k", ls=":", label=f"fitted: m={chosen['neighbours']}")
        per = f.get("bytes_per_guest")
        ax.set_xlabel("guests per image" + (f" (x {per / 1000:.1f} KB per guest)" if per else ""))
        ax.set_ylabel("reach@1 (%)")
        ax.set_title(f"{name}, k={f['k']}")
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(HERE / "results" / "eval_redundancy.png", dpi=90)
    plt.close(fig)


def _write(argv, started, load0, fits, reach, rows) -> None:
    out = {"started": started, "finished": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
           "load_start": load0, "load_end": os.getloadavg(), "cpus": os.cpu_count(),
           "command": "python benchmarks/eval_redundancy.py " + " ".join(argv), "fits": fits, "reach_at_1_2": reach,
           "rows": rows}
    res = HERE / "results"
    (res / "eval_redundancy.json").write_text(json.dumps(out, indent=1) + "\n")
    lines = ["# Boundary redundancy: bytes, reach, R@1 and search time (benchmarks/eval_redundancy.py)", "",
             f"Measured {out['started']} .. {out['finished']} on {out['cpus']} cores; load average "
             f"{[round(x, 2) for x in load0]} at the start, {[round(x, 2) for x in out['load_end']]} at the end. "
             f"Command: `{out['command']}`.", "",
             "## The build's fitted curve (self-check reach@1 on held-out gallery frames)", "",
             "| dataset | k | neighbours | guests per image | self-check reach@1 | chosen |", "|---|---|---|---|---|---|"]
    for name, f in fits.items():
        fit = f["fit"]
        for c in fit.get("curve", []):
            lines.append(f"| {name} | {f['k']} | {c['neighbours']} | {c['guests_per_image']:.2f} | "
                         f"{100 * c['reach_at_1']:.1f} | {'yes' if c['neighbours'] == fit.get('neighbours') else ''} |")
    lines += ["", "## Bytes", "", "| dataset | forest, no redundancy | forest, fitted | bytes per guest |", "|---|---|---|---|"]
    for name, f in fits.items():
        lines.append(f"| {name} | {f['bytes_plain'] / 1e6:.2f} MB | {f['bytes_redundant'] / 1e6:.2f} MB | "
                     f"{f['bytes_per_guest'] if f['bytes_per_guest'] is not None else '-'} |")
    lines += ["", "## Reach@1 / @2 on the query sets (fused router; guests count where they are hosted)", "",
              "| set | no redundancy | fitted redundancy |", "|---|---|---|"]
    for key, r in reach.items():
        lines.append(f"| {key} | " + " | ".join(" / ".join(f"{100 * x:.1f}" for x in r.get(t, []))
                                                for t in ("no redundancy", "fitted redundancy")) + " |")
    cols = ["dataset", "protocol", "run", "k", "queries", "recall_at_1", "coverage_at_95", "ece", "clusters_visited", "reach",
            "search_ms_p50", "search_ms_mean", "verify_ms_p50", "verify_ms_mean"]
    lines += ["", "## Through the shipped search, interleaved query by query", "",
              "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(str(r[c]) for c in cols) + " |" for r in rows]
    lines += ["", "![reach@1 against guests per image](eval_redundancy.png)"]
    (res / "eval_redundancy.md").write_text("\n".join(lines) + "\n")
    plot(out)


if __name__ == "__main__":
    raise SystemExit(main())
