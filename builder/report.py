"""Stage timing / peak memory bookkeeping and the end-of-build summary."""

from __future__ import annotations

import os
import resource
import sys
import time
from contextlib import contextmanager
from dataclasses import dataclass, field


def _read_status_kb(key: str) -> int | None:
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith(key + ":"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


def _reset_peak_rss() -> bool:
    """Reset the kernel's high-water mark of this process's RSS (Linux >= 4.0)."""
    try:
        with open("/proc/self/clear_refs", "w", encoding="ascii") as fh:
            fh.write("5")
        return True
    except OSError:
        return False


def rss_mb() -> float:
    kb = _read_status_kb("VmRSS")
    return (kb or 0) / 1024.0


@dataclass
class StageTimes:
    """Wall time and peak resident memory of each named stage (this process; workers' own peak separately)."""

    stages: dict = field(default_factory=dict)

    @contextmanager
    def stage(self, name: str):
        can_reset = _reset_peak_rss()
        children0 = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
        t0 = time.perf_counter()
        c0 = time.process_time()
        try:
            yield
        finally:
            wall = time.perf_counter() - t0
            cpu = time.process_time() - c0
            hwm = _read_status_kb("VmHWM") if can_reset else None
            if hwm is None:
                hwm = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
            children1 = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
            rec = {"seconds": round(wall, 3), "cpu_seconds": round(cpu, 3), "peak_rss_mb": round(hwm / 1024.0, 1)}
            if children1 > children0:
                rec["worker_peak_rss_mb"] = round(children1 / 1024.0, 1)
            self.stages[name] = rec


def human_bytes(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if abs(n) < 1024 or unit == "GiB":
            return f"{n:.1f} {unit}" if unit != "B" else f"{int(n)} B"
        n /= 1024.0
    return f"{n:.1f} GiB"


def progress_enabled(progress: bool) -> bool:
    return bool(progress) and hasattr(sys.stderr, "isatty") and sys.stderr.isatty()


def make_bar(total: int, desc: str, enabled: bool, unit: str = "it"):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit=unit, file=sys.stderr, disable=not enabled, leave=False, dynamic_ncols=True)


def env_source_date_epoch() -> int | None:
    """``SOURCE_DATE_EPOCH`` (reproducible-builds.org): None when unset or empty; a value that is not a whole
    number of seconds >= 0 is refused (ignoring it would silently fall back to the files' times)."""
    v = os.environ.get("SOURCE_DATE_EPOCH")
    if v is None or v.strip() == "":
        return None
    from .errors import BuildError

    try:
        t = int(v.strip())
    except ValueError:
        raise BuildError(f"SOURCE_DATE_EPOCH must be a whole number of seconds since 1970, got {v!r}") from None
    if not 0 <= t < 1 << 63:
        raise BuildError(f"SOURCE_DATE_EPOCH must be between 0 and 2^63 - 1 seconds, got {v!r}")
    return t
