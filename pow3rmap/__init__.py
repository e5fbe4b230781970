"""pow3rmap: real-time RGB-D SLAM and dense mapping with the Pow3R two-view network.

The package layout follows the paper's pipeline (Fig. 2); docs/design.md §Layout lists every module:

- ``pipeline/``  the one loop (predict → scale → track → keyframe decision → map, the backend on each new
  keyframe), lost frames and relocalisation, revisits, map-only entries, resuming a map
- ``models/``    predictors (``pow3r`` network, ``sensor`` depth, ``oracle``) behind one protocol
- ``tracking/``  front end: projective matching, Sim(3) tracking, keyframe policy, ICP
- ``backend/``   global optimisation: edges, factor graph solve, loop closure, relocalisation, solve schedule,
  the worker thread (``backend.mode: thread``) and the deferred keyframe work (``backend.mode: deferred``)
- ``retrieval/`` image retrieval over features or encoder tokens (loop and relocalisation candidates)
- ``mapping/``   the map: keyframe store, map-only entries spilled to disk, voxel cloud, TSDF and export
- ``geometry/``  pure functions: Lie groups, camera model (conventions are written there once)
- ``io/``        dataset readers and streamed sources, frames read ahead (prefetch), image preprocessing,
  trajectory files
- ``eval/``      trajectory and geometry evaluation, stress cases, panels
- ``viewer/``    rerun recordings and the live web viewer
- ``config/``    typed configuration sections, their rules, the loader and the shipped presets (``presets/``)
- ``tools/``     the benchmarks, run as ``python -m pow3rmap.tools.NAME``
- top level: ``cli`` (the only module that prints), ``runner`` (``pow3rmap run``), ``api`` (``Mapper``),
  ``run_hooks``, ``outputs``, ``types``, ``errors``, ``device``, ``frames``, ``timing``, ``testing``, ``version``

The library never configures logging handlers; only the CLI does.
"""

import logging
import os

from .version import __version__

# OpenMP threads that wait at a barrier spin for 300,000 iterations by default (libgomp, the runtime of the torch
# CPU wheels) before they sleep. On a machine busy with other work that spinning takes the cores the other thread
# of the same barrier needs, and the two-view pipeline slows by several times beside busy processes, while a
# shorter spin costs nothing measurable idle (docs/performance.md, "On a busy machine"). The runtime reads this
# once, when it loads (with torch), so it is set before any torch import; a value the user set wins.
if "GOMP_SPINCOUNT" not in os.environ and "OMP_WAIT_POLICY" not in os.environ:
    os.environ["GOMP_SPINCOUNT"] = "10000"

logging.getLogger(__name__).addHandler(logging.NullHandler())

__all__ = ["Mapper", "TrackResult", "__version__"]


def __getattr__(name: str):
    """``pow3rmap.Mapper`` and ``pow3rmap.TrackResult`` (pow3rmap/api.py), imported on first use: ``import pow3rmap``
    itself stays light (no torch, no Open3D)."""
    if name in ("Mapper", "TrackResult"):
        from . import api

        return getattr(api, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
