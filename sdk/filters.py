"""Filtered search: ``Index.query(..., where={"deck": "4"})`` restricts hits to the database
images whose place levels match, as filtered search does in FAISS or a vector database.

A filter maps level names to

* one value, ``{"deck": "4"}``;
* several values, ``{"deck": ["4", "5"]}`` (equally likely);
* a prior probability per value, ``{"deck": {"4": 0.7, "5": 0.3}}`` (e.g. from a barometer); values
  with weight 0 are excluded, the weights also enter the per-level probabilities of the result.

Several keys must all match.  Compiling a filter gives an image mask over the bundle and, per
cluster, whether any image matches (clusters without one are skipped by the search) and the
cluster's slice of the mask: the per-cluster bitmap that filters its posting lists.  Per-value
masks are built once per Index and compiled filters are cached, so a repeated filter costs a dict
look-up.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Optional, Sequence

import numpy as np

from vforest.sdk.hierarchy import PlaceHierarchy, PriorError

_CACHE_FILTERS = 64  # compiled filters kept per Index (a walk reuses a handful)


def _query_error(msg: str) -> Exception:
    from vforest.sdk.index import QueryError  # the runtime's argument error (index imports this module)

    return QueryError(msg)


@dataclass(frozen=True)
class ImageFilter:
    """A compiled ``where=`` filter (read-only)."""

    key: tuple  # canonical form of the filter
    image_mask: np.ndarray  # (n_images,) bool: the images the search may return
    cluster_any: np.ndarray  # (k,) bool: the cluster holds at least one matching image
    level_priors: tuple  # per level: None or (n_values,) prior weights summing to 1
    n_matching: int

    def cluster_bitmap(self, start: int, count: int) -> np.ndarray:
        """The cluster's slice of the mask, indexed by cluster-local image index (a view)."""
        return self.image_mask[start:start + count]


class FilterCompiler:
    """Compiles ``where=`` mappings against one bundle's hierarchy and cluster ranges (thread-safe)."""

    def __init__(self, hierarchy: Optional[PlaceHierarchy], cluster_ranges: Sequence[tuple[int, int]], n_images: int):
        self.hierarchy = hierarchy
        self.n_images = int(n_images)
        self._starts = np.array([s for s, _ in cluster_ranges], np.int64)
        self._counts = np.array([c for _, c in cluster_ranges], np.int64)
        self._value_masks: dict[tuple[int, int], np.ndarray] = {}
        self._cache: "OrderedDict[tuple, ImageFilter]" = OrderedDict()
        self._lock = threading.Lock()

    # -------------------------------------------------------------------- parsing
    def canonical(self, where: Any) -> Optional[tuple]:
        """Validate ``where`` and return its canonical key (None = no filter); raises QueryError."""
        if where is None:
            return None
        if not isinstance(where, Mapping):
            raise _query_error(f"where must be a mapping of level name to value(s), got {type(where).__name__}")
        if not where:
            return None
        ph = self.hierarchy
        if ph is None:
            raise _query_error("where= needs a bundle with place levels (build it with --levels); this bundle has none")
        out = []
        for name in sorted(where, key=str):
            if not isinstance(name, str) or name not in ph.level_names:
                raise _query_error(f"unknown filter key {name!r}; this bundle's levels are: {', '.join(ph.level_names)}")
            lv = ph.level_index(name)
            spec = where[name]
            if isinstance(spec, (str, int)) and not isinstance(spec, bool):
                weights = {str(spec): 1.0}
            elif isinstance(spec, Mapping):
                weights = spec
            elif isinstance(spec, (list, tuple, set, frozenset)):
                if not spec:
                    raise _query_error(f"where[{name!r}] is empty; give at least one value")
                weights = {str(v): 1.0 for v in spec}
            else:
                raise _query_error(f"where[{name!r}] must be a value, a list of values or a mapping value -> prior, "
                                   f"got {type(spec).__name__}")
            try:
                prior = ph.prior_vector(lv, weights, f"where[{name!r}]")
            except PriorError as exc:
                raise _query_error(str(exc)) from None
            out.append((lv, tuple(prior.tolist())))
        return tuple(out)

    # ------------------------------------------------------------------- compiling
    def _value_mask(self, lv: int, k: int) -> np.ndarray:
        m = self._value_masks.get((lv, k))
        if m is None:
            m = self.hierarchy.image_values[:, lv] == k
            m.flags.writeable = False
            self._value_masks[(lv, k)] = m
        return m

    def compile(self, where: Any) -> Optional[ImageFilter]:
        key = self.canonical(where)
        if key is None:
            return None
        with self._lock:
            hit = self._cache.get(key)
            if hit is not None:
                self._cache.move_to_end(key)
                return hit
            mask = np.ones(self.n_images, bool)
            priors: list[Optional[np.ndarray]] = [None] * self.hierarchy.n_levels
            for lv, weights in key:
                level_mask = np.zeros(self.n_images, bool)
                prior = np.asarray(weights, np.float64)
                for k in np.flatnonzero(prior > 0).tolist():
                    level_mask |= self._value_mask(lv, k)
                mask &= level_mask
                priors[lv] = prior
            mask.flags.writeable = False
            if len(self._starts):
                csum = np.concatenate([[0], np.cumsum(mask, dtype=np.int64)])
                per_cluster = csum[self._starts + self._counts] - csum[self._starts]
            else:
                per_cluster = np.zeros(0, np.int64)
            f = ImageFilter(key, mask, per_cluster > 0, tuple(priors), int(mask.sum()))
            self._cache[key] = f
            while len(self._cache) > _CACHE_FILTERS:
                self._cache.popitem(last=False)
            return f


def parse_where_args(items: Sequence[str]) -> dict:
    """CLI ``--where deck=4 --where area=pump room,mess`` -> ``{"deck": "4", "area": ["pump room", "mess"]}``;
    ``deck=4:0.7,5:0.3`` gives priors."""
    out: dict = {}
    for item in items:
        if "=" not in item:
            raise _query_error(f"--where expects LEVEL=VALUE[,VALUE...] or LEVEL=VALUE:P,..., got {item!r}")
        name, _, rhs = item.partition("=")
        name, parts = name.strip(), [p.strip() for p in rhs.split(",") if p.strip()]
        if not name or not parts:
            raise _query_error(f"--where expects LEVEL=VALUE[,VALUE...], got {item!r}")
        if all(":" in p for p in parts):
            pri = {}
            for p in parts:
                v, _, w = p.rpartition(":")
                try:
                    pri[v.strip()] = float(w)
                except ValueError:
                    raise _query_error(f"--where {item!r}: prior {w!r} is not a number") from None
            out[name] = pri
        else:
            out[name] = parts[0] if len(parts) == 1 else parts
    return out
