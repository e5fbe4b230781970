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

__version__ = "0.1.0"

logging.getLogger(__name__).addHandler(logging.NullHandler())
