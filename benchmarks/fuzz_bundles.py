"""Long structure-aware fuzz run over bundles (format/fuzz.py); results in benchmarks/results/fuzz_bundles.{md,json}.

    nice -n 10 .venv/bin/python benchmarks/fuzz_bundles.py --cases 100000 --workers 1 [--seeds k2o]

Each case: a seed bundle mutated with checksums recomputed, run through Index.open + two queries
and, when accepted, inspect's full verify, in a child under a 4 GiB address-space limit with a
per-case timeout.  Counts crashes, hangs, tracebacks (foreign exceptions), cases over 512 MB
peak RSS, and accepted bundles that inspect refuses.  Results are rewritten every
``--flush`` cases, so a run stopped early still reports the cases it did (``--minutes`` stops it
on purpose).  ``--first-case`` continues a run.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import time
from pathlib import Path

from vforest.format.fuzz import run_fuzz

HERE = Path(__file__).resolve().parent


def _git_commit() -> str:
    import subprocess

    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=HERE, capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def write_results(out: Path, meta: dict, report, findings: list) -> None:
    data = dict(meta)
    data.update(
        cases=report.cases,
        counts=report.counts,
        crashes=report.counts.get("crash", 0),
        hangs=report.counts.get("hang", 0),
        tracebacks=report.counts.get("foreign", 0),
        over_rss_mb=meta["rss_limit_mb"],
        cases_over_rss=len(report.over_rss),
        accepted_but_inspect_refuses=report.counts.get("inspect_refuses", 0),
        changed_answers_after_neutral_mutation=report.counts.get("changed", 0),
        refused_by_other_project_errors=report.refused_project_types,
        max_case_peak_rss_mb=report.max_peak_mb,
        child_baseline_rss_mb=report.baseline_peak_mb,
        max_case_ms=report.max_case_ms,
        mutations=report.mutations,
        seeds=report.seeds,
        findings=findings[:50],
        over_rss_cases=report.over_rss[:20],
        load_end=list(os.getloadavg()),
        finished=dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
        elapsed_s=round(time.time() - meta["_t0"], 1),
    )
    data.pop("_t0", None)
    out.with_suffix(".json").write_text(json.dumps(data, indent=1, sort_keys=True) + "\n")
    c = report.counts
    lines = [
        "# Bundle fuzzing (structure-aware, checksums recomputed)",
        "",
        f"- started {data['started']}, finished {data['finished']} ({data['elapsed_s']} s); "
        f"load average at start {data['load_start']}, at end {[round(x, 2) for x in data['load_end']]} (2 cores shared with other jobs)",
        f"- command: `{data['command']}` at commit {data['git_commit']}",
        f"- cases {data['first_case']} .. {data['first_case'] + report.cases - 1} (master seed {data['master_seed']}): **{report.cases}** run"
        + ("" if report.cases >= data["requested_cases"] else f" of {data['requested_cases']} requested (stopped early: {data.get('stopped', 'deadline')})"),
        f"- child limits: RLIMIT_AS {data['limit_bytes'] >> 20} MiB, {data['timeout_s']} s per case",
        "",
        "| measure | count |",
        "|---|---:|",
        f"| crashes | {data['crashes']} |",
        f"| hangs (over {data['timeout_s']} s) | {data['hangs']} |",
        f"| tracebacks (exceptions outside the project's errors) | {data['tracebacks']} |",
        f"| cases over {data['rss_limit_mb']:.0f} MB peak RSS | {data['cases_over_rss']} |",
        f"| accepted but `inspect` refuses | {data['accepted_but_inspect_refuses']} |",
        f"| answers changed by a mutation that must not change them | {data['changed_answers_after_neutral_mutation']} |",
        f"| accepted | {c.get('accepted', 0)} |",
        f"| refused with a BundleError | {c.get('refused', 0)} |",
        f"| refused with another vforest ValueError | {c.get('refused_project', 0)} {data['refused_by_other_project_errors'] or ''} |",
        "",
        f"Peak RSS of one case (per-case high-water mark, includes the child's {data['child_baseline_rss_mb']:.0f} MB of "
        f"onnxruntime/OpenCV/numpy): max {data['max_case_peak_rss_mb']:.0f} MB.  Slowest case {data['max_case_ms']:.0f} ms.",
        "",
        "Outcomes per mutator (a case applies 1-3 mutators):",
        "",
        "| mutator | outcomes |",
        "|---|---|",
    ]
    lines += [f"| {k} | {json.dumps(v, sort_keys=True)} |" for k, v in sorted(report.mutations.items())]
    lines += ["", "Outcomes per seed bundle (format/fuzz.py SEED_SPECS):", "", "| seed | outcomes |", "|---|---|"]
    lines += [f"| {k} | {json.dumps(v, sort_keys=True)} |" for k, v in sorted(report.seeds.items())]
    if findings:
        lines += ["", "Findings (first 20):", ""] + [f"- case {f.get('case')}: {f.get('outcome')}: {f.get('mutation', '')[:160]} -> {f.get('message', '')[:200]}" for f in findings[:20]]
    out.with_suffix(".md").write_text("\n".join(lines) + "\n")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cases", type=int, default=100_000)
    ap.add_argument("--first-case", type=int, default=0)
    ap.add_argument("--master-seed", type=int, default=13)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--batch", type=int, default=500, help="cases per child process")
    ap.add_argument("--flush", type=int, default=1000, help="rewrite the results every N cases")
    ap.add_argument("--minutes", type=float, default=None, help="stop after this long (results say so)")
    ap.add_argument("--timeout", type=float, default=30.0)
    ap.add_argument("--workdir", type=Path, default=Path("/tmp/vforest_cache/fuzz_bundles"))
    ap.add_argument("--out", type=Path, default=HERE / "results" / "fuzz_bundles")
    ap.add_argument("--seeds", default=None, help="comma-separated seed bundles to mutate (default: all of SEED_SPECS)")
    args = ap.parse_args()
    seed_names = tuple(x for x in args.seeds.split(",") if x) if args.seeds else None
    meta = {
        "started": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"), "_t0": time.time(),
        "load_start": [round(x, 2) for x in os.getloadavg()], "command": "python benchmarks/fuzz_bundles.py " + " ".join(
            f"--{k.replace('_', '-')} {v}" for k, v in vars(args).items() if k not in ("workdir", "out") and v is not None),
        "master_seed": args.master_seed, "first_case": args.first_case, "requested_cases": args.cases,
        "limit_bytes": 4 << 30, "timeout_s": args.timeout, "rss_limit_mb": 512.0,
        "git_commit": _git_commit(),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    deadline = time.time() + args.minutes * 60 if args.minutes else None
    from vforest.format.fuzz import FuzzReport

    total = FuzzReport()
    findings: list = []
    done = 0
    while done < args.cases:
        if deadline is not None and time.time() >= deadline:
            meta["stopped"] = f"--minutes {args.minutes} reached"
            break
        n = min(args.flush, args.cases - done)
        part = run_fuzz(n, workdir=args.workdir, master_seed=args.master_seed, first_case=args.first_case + done, batch=args.batch,
                        workers=args.workers, timeout_s=args.timeout, limit_bytes=meta["limit_bytes"], rss_limit_mb=meta["rss_limit_mb"],
                        seed_names=seed_names)
        for k, v in part.counts.items():
            total.counts[k] = total.counts.get(k, 0) + v
        for into, part_counts in ((total.mutations, part.mutations), (total.seeds, part.seeds)):
            for k, v in part_counts.items():
                for o, m in v.items():
                    into.setdefault(k, {})[o] = into.setdefault(k, {}).get(o, 0) + m
        for k, v in part.refused_project_types.items():
            total.refused_project_types[k] = total.refused_project_types.get(k, 0) + v
        total.cases += part.cases
        total.over_rss += part.over_rss
        total.max_peak_mb = max(total.max_peak_mb, part.max_peak_mb)
        total.max_case_ms = max(total.max_case_ms, part.max_case_ms)
        total.baseline_peak_mb = max(total.baseline_peak_mb, part.baseline_peak_mb)
        findings += part.findings
        done += n
        write_results(args.out, meta, total, findings)
        print(f"{done} cases: {total.counts} max peak {total.max_peak_mb:.0f} MB", flush=True)
    write_results(args.out, meta, total, findings)


if __name__ == "__main__":
    main()
