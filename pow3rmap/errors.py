"""The error funnel: every failure caused by bad user input is a `Pow3rmapError`.

The CLI catches exactly this hierarchy, prints ``pow3rmap: error: <message>`` on one line and exits
with code 2. Messages name the offending file (or flag) and the rule that was broken. Anything else
that escapes is a bug and keeps its traceback.
"""

from __future__ import annotations

from pathlib import Path


class Pow3rmapError(Exception):
    """Base class for user-facing errors (bad input, bad configuration)."""

    exit_code = 2

    def __init__(self, message: str, path: str | Path | None = None):
        self.path = None if path is None else Path(path)
        self.rule = message
        super().__init__(f"{self.path}: {message}" if self.path is not None else message)


class DatasetError(Pow3rmapError):
    """A sequence folder that cannot be read: missing, empty, malformed or inconsistent."""


class ImageReadError(DatasetError):
    """An image file that is missing, corrupt or of the wrong size/type."""


class DepthError(DatasetError):
    """A depth image with invalid content (NaN, negative values, wrong size)."""


class TimestampError(DatasetError):
    """A timestamp or index file that cannot be parsed or associated."""


class FormatError(DatasetError):
    """An unknown dataset format, or one that cannot be detected from marker files."""


class CalibrationError(Pow3rmapError):
    """Missing or malformed camera calibration."""


class ConfigError(Pow3rmapError):
    """Unknown configuration key, wrong value type, or unreadable configuration file."""


class TrajectoryError(Pow3rmapError):
    """A trajectory file that cannot be parsed, or trajectories that cannot be associated."""


class DeviceError(Pow3rmapError):
    """A requested compute device that is not available."""


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread by the CLI's signal handler: a run stops as on Ctrl-C (the outputs of
    the processed frames are written) and the process exits with 143 (128 + SIGTERM), as schedulers expect."""

    exit_code = 143
