"""Simulated LiDAR ray patterns and the platforms that carry them.

Sensor frame: x forward, y left, z up. A sensor's :meth:`sample` gives unit ray directions in that
frame and each ray's time offset within the capture (0 for a spinning sensor's single scan):

- :class:`SpinningLidar`: ``beams`` elevation angles between ``top`` and ``bottom`` degrees,
  ``columns`` azimuths over 360 deg (HDL-64E, OS1-64, HDL-32E, VLP-16);
- :class:`Pushbroom`: a 2-D scanner (LMS-151: 270 deg in 0.5 deg steps) whose scan plane is
  perpendicular to the driving direction, swept by the motion;
- :class:`Rosette`: a non-repetitive rose pattern filling a cone of ``fov`` degrees (Livox).

A :class:`Platform` turns a path position into a sensor pose (mount height, lane or sidewalk offset,
speed, pitch and bob of a walking head).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ...errors import ConfigError


def _check_fov(name: str, fov: float):
    if not (fov > 0):
        raise ConfigError(f"sensor {name!r}: field of view must be positive, got {fov} deg")


@dataclass(frozen=True)
class SpinningLidar:
    name: str
    top: float                 # degrees
    bottom: float
    beams: int
    columns: int = 512
    min_range: float = 0.5
    max_range: float = 100.0
    noise: float = 0.02
    dropout: float = 0.03
    kind: str = "spinning"

    def __post_init__(self):
        _check_fov(self.name, self.top - self.bottom)
        if self.beams < 1 or self.columns < 1:
            raise ConfigError(f"sensor {self.name!r}: beams and columns must be >= 1")

    def sample(self, rng: np.random.Generator, duration: float = 0.0, budget: int = 0):
        elev = np.deg2rad(np.linspace(self.top, self.bottom, self.beams))
        elev = elev + rng.normal(0, np.deg2rad(0.05), self.beams)  # per-unit calibration
        az = (np.arange(self.columns) + rng.random()) * (2 * math.pi / self.columns)
        e, a = np.meshgrid(elev, az, indexing="ij")
        ce = np.cos(e)
        dirs = np.stack([ce * np.cos(a), ce * np.sin(a), np.sin(e)], -1).reshape(-1, 3)
        return dirs, np.zeros(len(dirs))


@dataclass(frozen=True)
class Pushbroom:
    name: str
    fov: float = 270.0          # degrees, centred on straight down
    step: float = 0.5
    rate: float = 50.0          # scans per second (the sweep is decimated to the ray budget)
    tilt: float = 20.0          # scan plane tilted backwards (degrees)
    min_range: float = 0.5
    max_range: float = 50.0
    noise: float = 0.015
    dropout: float = 0.02
    kind: str = "pushbroom"

    def __post_init__(self):
        _check_fov(self.name, self.fov)
        if not self.step > 0:
            raise ConfigError(f"sensor {self.name!r}: angular step must be positive")

    @property
    def beams(self) -> int:
        return int(round(self.fov / self.step)) + 1

    def sample(self, rng: np.random.Generator, duration: float, budget: int):
        scans = max(1, min(int(duration * self.rate) + 1, budget // self.beams))
        t = (np.arange(scans) + rng.random()) * (duration / scans)
        ang = np.deg2rad(np.linspace(-self.fov / 2, self.fov / 2, self.beams))
        tilt = math.radians(self.tilt)
        # fan in the y-z plane around -z, tilted about y so the downward beams look backwards
        y, z = np.sin(ang), -np.cos(ang)
        fan = np.stack([z * math.sin(tilt), y, z * math.cos(tilt)], -1)
        dirs = np.broadcast_to(fan, (scans,) + fan.shape).reshape(-1, 3)
        return np.ascontiguousarray(dirs), np.repeat(t, self.beams)


@dataclass(frozen=True)
class Rosette:
    name: str
    fov: float = 70.4           # degrees (full cone)
    aspect: float = 1.0         # vertical / horizontal extent (Avia's pattern is not round)
    rate: float = 100000.0      # points per second (decimated to the ray budget)
    w1: float = 2 * math.pi * 7.3
    w2: float = 2 * math.pi * 17.7 * (5 ** 0.5 - 1)
    pitch: float = 4.0          # mounted looking a little down (degrees)
    min_range: float = 1.0
    max_range: float = 120.0
    noise: float = 0.02
    dropout: float = 0.02
    kind: str = "rosette"

    def __post_init__(self):
        _check_fov(self.name, self.fov)

    def sample(self, rng: np.random.Generator, duration: float, budget: int, t0: float = 0.0):
        n = max(1, int(budget))
        t = np.sort(rng.random(n)) * duration
        tt = t0 + t
        half = math.radians(self.fov / 2)
        rho = half * np.sin(self.w2 * tt)            # a rose curve: non-repetitive over time
        phi = self.w1 * tt
        ay, az = rho * np.cos(phi), rho * np.sin(phi) * self.aspect
        pitch = math.radians(self.pitch)
        d = np.stack([np.ones(n), np.tan(ay), np.tan(az)], -1)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        c, s = math.cos(pitch), math.sin(pitch)
        dirs = np.stack([d[:, 0] * c + d[:, 2] * s, d[:, 1], -d[:, 0] * s + d[:, 2] * c], -1)
        return dirs, t


SENSORS = {
    "hdl64": SpinningLidar("hdl64", 2.0, -24.8, 64, columns=512, max_range=120.0, noise=0.02),
    "os1_64": SpinningLidar("os1_64", 16.6, -16.6, 64, columns=1024, min_range=0.1, max_range=80.0,
                            noise=0.03, dropout=0.05),
    "hdl32": SpinningLidar("hdl32", 10.67, -30.67, 32, columns=900, max_range=100.0),
    "vlp16": SpinningLidar("vlp16", 15.0, -15.0, 16, columns=1800, max_range=100.0, noise=0.03),
    "lms151": Pushbroom("lms151"),
    "livox_avia": Rosette("livox_avia", fov=70.4, aspect=1.1, pitch=-3.0),
    "livox_mid70": Rosette("livox_mid70", fov=70.4, aspect=1.0, pitch=0.0, max_range=90.0,
                           w1=2 * math.pi * 5.1),
}


@dataclass(frozen=True)
class Platform:
    name: str
    height: float               # sensor height above the ground (m)
    speed: float                # m/s
    on_sidewalk: bool = False
    lane: float = 0.35          # vehicle: offset from the centreline, fraction of the half width
    pitch_amp: float = 0.0      # degrees (head nodding)
    yaw_amp: float = 0.0        # degrees (looking around)
    bob_amp: float = 0.0        # metres
    step_hz: float = 1.8
    mount_pitch: float = 0.0    # degrees, nose down positive

    def lateral(self, half_width: np.ndarray, sidewalk: np.ndarray, jitter: float) -> np.ndarray:
        """Offset to the right of the street centreline, clear of parked cars / sidewalk trees."""
        if self.on_sidewalk:
            return half_width + np.maximum(1.6, 0.6 * sidewalk) + 0.3 * jitter
        off = self.lane * half_width + jitter
        limit = np.where(half_width > 5.6, half_width - 2.8, half_width - 1.0)
        return np.clip(off, 0.5, limit)

    def attitude(self, t: np.ndarray, phase: float):
        """Extra (yaw, pitch, z) of the sensor at times ``t`` (radians, radians, metres)."""
        if not self.on_sidewalk:
            return 0.0, math.radians(self.mount_pitch), 0.0
        w = 2 * math.pi * self.step_hz
        pitch = math.radians(self.mount_pitch) + math.radians(self.pitch_amp) * np.sin(0.37 * w * t + phase)
        yaw = math.radians(self.yaw_amp) * np.sin(0.11 * w * t + 2 * phase)
        bob = self.bob_amp * np.sin(w * t + phase)
        return yaw, pitch, bob


PLATFORMS = {
    "vehicle": Platform("vehicle", height=1.8, speed=9.0),
    "helmet": Platform("helmet", height=1.85, speed=1.4, on_sidewalk=True, pitch_amp=6.0,
                       yaw_amp=12.0, bob_amp=0.035, mount_pitch=2.0),
}


class Path:
    """A closed path: the route offset sideways, parametrised by arc length (wraps around)."""

    def __init__(self, corners: np.ndarray):
        self.corners = np.asarray(corners, dtype=np.float64)
        closed = np.vstack([self.corners, self.corners[:1]])
        seg = np.diff(closed, axis=0)
        self.seg_len = np.linalg.norm(seg, axis=1)
        self.cum = np.concatenate([[0.0], np.cumsum(self.seg_len)])
        self.length = float(self.cum[-1])
        self.closed = closed

    def position(self, s: np.ndarray) -> np.ndarray:
        s = np.mod(np.asarray(s, dtype=np.float64), self.length)
        k = np.clip(np.searchsorted(self.cum, s, side="right") - 1, 0, len(self.seg_len) - 1)
        f = ((s - self.cum[k]) / self.seg_len[k])[..., None]
        return self.closed[k] * (1 - f) + self.closed[k + 1] * f

    def heading(self, s: np.ndarray, smooth: float = 4.0) -> np.ndarray:
        s = np.asarray(s, dtype=np.float64)
        d = self.position(s + smooth) - self.position(s - smooth)
        return np.arctan2(d[..., 1], d[..., 0])


def rotation_matrices(yaw, pitch, roll=0.0) -> np.ndarray:
    """``Rz(yaw) Ry(pitch) Rx(roll)`` as (m, 3, 3) matrices (positive pitch: nose down)."""
    yaw, pitch, roll = np.broadcast_arrays(np.atleast_1d(np.asarray(yaw, dtype=np.float64)),
                                           np.atleast_1d(np.asarray(pitch, dtype=np.float64)),
                                           np.atleast_1d(np.asarray(roll, dtype=np.float64)))
    cy, sy, cp, sp, cr, sr = (np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch),
                              np.cos(roll), np.sin(roll))
    R = np.empty(yaw.shape + (3, 3))
    R[:, 0, 0] = cy * cp
    R[:, 0, 1] = cy * sp * sr - sy * cr
    R[:, 0, 2] = cy * sp * cr + sy * sr
    R[:, 1, 0] = sy * cp
    R[:, 1, 1] = sy * sp * sr + cy * cr
    R[:, 1, 2] = sy * sp * cr - cy * sr
    R[:, 2, 0] = -sp
    R[:, 2, 1] = cp * sr
    R[:, 2, 2] = cp * cr
    return R


def rotate(dirs: np.ndarray, yaw, pitch, roll=0.0, index: np.ndarray | None = None) -> np.ndarray:
    """Rotate sensor-frame directions to the world: ``Rz(yaw) Ry(pitch) Rx(roll)``.

    ``yaw``/``pitch``/``roll`` are scalars or per-pose arrays; ``index`` maps each ray to its pose
    (default: one pose per ray, or a single pose for scalars).
    """
    R = rotation_matrices(yaw, pitch, roll)
    if len(R) == 1:
        return dirs @ R[0].T
    if index is None:
        index = np.arange(len(dirs))
    order = np.argsort(index, kind="stable")
    out = np.empty_like(dirs)
    bounds = np.searchsorted(index[order], np.arange(len(R) + 1))
    for p in range(len(R)):
        sel = order[bounds[p]:bounds[p + 1]]
        if len(sel):
            out[sel] = dirs[sel] @ R[p].T
    return out
