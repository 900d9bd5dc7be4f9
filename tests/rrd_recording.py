"""Reading Rerun recordings (.rrd) back in the tests, with Rerun's own ``rerun.chunk.RrdReader``.

(No tests here; test files import these.)  rerun is imported only when a recording is read, so a test
module that imports this helper still collects where the [viewer] extra is not installed.
"""

from __future__ import annotations

from collections import defaultdict

import cv2
import numpy as np


class Recording:
    """entity path -> rows (timeline values, {component column: cell}) via RrdReader."""

    def __init__(self, path):
        from rerun.chunk import RrdReader

        reader = RrdReader(path)
        self.recordings = reader.recordings()
        self.blueprints = reader.blueprints()
        self.rows = defaultdict(list)
        for chunk in reader.stream().to_chunks():
            rb = chunk.to_record_batch()
            cols = {n: _pylist(rb.column(n)) for n in rb.schema.names}
            for i in range(rb.num_rows):
                times = {t: cols[t][i] for t in chunk.timeline_names if t in cols}
                comps = {n: cols[n][i] for n in cols if ":" in n}
                self.rows[chunk.entity_path].append((times, comps))
        self.blueprint_origins = set()
        for store in self.blueprints:
            for chunk in reader.stream(store=store).to_chunks():
                rb = chunk.to_record_batch()
                if "ViewBlueprint:space_origin" in rb.schema.names:
                    for v in rb.column("ViewBlueprint:space_origin").to_pylist():
                        self.blueprint_origins.update(v or [])

    @property
    def entities(self):
        return set(self.rows)

    def values(self, entity, column, timeline="query"):
        out = {}
        for times, comps in self.rows.get("/" + entity, []):
            if comps.get(column) is not None:
                out[times.get(timeline)] = comps[column]
        return out


def _pylist(col):
    import pyarrow as pa

    if pa.types.is_timestamp(col.type) or pa.types.is_duration(col.type):
        col = col.cast(pa.int64())  # nanoseconds; datetime cannot hold them
    return col.to_pylist()


def stage_timings(rec):
    """{query number: {stage: ms}} from the multi-series timings_ms entity."""
    (names,) = [c["SeriesLines:names"] for t, c in rec.rows["/timings_ms"] if not t and "SeriesLines:names" in c]
    return {k: dict(zip(names, v)) for k, v in rec.values("timings_ms", "Scalars:scalars").items()}


def bar(cell):
    (tensor,) = cell
    return np.asarray(tensor["buffer"], dtype=np.float64)


def one(cell):
    (v,) = cell
    return v


def jpeg(cell):
    img = cv2.imdecode(np.frombuffer(bytes(one(cell)), np.uint8), cv2.IMREAD_COLOR)
    assert img is not None
    return img

