"""Typed configuration of the simulator (spec simulator.md). Defaults are the spec's numbers.

One dataclass per concern: the LiDAR, the camera, the motion and the world. `SimConfig.for_preset(name)` picks the
scene mix of a preset; everything else keeps the spec's defaults.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Literal

# Scene types a stretch of road can have (spec simulator.md, "Scene types along a sequence").
SCENE_TYPES = ("urban", "suburban", "highway", "tunnel")
URBAN, SUBURBAN, HIGHWAY, TUNNEL = range(4)

PRESETS = ("urban", "suburban", "highway", "tunnel", "mixed")

# Share of road length per scene type for each preset: a preset chooses the mix (spec "Scene types").
PRESET_MIX: dict[str, tuple[float, float, float, float]] = {
    "urban": (0.8, 0.2, 0.0, 0.0),
    "suburban": (0.15, 0.75, 0.1, 0.0),
    "highway": (0.0, 0.15, 0.85, 0.0),
    "tunnel": (0.25, 0.0, 0.0, 0.75),
    "mixed": (0.35, 0.25, 0.2, 0.2),
}


@dataclass(frozen=True)
class LidarConfig:
    """Velodyne HDL-64E at 10 Hz (spec "Sensor rig")."""

    beams: int = 64  # lasers
    fov_up_deg: float = 2.0  # top beam
    fov_down_deg: float = -24.8  # bottom beam
    # "hdl64": the real unit's two blocks, 32 beams +2.0..-8.33 deg (~1/3 deg) and 32 beams -8.83..-24.8 deg
    # (~1/2 deg); "uniform": 64 beams evenly over the same field (the spec allows either).
    layout: Literal["hdl64", "uniform"] = "hdl64"
    azimuth_steps: int = 2000  # firings per ring: 0.18 deg azimuth step
    min_range: float = 1.0  # m
    max_range: float = 120.0  # m
    range_noise: float = 0.02  # m, sigma of the Gaussian range noise; 0 gives noise-free returns (tests)
    beam_jitter_deg: float = 0.1  # per-laser elevation calibration error (a fixed pattern, like a real unit's)
    random_dropout: float = 0.02  # share of returns lost at random
    grazing_cos: float = 0.015  # returns with cos(incidence) below this are lost (ramping up from 2x this)
    dark_energy: float = 0.0003  # returns with albedo*cos/(r/10 m)^2 below this are lost (dark, far surfaces)
    # The ego car under the sensor: rays into this box (velodyne frame, m) return nothing (KITTI's lowest rings
    # lose their rear and front sectors this way).
    ego_box: tuple[float, float, float, float, float] = (-2.0, 0.9, -0.75, 0.75, -0.55)  # x0, x1, y0, y1, roof z
    glass_dropout: float = 0.6  # share of returns lost on car glass (the beam passes through)
    dropouts: bool = True  # False: keep every ray that hits (tests of geometry)
    height: float = 1.73  # m, LiDAR above the road (KITTI's rig)


@dataclass(frozen=True)
class CameraConfig:
    """Rectified left colour camera image_2 with KITTI sequence 00's calibration (spec "Camera")."""

    width: int = 1241  # px
    height: int = 376  # px
    exposure_variation: float = 0.08  # relative sigma of the slowly varying exposure gain
    noise_sigma: float = 2.0  # sensor noise, in 8-bit grey levels
    haze_distance: float = 600.0  # m, aerial perspective: colour fades to the horizon colour over this distance
    max_distance: float = 800.0  # m, camera rays stop here (sky beyond)


@dataclass(frozen=True)
class MotionConfig:
    """Kinematic bicycle model of the ego vehicle (spec "Motion")."""

    rate_hz: float = 10.0  # frame rate (KITTI: 10 Hz)
    max_speed: float = 20.0  # m/s
    accel: float = 1.5  # m/s^2, largest acceleration
    decel: float = 2.5  # m/s^2, largest braking
    lateral_accel: float = 2.5  # m/s^2, largest lateral acceleration: caps the speed in turns
    wheelbase: float = 2.71  # m (VW Passat, KITTI's car): steering angle = atan(wheelbase * curvature)
    max_steer_deg: float = 30.0  # largest steering angle
    stop_every_m: float = 400.0  # mean distance between stops (traffic lights) in urban and suburban stretches
    stop_seconds: tuple[float, float] = (2.0, 6.0)  # how long a stop lasts
    max_grade: float = 0.04  # largest road grade (gentle slopes)


@dataclass(frozen=True)
class WorldConfig:
    """The procedural world built around the path (spec "World")."""

    preset: str = "urban"  # one of PRESETS: picks the mix of scene types
    segment_m: tuple[float, float] = (150.0, 400.0)  # length range of one stretch of a scene type
    lane_width: float = 3.5  # m
    terrain_fine_m: float = 2.0  # terrain cell size near the road
    terrain_fine_reach: float = 60.0  # m from the path covered by fine cells
    terrain_far_m: float = 10.0  # terrain cell size far from the road
    terrain_far_reach: float = 400.0  # m from the path covered by coarse cells
    moving_cars_per_km: float = 12.0  # oncoming traffic density
    chunk_m: float = 300.0  # arc length of path served by one ray-casting mesh
    chunk_margin_m: float = 350.0  # geometry within this distance of a chunk's path goes into its mesh


@dataclass(frozen=True)
class SimConfig:
    """Everything that decides a simulated sequence; with the seed it decides it byte for byte."""

    seed: int = 0  # master seed: worlds and per-frame noise derive from (seed, sequence, frame)
    frames: int = 100  # frames per sequence
    lidar: LidarConfig = field(default_factory=LidarConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    motion: MotionConfig = field(default_factory=MotionConfig)
    world: WorldConfig = field(default_factory=WorldConfig)

    @classmethod
    def for_preset(cls, preset: str, **kwargs) -> "SimConfig":
        if preset not in PRESETS:
            raise ValueError(f"unknown preset {preset!r}; choose one of {', '.join(PRESETS)}")
        return cls(world=WorldConfig(preset=preset), **kwargs)

    def with_noise_free_lidar(self) -> "SimConfig":
        """The same world and motion with exact LiDAR ranges and no dropouts (for geometry checks)."""
        return replace(self, lidar=replace(self.lidar, range_noise=0.0, dropouts=False))
