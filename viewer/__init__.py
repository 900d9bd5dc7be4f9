"""Rerun traces of vforest queries and builds (optional: needs ``rerun-sdk``, extra ``vforest[viewer]``).

* :class:`QueryTracer` — ``Index.query(image, tracer=QueryTracer("q.rrd"))``; see
  :mod:`vforest.viewer.query_trace` for what is logged and the ``log_query`` signature.
* :class:`BuildTracer` — ``build_bundle(..., tracer=BuildTracer("build.rrd"))``; see
  :mod:`vforest.viewer.build_trace` for the methods the builder calls.
* ``vforest trace BUNDLE IMAGE... -o q.rrd`` and ``vforest view FILE.rrd``:
  :mod:`vforest.viewer.cli`.

The SDK never imports this package; tracing is opt-in.
"""

from ._util import TraceError, quiet_rerun_logs
from .build_trace import BuildTracer
from .query_trace import QueryTracer

__all__ = ["QueryTracer", "BuildTracer", "TraceError", "quiet_rerun_logs"]
