"""Reading the format 1.2 routing table: the router, its local aggregate (VLAD) and the auto-visit parameters.

Kept apart from :mod:`vforest.format.reader`, like :mod:`vforest.format.geometry_reader`: these functions
use the reader's checked accessors (``_table``, ``_declared``, ``array``) and so inherit its bounds checks,
CRC checks and bomb-safe decoding.  :func:`check_routing_at_open` reads metadata only (open stays O(1));
:func:`read_routing` decodes the sections on first use, each shape checked against the section table first.
"""

from __future__ import annotations

import json
from typing import TYPE_CHECKING, Any, Optional

import numpy as np

from . import validate as V
from .errors import CorruptBundleError
from .model import LocalAggregate, Routing

if TYPE_CHECKING:  # pragma: no cover
    from .reader import Bundle

#: LocalAggregate section fields, in aggregate_layout order.
_SECTIONS = {"codebook": "CodebookSection", "projection_mean": "ProjectionMeanSection", "projection": "ProjectionSection",
             "image_descriptors": "ImageDescriptorsSection"}


def _aggregate_sizes(b: "Bundle", a: Any) -> tuple[str, int, int, int]:
    return b._text(a.Kind(), "routing.aggregate.kind"), int(a.NWords()), int(a.InputDim()), int(a.Dim())


def check_routing_at_open(b: "Bundle") -> None:
    """SPEC.md §8.1 for the routing table: router, auto-visit bounds, aggregate sizes and section shapes."""
    r = b._fb.Routing()
    if r is None:
        return
    raw = r.SelfCheckJson()
    b._fail("routing", V.check_routing(b._text(r.Router(), "routing.router"), int(r.AutoImages()), int(r.AutoMaxVisit()),
                                       len(raw or b""), b.n_clusters))
    b._text(raw, "routing.self_check_json")
    a = r.Aggregate()
    if a is None:
        return
    lc = b.local_config
    kind, n_words, input_dim, dim = _aggregate_sizes(b, a)
    b._fail("routing.aggregate", V.check_aggregate(kind, n_words, input_dim, dim,
                                                   V.aggregate_input_dim(lc.descriptor_layout, lc.descriptor_dim)))
    for name, (dt, shape) in V.aggregate_layout(n_words, input_dim, dim, b.n_images).items():
        b._declared(getattr(a, _SECTIONS[name])(), f"routing.aggregate.{name}", dt, shape)


def _self_check(b: "Bundle", raw: Optional[bytes]) -> str:
    text = b._text(raw, "routing.self_check_json") or "{}"
    try:
        ok = isinstance(json.loads(text), dict)
    except ValueError:
        ok = False
    if not ok:
        raise CorruptBundleError(f"{b.path}: routing.self_check_json: not a JSON object")
    return text


def _aggregate(b: "Bundle", a: Any) -> LocalAggregate:
    kind, n_words, input_dim, dim = _aggregate_sizes(b, a)
    arrays = {}
    for name, (dt, shape) in V.aggregate_layout(n_words, input_dim, dim, b.n_images).items():
        where = f"routing.aggregate.{name}"
        sec = b._declared(getattr(a, _SECTIONS[name])(), where, dt, shape)  # before a byte is decoded
        arr = b.array(sec.index, where, dtype=dt, ndim=len(shape))
        if arr.shape != shape:
            raise CorruptBundleError(f"{b.path}: {where}: shape {arr.shape}, expected {shape}")
        if name == "projection":  # stored float16, used as float32 (checked after the conversion: cheaper)
            arr = arr.astype(np.float32)
            arr.flags.writeable = False
        b._fail(where, V.check_finite(name, arr))
        arrays[name] = arr
    return LocalAggregate(kind, arrays["codebook"], arrays["projection_mean"], arrays["projection"], arrays["image_descriptors"])


def read_routing(b: "Bundle") -> Optional[Routing]:
    """The routing table with its aggregate decoded and checked (content checks of SPEC.md §8.2), or None."""
    r = b._fb.Routing()
    if r is None:
        return None
    a = r.Aggregate()
    return Routing(
        router=b._text(r.Router(), "routing.router"),
        aggregate=_aggregate(b, a) if a is not None else None,
        auto_images=int(r.AutoImages()),
        auto_max_visit=int(r.AutoMaxVisit()),
        self_check_json=_self_check(b, r.SelfCheckJson()),
    )
