"""How noisy a depth sensor's reading is at a distance: σ(z), and the weight a measurement gets from it.

Axial noise of the common RGB-D sensors grows with the distance, and for structured light and stereo with its
square: a Kinect v1 reads 1.9 mm at 1 m and 1.4 cm at 3 m. A residual of a point at 3 m says 55 times less than
one at 1 m, so everything that weighs depth (ICP, the map's averaging) weighs it by its information 1/σ(z)²
instead of by its count (docs/sensor_tracking.md §Depth noise).

Every model is a quadratic in z (metres), σ(z) = c0 + c1·z + c2·z² (metres), the form each source below
publishes, for a surface facing the camera:

- ``kinect_v1`` (structured light, PrimeSense: Kinect v1, Asus Xtion, Structure Sensor): Nguyen, Izadi and
  Lovell, "Modeling Kinect sensor noise for improved 3D reconstruction and tracking", 3DIMPVT 2012:
  σ(z) = 0.0012 + 0.0019·(z − 0.4)².
- ``time_of_flight`` (Kinect v2 / Azure Kinect class): Fankhauser, Bloesch, Rodriguez, Kaestner, Hutter and
  Siegwart, "Kinect v2 for mobile robot navigation: evaluation and modeling", ICAR 2015, axial noise at normal
  incidence: σ(z) = 0.0015 − 0.0005·z + 0.0003·z².
- ``stereo`` (active stereo, RealSense D400 class): the depth RMS error of a stereo camera is
  z²·s / (f·B) (Intel, "Tuning depth cameras for best performance", 2019), with subpixel accuracy s = 0.08 px,
  baseline B = 50 mm and f = 385 px (a D435's depth stream at 640×480): σ(z) = 0.0005 + 0.0042·z² (the constant
  is the RMS floor at close range).
- ``uniform``: every reading alike (σ = 1 mm): the weighting is off, every point counts the same.
- ``custom``: ``depth_noise.coefficients``.
- ``auto`` (the default): the sequence's calibration file names its sensor (``depth_noise: uniform`` in the bundled
  sample's, whose depth is rendered without noise); the runner resolves it before the run, and where nothing
  does (a `Mapper` fed frames) it is ``kinect_v1``.

`DepthNoise.weight` is σ(z_ref)/σ(z): 1 at ``depth_noise.reference_depth``, so that a threshold in metres (ICP's
Huber) keeps its meaning for points at that depth and scales with the noise elsewhere.
"""

from __future__ import annotations

from dataclasses import dataclass

from ..config import DepthNoiseConfig

# (c0, c1, c2) of σ(z) = c0 + c1 z + c2 z² in metres, z in metres; the sources are in the module docstring.
SENSOR_MODELS: dict[str, tuple[float, float, float]] = {
    "kinect_v1": (0.0012 + 0.0019 * 0.16, -0.0019 * 0.8, 0.0019),  # 0.0012 + 0.0019 (z - 0.4)², expanded
    "time_of_flight": (0.0015, -0.0005, 0.0003),
    "stereo": (0.0005, 0.0, 0.0042),
    "uniform": (0.001, 0.0, 0.0),
}


DEFAULT_MODEL = "kinect_v1"  # what ``auto`` is when no calibration file names the sensor: every shared real sequence's


@dataclass(frozen=True)
class DepthNoise:
    """σ(z) = c0 + c1·z + c2·z² (metres) of one sensor, and weights relative to ``reference_depth``."""

    c0: float
    c1: float
    c2: float
    reference_depth: float = 1.0

    @classmethod
    def from_config(cls, cfg: DepthNoiseConfig) -> "DepthNoise":
        model = DEFAULT_MODEL if cfg.model == "auto" else cfg.model
        c = cfg.coefficients if model == "custom" else SENSOR_MODELS[model]
        return cls(float(c[0]), float(c[1]), float(c[2]), cfg.reference_depth)

    @property
    def uniform(self) -> bool:
        """Does every depth get the same weight (the weighting is a no-op)?"""
        return self.c1 == 0.0 and self.c2 == 0.0

    def sigma(self, z):
        """σ (metres) at depths ``z`` (metres; an array or tensor of any shape, or a float)."""
        return self.c0 + z * (self.c1 + self.c2 * z)

    def weight(self, z):
        """σ(reference_depth) / σ(z): the square root of a reading's information relative to one at the reference
        depth (any shape; the caller masks invalid depth)."""
        return self.sigma(self.reference_depth) / self.sigma(z)

    def information(self, z):
        """``weight(z)²``: how much a reading at ``z`` counts against one at the reference depth."""
        w = self.weight(z)
        return w * w
