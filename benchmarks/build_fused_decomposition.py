"""An experiment, not a build option: the default ORB forest of ie_tower, decomposed on the CNN descriptor and the
local aggregate together instead of the CNN descriptor alone (issue 12).

    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/build_fused_decomposition.py REFERENCE.vfb W K

``vforest build`` clusters the CNN descriptors.  This script runs the same ``build_bundle`` (through
``eval_routing.build``, ORB, the feature cache of ``/tmp/vforest_cache/features_orb_fi``) with one change: the
decomposition's input is ``[unit(cnn), W * unit(aggregate)]`` per image.  The aggregate vectors come from
``REFERENCE.vfb``, an ORB forest of the same gallery (its stored aggregate, matched to the build's images by their
float16 CNN descriptors); the bundle stores the CNN-space mean of each cluster as its centroid, so it is an ordinary
bundle.  Everything after the decomposition (trees, router, redundancy, verification fits) is the build's own code.
Writes ``/tmp/vforest_cache/eval_routing/ie_tower_k{K}_orbfi_fused{W}.vfb``; measured by ``eval_k_choice.py``
(``eval_fused_decomposition.md``).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))


def _unit(x: np.ndarray) -> np.ndarray:
    return x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)


def main(argv=None) -> int:
    import eval_routing
    import vforest.builder.build as build_module
    from vforest.format import open_bundle

    reference, weight, k = (argv if argv is not None else sys.argv[1:])[:3]
    weight, k = float(weight), (int(k) if k != "auto" else "auto")
    with open_bundle(reference) as b:
        ref = np.asarray(b.image_descriptors, np.float16)
        agg = np.asarray(b.routing.aggregate.image_descriptors, np.float32)
    row_of = {r.tobytes(): i for i, r in enumerate(ref)}
    plain = build_module.run_decomposition

    def on_both(x, k, **kw):
        rows = np.array([row_of[r.tobytes()] for r in np.asarray(x, np.float32).astype(np.float16)])
        both = np.hstack([_unit(x), weight * _unit(agg[rows])]).astype(np.float32)
        for key in ("places", "held_out", "auto_reach"):  # the reach sweep routes by its input: fixed k only
            kw.pop(key, None)
        res = plain(both, k, **kw)
        res.decomposition.centroids = np.ascontiguousarray(
            np.stack([x[res.labels == c].mean(axis=0) for c in range(res.decomposition.k)]), np.float32)
        return res

    build_module.run_decomposition = on_both
    from eval_common import model_path

    out, info = eval_routing.build("ie_tower", "given", k, str(model_path("effnet_gem")),
                                   Path("/tmp/vforest_cache/eval_routing"), Path("/tmp/vforest_cache/features_orb_fi"),
                                   tag=f"_orbfi_fused{weight:g}", features="orb", workers=2)
    print(out, info["k"], info["routing"].get("self_check"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
