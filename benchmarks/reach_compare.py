"""reach@1..3 of every router over ie_tower's queries (given and cross-clip), for several forests of one gallery.

    .venv/bin/python benchmarks/reach_compare.py NAME=BUNDLE.vfb [NAME=BUNDLE.vfb ...] [--out-name reach_compare]

Uses :func:`eval_routing.reach_curves` (the SDK's routing functions; cross-clip masks the query's own video).
Writes ``benchmarks/results/{out-name}.{json,md}`` with the date and the load average.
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


def main(argv=None) -> int:
    import eval_routing as E
    from vforest.builder.datasets import load_dataset

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("bundles", nargs="+", help="NAME=PATH")
    ap.add_argument("--out-name", default="reach_compare")
    args = ap.parse_args(argv)
    argv, out_name = args.bundles, args.out_name
    started, load0 = dt.datetime.now().isoformat(timespec="seconds"), os.getloadavg()[0]
    data = os.environ.get("VFOREST_DATA", str(HERE.parent.parent / "shared" / "datasets"))
    cache: dict = {}
    rows = {}
    for protocol in ("given", "cross-clip"):
        ds = load_dataset("ie_tower", data, protocol=protocol)
        for item in argv:
            name, _, path = item.partition("=")
            rows[f"{name} {protocol}"] = {r: v[:3] for r, v in E.reach_curves(ds, path, cache).items()}
            print(name, protocol, {r: [round(x, 3) for x in v] for r, v in rows[f"{name} {protocol}"].items()}, flush=True)
    out = {"started": started, "load_start": load0, "load_end": os.getloadavg()[0], "cpus": os.cpu_count(),
           "command": "python benchmarks/reach_compare.py " + " ".join(argv) + (f" --out-name {out_name}" if out_name != "reach_compare" else ""), "reach_at_1_2_3": rows}
    (HERE / "results" / f"{out_name}.json").write_text(json.dumps(out, indent=1) + "\n")
    lines = ["# reach@1 / @2 / @3 per router, ie_tower queries (given: 504, cross-clip: 260)", "",
             f"Measured {started}, load average {load0:.1f} at the start. Command: `{out['command']}`", "",
             "| forest, protocol | " + " | ".join(next(iter(rows.values()))) + " |",
             "|---|" + "---|" * len(next(iter(rows.values())))]
    for key, r in rows.items():
        lines.append(f"| {key} | " + " | ".join(" / ".join(f"{100 * x:.1f}" for x in v) for v in r.values()) + " |")
    (HERE / "results" / f"{out_name}.md").write_text("\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
