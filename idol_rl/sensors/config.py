"""Sensor and target settings: the LiDAR, the front camera and the BEV semantic maps.

Defaults are the paper's sizes (NAVSIM's TransFuser feature and target builders):
LiDAR histogram 256 x 256 (x, y in [-32, 32] m at 4 px/m), camera 256 x 1024 (three
stitched front views), BEV semantic map 128 x 256 at 0.25 m/px over x in [0, 32] m and
y in [-32, 32] m. ``configs/features.yaml`` sets every field.

Image axis convention, identical for the LiDAR histogram and the BEV maps (it is the one
idol_rl.modules.config.GeometryConfig assumes): **row i runs along x (forward), ascending
from the grid's x minimum; column j runs along y (left), ascending from its y minimum.**
Pixel (i, j) covers x in [x_min + i r, x_min + (i + 1) r) and y in [y_min + j r,
y_min + (j + 1) r), r the resolution in metres per pixel. So in the LiDAR image the ego sits
at the centre, ego-forward is the last rows and ego-left the last columns; in the BEV map
the ego is in row 0 (x = 0), straight ahead is row H - 1, ego-left is column W - 1.
The camera image is an ordinary picture: row 0 is the top, column 0 the left edge.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from idol_rl.data.keys import EGO_REAR_AXLE_TO_CENTER, ObjectClass


class SensorConfigError(ValueError):
    """A sensor setting is out of range; the message names the field."""


def _require(ok: bool, message: str) -> None:
    if not ok:
        raise SensorConfigError(message)


@dataclass(frozen=True)
class LidarConfig:
    """Simulated roof LiDAR and its TransFuser BEV histogram.

    The sensor casts one ray per (elevation, azimuth) pair from ``position`` (rear-axle
    frame, metres) against object boxes (extruded from the ground to their height), the
    ground plane and a kerb wall of ``kerb_height`` along the drivable-area boundary; the
    nearest hit within ``max_range_m`` is the return (occlusion).
    """

    position: tuple[float, float, float] = (EGO_REAR_AXLE_TO_CENTER, 0.0, 1.9)  #: sensor origin (x, y, z), m
    azimuth_resolution_deg: float = 0.25  #: horizontal step between rays, over 360 deg
    elevation_min_deg: float = -25.0  #: lowest beam (negative: below the horizon)
    elevation_max_deg: float = 5.0  #: highest beam
    num_beams: int = 64  #: beams evenly spaced from the lowest to the highest elevation
    elevation_angles_deg: tuple[float, ...] | None = None  #: explicit beam elevations (replace the even spread)
    max_range_m: float = 80.0  #: returns farther than this (3-D distance) are dropped
    kerb_height_m: float = 0.3  #: height of the kerb wall along the drivable-area boundary
    range_m: float = 32.0  #: histogram covers x in center_x_m +- range_m, y in [-range_m, range_m]
    center_x_m: float = 0.0  #: x of the histogram's centre (NAVSIM 0); > 0 sees farther ahead and less behind
    pixels_per_m: float = 4.0  #: histogram resolution (paper 4 -> 256 x 256)
    min_height_m: float = 0.2  #: only points above this height are counted (ground removal)
    max_count: int = 5  #: counts are clipped at this value, then divided by it

    def validate(self) -> LidarConfig:
        _require(len(self.position) == 3 and self.position[2] > 0, f"lidar.position must be (x, y, z > 0), got {self.position}")
        _require(0 < self.azimuth_resolution_deg <= 10, f"lidar.azimuth_resolution_deg must be in (0, 10], got {self.azimuth_resolution_deg}")
        _require(-90 < self.elevation_min_deg < self.elevation_max_deg < 90,
                 f"lidar elevations must satisfy -90 < min < max < 90, got [{self.elevation_min_deg}, {self.elevation_max_deg}]")
        _require(self.num_beams >= 1, f"lidar.num_beams must be >= 1, got {self.num_beams}")
        if self.elevation_angles_deg is not None:
            _require(len(self.elevation_angles_deg) >= 1 and all(-90 < e < 90 for e in self.elevation_angles_deg),
                     f"lidar.elevation_angles_deg must list angles in (-90, 90), got {self.elevation_angles_deg}")
        _require(self.max_range_m > 0, f"lidar.max_range_m must be positive, got {self.max_range_m}")
        _require(self.kerb_height_m >= 0, f"lidar.kerb_height_m must be >= 0, got {self.kerb_height_m}")
        _require(self.range_m > 0 and self.pixels_per_m > 0, f"lidar.range_m and lidar.pixels_per_m must be positive, got {self.range_m}, {self.pixels_per_m}")
        _require(abs(self.center_x_m) < self.range_m,
                 f"lidar.center_x_m={self.center_x_m} must lie within +-range_m={self.range_m} (the ego must be on the grid)")
        side = 2 * self.range_m * self.pixels_per_m
        _require(abs(side - round(side)) < 1e-6, f"lidar: 2 * range_m * pixels_per_m = {side} must be a whole number of pixels")
        _require(self.max_count >= 1, f"lidar.max_count must be >= 1, got {self.max_count}")
        return self

    @property
    def size(self) -> tuple[int, int]:
        """[H, W] of the histogram."""
        side = int(round(2 * self.range_m * self.pixels_per_m))
        return side, side

    @property
    def num_azimuths(self) -> int:
        return int(round(360.0 / self.azimuth_resolution_deg))


@dataclass(frozen=True)
class CameraConfig:
    """Front camera: ``num_views`` pinhole views side by side, like NAVSIM's stitched
    left-front, front and right-front cameras. The views share ``position`` (rear-axle
    frame, metres); view v covers columns round(v W / n) .. round((v + 1) W / n) - 1 and
    ``horizontal_fov_deg / num_views`` of azimuth with square pixels, and looks at yaw
    ((n - 1) / 2 - v) * fov / n (the leftmost view in the image looks left).
    """

    size: tuple[int, int] = (256, 1024)  #: [H, W] of the stitched image (paper 256 x 1024)
    horizontal_fov_deg: float = 150.0  #: total horizontal field of view of the stitched views
    num_views: int = 3  #: pinhole views stitched side by side (W must be divisible by it)
    position: tuple[float, float, float] = (1.5, 0.0, 1.6)  #: camera centre (x, y, z), m
    pitch_deg: float = 0.0  #: downward tilt of every view
    max_distance_m: float = 120.0  #: nothing is drawn beyond this distance (sky / haze)
    fog_distance_m: float = 60.0  #: colours fade toward the haze colour with exp(-d / this)
    map_resolution_m: float = 0.1  #: resolution of the ground raster the road is read from
    marking_width_m: float = 0.15  #: painted width of lane-edge markings

    def validate(self) -> CameraConfig:
        h, w = self.size
        _require(h >= 4 and w >= 4, f"camera.size must be at least [4, 4], got {list(self.size)}")
        _require(1 <= self.num_views <= w // 2, f"camera.num_views={self.num_views} must be in 1..size[1] / 2 = {w // 2}")
        per_view = self.horizontal_fov_deg / self.num_views
        _require(0 < per_view < 170, f"camera.horizontal_fov_deg / num_views must be in (0, 170) deg, got {per_view}")
        _require(len(self.position) == 3 and self.position[2] > 0, f"camera.position must be (x, y, z > 0), got {self.position}")
        _require(-60 < self.pitch_deg < 60, f"camera.pitch_deg must be in (-60, 60), got {self.pitch_deg}")
        _require(self.max_distance_m > 0 and self.fog_distance_m > 0, "camera.max_distance_m and camera.fog_distance_m must be positive")
        _require(self.map_resolution_m > 0 and self.marking_width_m > 0, "camera.map_resolution_m and camera.marking_width_m must be positive")
        return self

    def view_columns(self) -> list[tuple[int, int]]:
        """[start, stop) columns of each view in the stitched image."""
        w, n = self.size[1], self.num_views
        return [(round(v * w / n), round((v + 1) * w / n)) for v in range(n)]


#: BEV class of each idol_rl.data.ObjectClass (MODEL_AND_LOSSES.md step 8): NAVSIM draws
#: vehicles as 5, pedestrians as 6 and cones, barriers, construction signs and generic objects
#: as static (4). NAVSIM leaves bicycles out; we draw them as vehicles (5) so that the target
#: never hides an agent the scorer can collide with.
DEFAULT_OBJECT_CLASSES: tuple[int, ...] = tuple(
    {ObjectClass.VEHICLE: 5, ObjectClass.PEDESTRIAN: 6, ObjectClass.BICYCLE: 5}.get(c, 4) for c in ObjectClass
)


@dataclass(frozen=True)
class BEVConfig:
    """BEV semantic targets (classes 0..7 of idol_rl.data.keys.NUM_BEV_CLASSES).

    Road (1) is the drivable area of the map contract (lane corridors and area polygons).
    Our map has no sidewalks: walkway (2) is defined as the band of ``walkway_width_m``
    just outside the drivable-area boundary. Centrelines (3) of lanes and connectors are
    drawn ``centerline_width_m`` wide. Objects take the class of ``object_classes``;
    the ego box is 7. Later classes are painted over earlier ones (NAVSIM's order).
    """

    x_range_m: tuple[float, float] = (0.0, 32.0)  #: rows cover x in [min, max) (forward)
    y_range_m: tuple[float, float] = (-32.0, 32.0)  #: columns cover y in [min, max) (left)
    resolution_m: float = 0.25  #: metres per pixel (paper 0.25 -> 128 x 256)
    walkway_width_m: float = 3.0  #: width of the walkway band outside the drivable area
    centerline_width_m: float = 0.5  #: painted width of centrelines (NAVSIM: 2 px at 0.25 m)
    future_steps: int = 4  #: U future maps, state u at t = u * 4 s / U (world_model.steps)
    object_classes: tuple[int, ...] = field(default=DEFAULT_OBJECT_CLASSES)  #: BEV class per ObjectClass

    def validate(self) -> BEVConfig:
        for name, (lo, hi) in (("x_range_m", self.x_range_m), ("y_range_m", self.y_range_m)):
            _require(lo < hi, f"bev.{name} must be [min, max] with min < max, got {[lo, hi]}")
            n = (hi - lo) / self.resolution_m if self.resolution_m > 0 else float("nan")
            _require(self.resolution_m > 0 and abs(n - round(n)) < 1e-6, f"bev.{name} span {hi - lo} m must be a whole number of {self.resolution_m} m pixels")
        _require(self.walkway_width_m >= 0 and self.centerline_width_m >= 0, "bev.walkway_width_m and bev.centerline_width_m must be >= 0")
        _require(self.future_steps >= 1 and 8 % self.future_steps == 0, f"bev.future_steps={self.future_steps} must divide the 8 plan poses (1, 2, 4 or 8)")
        _require(len(self.object_classes) == len(ObjectClass) and all(0 <= c <= 7 for c in self.object_classes),
                 f"bev.object_classes must give a class in 0..7 for each of the {len(ObjectClass)} object types, got {list(self.object_classes)}")
        return self

    @property
    def size(self) -> tuple[int, int]:
        """[H, W] of the map."""
        return (int(round((self.x_range_m[1] - self.x_range_m[0]) / self.resolution_m)),
                int(round((self.y_range_m[1] - self.y_range_m[0]) / self.resolution_m)))


#: where ("obs", "camera") and ("obs", "lidar") come from (SourceConfig.camera_lidar)
SOURCES = ("auto", "synthetic", "files")
#: what a scene whose sensor files are missing or unreadable gets (SourceConfig.missing)
ON_MISSING = ("error", "synthetic")


@dataclass(frozen=True)
class SourceConfig:
    """Where the feature cache takes the camera and the LiDAR from; the BEV targets are always
    drawn from the scene's map and objects (NAVSIM's ``compute_targets`` draws them from the
    map and the annotations, which a scene read from NAVSIM carries).

    ``camera_lidar``: ``synthetic`` renders them from the scene tensors (the ``camera`` and
    ``lidar`` blocks); ``files`` reads the JPEG / PCD files the scenes' NAVSIM frames name
    (datasets of ``idol-rl generate world=navsim``: :mod:`idol_rl.sensors.files`; only
    ``camera.size`` and the histogram fields of ``lidar`` apply); ``auto`` is ``files`` for a
    dataset of world ``navsim`` and ``synthetic`` otherwise, and reads an existing cache of
    either source. ``missing``: with files, a scene whose files are missing or unreadable is
    an ``error`` naming them, or gets ``synthetic`` features (the cache's manifest lists it).
    ``blobs_root``: the folder the files' relative paths start from, in place of the one
    ``generate world=navsim`` recorded (for data moved since).
    """

    camera_lidar: str = "auto"  #: auto | synthetic | files
    missing: str = "error"  #: error | synthetic
    blobs_root: str | None = None  #: null: the sensor_blobs/<split> folder recorded in the dataset's sensor_files.json

    def validate(self) -> SourceConfig:
        _require(self.camera_lidar in SOURCES, f"source.camera_lidar must be one of {list(SOURCES)}, got {self.camera_lidar!r}")
        _require(self.missing in ON_MISSING, f"source.missing must be one of {list(ON_MISSING)}, got {self.missing!r}")
        return self


@dataclass(frozen=True)
class SensorConfig:
    """Everything the feature cache renders."""

    lidar: LidarConfig = field(default_factory=LidarConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    bev: BEVConfig = field(default_factory=BEVConfig)
    source: SourceConfig = field(default_factory=SourceConfig)

    def validate(self) -> SensorConfig:
        self.lidar.validate()
        self.camera.validate()
        self.bev.validate()
        self.source.validate()
        return self
