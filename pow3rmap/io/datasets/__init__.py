"""Dataset readers: `open_sequence` turns a sequence folder into a stream of `Frame`s.

The public names are re-exported here: `open_sequence`, `Sequence`, `detect_format`, `FORMATS`, and the
registry API (`DatasetFormat`, `register_format`, `get_format`, `format_names`, `registered_formats`).

Images are read when a frame is asked for (never preloaded); only the file lists, time stamps and
the ground-truth text files are parsed up front. `open_sequence` reads the FIRST frame eagerly so
that a broken dataset fails before any processing starts.

Formats and their marker files
------------------------------
Detection looks at marker files only, never at words in the path. Markers of two formats in one
folder is an error asking for an explicit ``format`` (``--format``). Formats are tested, and listed in
messages, in registration order: tum, 7scenes, 3dmatch, replica, eth3d, icl, folder (`FORMATS`), then any
format registered later (see "Registering a format").

==========  ==========================================================================================
``tum``     ``rgb.txt`` + ``depth.txt`` and no ``calibration.txt``. GT: ``groundtruth.txt``.
``eth3d``   ``rgb.txt`` + ``depth.txt`` + ``calibration.txt`` (``fx fy cx cy`` on one line, depth
            scale 5000). GT: ``groundtruth.txt`` (TUM format).
``7scenes`` ``frame-XXXXXX.color.png`` (+ ``.depth.png`` in mm, 65535 = invalid → 0, and
            ``.pose.txt`` 4×4 T_WC per frame) and no ``camera-intrinsics.txt``.
``3dmatch`` ``camera-intrinsics.txt`` + ``frame-XXXXXX.color.jpg|png`` (+ ``.depth.png`` in mm, 0 or
            65535 = invalid, and ``.pose.txt``): the 3DMatch / tsdf-fusion variant of 7-Scenes, whose
            ``camera-intrinsics.txt`` (the 3×3 K) is the sequence's own calibration.
``replica`` ``results/frameXXXXXX.jpg`` (+ ``results/depthXXXXXX.png``); GT ``traj.txt``, one
            row-major 4×4 camera-to-world matrix (16 numbers) per line (NICE-SLAM layout).
``icl``     ``image/`` or ``color/`` folder + ``depth/`` folder (ICL-NUIM / Open3D / Redwood layout),
            paired by natural-sorted position. GT: ``trajectory.log`` (Open3D .log: per pose a line
            ``i i i+1`` and 4 rows of a camera-to-world 4×4) when present.
``folder``  files ``<key>_rgb.{png,jpg,jpeg}`` and ``<key>_depth.{png,tif,tiff,exr,npy}`` directly in
            the folder, paired by ``<key>`` and natural-sorted by it (``2_rgb`` before ``10_rgb``).
            No GT.
==========  ==========================================================================================

Colour may be JPEG or PNG in every layout. Depth files with an integer type (16-bit PNG) are divided
by the calibration's ``depth_scale``; float files (32-bit TIFF, EXR, ``.npy``) are taken as metres
and must be finite and ≥ 0 (0 = invalid).

TUM / ETH3D association: each rgb stamp is paired with the nearest depth stamp within 0.02 s,
one-to-one, greedily by smallest difference (as TUM's ``associate.py``). The GT pose of a frame is
interpolated at its rgb stamp (translation linearly, rotation by slerp) between the two GT samples
around it, when both lie within 0.02 s of it; frames outside the GT's span (TUM's GT often starts a
few milliseconds after the first image) or in a wider gap get a NaN matrix in `Sequence.gt_poses` and
``pose_gt=None``. Per-frame GT (7-Scenes, 3DMatch, Replica, ICL) is taken as given; frames without an
entry get NaN too.

Time stamps: the dataset's own (TUM, ETH3D). The other layouts have none, so ``index / 30`` (a
nominal 30 fps) is used, ``index`` being the position in the source sequence before stride.

Calibration precedence
----------------------
1. the ``calib`` argument (a YAML file, see `load_calibration_yaml`, or a `Calibration`);
2. ``SEQ/calibration.yaml``;
3. the format's own calibration (`DatasetFormat.calibration`): the dataset's own calibration file (ETH3D
   ``calibration.txt``, depth scale 5000; 3DMatch ``camera-intrinsics.txt``, depth in millimetres), or
4. for TUM sequences, the known Freiburg camera (fr1/fr2/fr3), identified from the recording epoch of
   the sequence's own time stamps (fr1 May 2011, fr2 Sept/Oct 2011, fr3 July 2012). If the folder name
   also says ``freiburgN`` and disagrees, or the stamps fit no epoch, it is an error asking for
   ``--calib``; for 7-Scenes sequences, the dataset's one published depth camera (585, 585, 320, 240,
   depth in mm), with a warning that names the values;
5. otherwise `CalibrationError` naming what was looked for.

Modules
-------
================  =======================================================================================
``registry``      `DatasetFormat`, `register_format`, `detect_format`: the format registry
``sequence``      `open_sequence`, `Sequence`: listing + calibration + lazy frame reading
``calibration``   the calibration precedence above (`resolve_calibration`)
``images``        colour and depth image decoding (depth in metres, 0 = invalid)
``listing``       `FrameFiles`, `Layout` (what a lister returns) and the file-name helpers listers share
``groundtruth``   `GroundTruth`: where a sequence's GT is and how it maps onto the kept frames
``tum``           TUM RGB-D: rgb.txt/depth.txt association, GT interpolation, the fr1/fr2/fr3 cameras
``eth3d``         ETH3D SLAM: TUM's listing + ``calibration.txt``
``seven_scenes``  7-Scenes: per-frame color/depth/pose files, the published depth camera
``threedmatch``   3DMatch: 7-Scenes' layout + ``camera-intrinsics.txt``
``replica``       NICE-SLAM's Replica renderings, ``traj.txt``
``icl``           ICL-NUIM / Open3D / Redwood folders, ``trajectory.log``
``folder``        ``<key>_rgb`` + ``<key>_depth`` files, no GT
``sources``       `StreamSource`, `register_source`, `open_input`: recordings and cameras (not folders)
``realsense``     the ``realsense`` source: RealSense cameras (``realsense://[SERIAL]``) and recordings
``realsense_...`` ``_files``: a recording read without librealsense (claims, truncation, counts);
                  ``_record``: `write_recording`, a sequence folder written as a RealSense recording
``rosbag``        the ``rosbag`` source: ROS 1 bags, ROS 2 bags (``rosbags``, the ``ros`` extra)
================  =======================================================================================

All text files (lists, calibration files, trajectories) are split into lines by `pow3rmap.io.textlines`;
GT files are parsed by `pow3rmap.io.trajectory`.

Registering a format
--------------------
A format is one frozen `DatasetFormat`: its ``name`` (the ``--format`` value), its ``markers`` (in words,
for messages), and four functions: ``has_markers(root)``, ``list_frames(root) -> Layout``,
``ground_truth(root, frames) -> GroundTruth | None`` and, optionally, ``calibration(root, stamps) ->
(Calibration, source)`` (the format's own default, step 3 of the precedence). ``register_format(fmt)``
appends it to the registry; from then on `open_sequence` and `detect_format` know it. The built-in formats
are registered below, in the order given above; a format registered later comes after them in detection
and in messages. `FORMATS` is the tuple of the built-in names; `format_names()` includes later
registrations::

    from pow3rmap.io.datasets import DatasetFormat, register_format

    register_format(DatasetFormat(name="myrig", markers="rig.json", has_markers=..., list_frames=...,
                                  ground_truth=lambda root, frames: None, calibration=None))

The command line's ``--format`` choices are a separate list (`pow3rmap.cli.FORMATS`, which a test keeps
equal to `FORMATS`, so that ``--help`` never imports cv2): a built-in format is
added there too.
"""

