""""auto" visiting with and without verification driving it, against flat BoW, per dataset.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/eval_auto_stop.py ie_tower=FOREST.vfb,FLAT.vfb \
        [ukbench_subset=FOREST.vfb,FLAT.vfb ...]

ie_tower is scored on its given and cross-clip protocols, every other dataset on its given one.

Three runs through ``evaluate_searches`` (``Index.describe`` once per query, then ``Index.search``), interleaved
query by query so the machine's drift hits all alike: the forest as shipped (``stop_confidence=
DEFAULT_STOP_CONFIDENCE``: stop once a verified answer is that confident, go one cluster further while nothing is
verified), the same forest with verification not driving the visit (``stop_confidence=1.0``: the route's own
count), and the flat bundle.  Per run: R@1, coverage at 95 % precision, ECE, clusters visited, reach, and
p50 / mean of the search stage (routing + descent + scoring + merge, stop checks included) and of verification.

Writes ``benchmarks/results/eval_auto_stop.{json,md}`` with the date and the load average.
"""

from __future__ import annotations

import datetime as dt
import json
import os
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
CACHE_BYTES = 256 << 20  # each index keeps all its decoded clusters: the search stage compares search work


def main(argv=None) -> int:
    from eval_routing import data_root
    from vforest.builder.datasets import load_dataset
    from vforest.sdk.query import DEFAULT_STOP_CONFIDENCE

    argv = sys.argv[1:] if argv is None else argv
    if not argv or any("=" not in a or "," not in a for a in argv):
        sys.exit(__doc__)
    started, load0 = dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"), os.getloadavg()
    data = data_root()
    rows = []
    cache: dict = {}
    for item in argv:
        dataset, _, paths = item.partition("=")
        forest, flat = paths.split(",")
        runs = {f"forest, auto, verified (stop at {DEFAULT_STOP_CONFIDENCE:g})": (forest, {}),
                "forest, auto, route only": (forest, {"stop_confidence": 1.0}),
                "flat BoW": (flat, {})}
        for protocol in (("given", "cross-clip") if dataset == "ie_tower" else ("given",)):
            _measure(load_dataset(dataset, data, protocol=protocol), dataset, protocol, runs, cache, rows)
    _write(argv, started, load0, rows)
    return 0


def _measure(ds, dataset: str, protocol: str, runs: dict, cache: dict, rows: list) -> None:
    from vforest.builder.evaluation import evaluate_searches

    outs = evaluate_searches(ds, list(runs.values()), top_k=5, describe_cache=cache, cache_bytes=CACHE_BYTES)
    for name, out in zip(runs, outs):
        lat = out["latency_ms"]
        pc = out["precision_coverage"]
        row = {"dataset": dataset, "protocol": protocol, "run": name, "k": out["bundle"]["n_clusters"],
               "queries": out["n_queries"],
               "recall_at_1": round(100 * out["recall@1"], 1),
               "coverage_at_95": round(100 * pc["coverage_at_precision"]["0.95"], 1), "ece": round(pc["ece"], 3),
               "clusters_visited": round(out["query"]["mean_clusters_visited"], 2),
               "reach": round(100 * out["query"]["reach"], 1)}
        for stage in ("search", "verify"):
            row[f"{stage}_ms_p50"] = round(lat[stage]["p50"], 2)
            row[f"{stage}_ms_mean"] = round(lat[stage]["mean"], 2)
        rows.append(row)
        print(row, flush=True)


def _write(argv, started, load0, rows) -> None:
    out = {"started": started, "finished": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
           "load_start": load0, "load_end": os.getloadavg(), "cpus": os.cpu_count(),
           "command": "python benchmarks/eval_auto_stop.py " + " ".join(argv), "rows": rows}
    res = HERE / "results"
    (res / "eval_auto_stop.json").write_text(json.dumps(out, indent=1) + "\n")
    cols = ["dataset", "protocol", "run", "k", "queries", "recall_at_1", "coverage_at_95", "ece", "clusters_visited", "reach",
            "search_ms_p50", "search_ms_mean", "verify_ms_p50", "verify_ms_mean"]
    lines = ["# \"auto\" visiting driven by verification, or by the route alone (benchmarks/eval_auto_stop.py)", "",
             f"Measured {out['started']} .. {out['finished']} on {out['cpus']} cores; load average "
             f"{[round(x, 2) for x in load0]} at the start, {[round(x, 2) for x in out['load_end']]} at the end. "
             f"Command: `{out['command']}`. Runs interleaved query by query; each query described once. "
             "Search = routing + descent + scoring + merge; the stop's checks add their merge and verify time to "
             "the stopping run's columns.", "",
             "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(str(r[c]) for c in cols) + " |" for r in rows]
    (res / "eval_auto_stop.md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    raise SystemExit(main())
