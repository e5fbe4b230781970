"""The SLAM pipeline: ``step(frame)`` follows the paper's Fig. 2.

    predict  → the front end's prediction for the frame (a two-view pass, or the sensor depth pyramid)
    scale    → the scale site (paper Eq. 1; identity for the sensor front end, whose depth is metric)
    track    → frame → current keyframe (Sim(3) from matched pointmaps, or ICP for the sensor)
    decide   → does the frame become a keyframe? (ω_k, or the ICP overlap)
    map      → add the keyframe, or fuse the pass into the current one
    backend  → on a new keyframe: consecutive and loop edges, the global solve (`pow3rmap.backend`);
               on a lost frame: relocalisation against the keyframe database

One process; with the sensor front end on a CPU the backend's keyframe work runs on one background thread while the
next frames are tracked, joined at the next keyframe, a lost frame and the end (``backend.mode: deferred``,
deterministic); ``thread`` runs only the solves there, landing when they finish.
The pipeline holds no global state. `Pipeline.run` is the loop (the runner, the evaluation panel's runs
and library users all use it): it applies the skip policy (`Pipeline.process`) and calls `step` per
frame; a caller may also feed frames to `step` one at a time.

Every frame's pose is stored relative to a keyframe (`StepResult.reference`, ``T_ref``), so backend
corrections and loop closures move all frames: `Pipeline.poses` recomposes them.

The loop is `loop.Pipeline`. Its stages are its own methods; what they share is two records, where tracking
stands (`state.TrackingState`) and the counts (`state.PipelineStats`), and the map's side, the keyframes' current
poses and new keyframes (`map_stage`). The policies the loop calls are objects given those in their constructor:
lost frames and relocalisation (`lost`), revisits that reuse keyframes (`revisit`), map-only entries
(`map_entries`) and a resumed map's first frames (`resume`, which also loads that map). Beside them: the frame
statuses and marks (`status`), what a step reports and hands the backend (`results`), the hybrid mode's ICP
frames (`icp_frames`), the motion prior (`motion`), the map's point count (`map_points`) and the frame marks
(`marks`). summary.json is put together in one place, `pow3rmap.runner.run_summary`.
"""

from .loop import MIN_VALID_DEPTH_PIXELS, FrameSource, Pipeline, check_ground_truth
from .results import AddedKeyframe, FrameOutcome, StepResult
from .resume import ResumeError
from .status import (FRAME_MARKS, INIT, LOST, MARK_DISCONNECTED, MARK_LOST, MARK_UNVERIFIED, NO_GT, RELOCALISED,
                     SKIPPED, TRACKED, FrameMark, FrameStatus)

__all__ = ["FRAME_MARKS", "INIT", "LOST", "MARK_DISCONNECTED", "MARK_LOST", "MARK_UNVERIFIED", "MIN_VALID_DEPTH_PIXELS",
           "NO_GT", "RELOCALISED", "SKIPPED", "TRACKED", "AddedKeyframe", "FrameMark", "FrameOutcome", "FrameSource",
           "FrameStatus", "Pipeline", "ResumeError", "StepResult", "check_ground_truth"]
