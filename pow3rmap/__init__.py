"""pow3rmap: real-time RGB-D SLAM and dense mapping with the Pow3R two-view network.

The package layout follows the paper's pipeline (Fig. 2):

- ``models/``    predictors (``pow3r`` network, ``sensor`` depth, ``oracle``) behind one protocol
- ``tracking/``  front end: projective matching, Sim(3) tracking, keyframe policy, ICP
- ``backend/``   global optimisation: edges, factor graph solve, loop closure, relocalisation
- ``retrieval/`` image retrieval over features or encoder tokens (loop and relocalisation candidates)
- ``mapping/``   the map: keyframe store, voxel cloud, TSDF and export
- ``geometry/``  pure functions: Lie groups, camera model (conventions are written there once)
- ``io/``        dataset readers, image preprocessing, trajectory files
- ``eval/``      trajectory and geometry evaluation, panels
- ``viewer/``    rerun recordings and the live web viewer

The library never configures logging handlers; only the CLI does.
"""

import logging

from .version import __version__

logging.getLogger(__name__).addHandler(logging.NullHandler())

__all__ = ["Mapper", "TrackResult", "__version__"]


def __getattr__(name: str):
    """``pow3rmap.Mapper`` and ``pow3rmap.TrackResult`` (pow3rmap/api.py), imported on first use: ``import pow3rmap``
    itself stays light (no torch, no Open3D)."""
    if name in ("Mapper", "TrackResult"):
        from . import api

        return getattr(api, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