from __future__ import annotations

from . import eth3d, folder, icl, realsense, replica, rosbag, seven_scenes, threedmatch, tum
from .calibration import resolve_calibration
from .groundtruth import GroundTruth, GtLoader
from .listing import NOMINAL_FPS, FrameFiles, Layout
from .registry import DatasetFormat, detect_format, format_names, get_format, register_format, registered_formats
from .sequence import Sequence, open_sequence
from .sources import (FrameStream, SourceOptions, StreamSource, claiming_source, open_input, register_source,
                      registered_sources)
from .tum import MAX_STAMP_DIFFERENCE_S

# The built-in formats, in detection order: the order of the single-module reader this package replaced,
# kept so that messages list the formats as before.
for _builtin in (tum.FORMAT, seven_scenes.FORMAT, threedmatch.FORMAT, replica.FORMAT, eth3d.FORMAT, icl.FORMAT,
                 folder.FORMAT):
    register_format(_builtin)
del _builtin
# Sources that are not folders (`sources`), in claiming order. RealSense first: its recordings are ROS bags,
# and it claims a .db3/.bag only when the file holds a RealSense device's topics, leaving any other bag to the
# generic ROS-bag source (pyrealsense2 and rosbags are imported when a file is opened).
register_source(realsense.SOURCE)
register_source(rosbag.SOURCE)

#: Names of the built-in formats, in detection order (`format_names()` also lists formats registered later).
FORMATS: tuple[str, ...] = format_names()

__all__ = [
    "FORMATS",
    "MAX_STAMP_DIFFERENCE_S",
    "NOMINAL_FPS",
    "DatasetFormat",
    "FrameFiles",
    "FrameStream",
    "GroundTruth",
    "GtLoader",
    "Layout",
    "Sequence",
    "SourceOptions",
    "StreamSource",
    "claiming_source",
    "detect_format",
    "format_names",
    "get_format",
    "open_input",
    "open_sequence",
    "register_format",
    "register_source",
    "registered_formats",
    "registered_sources",
    "resolve_calibration",
]
