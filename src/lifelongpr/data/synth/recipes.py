"""Submap recipes as the real datasets build them: crop, remove the ground, downsample, normalise.

Pure functions (numpy in, numpy out); every random choice takes a ``numpy.random.Generator``.
The one home of these steps: the synthetic generator (:mod:`.generate`) and ``lifelongpr prepare
--recipe`` (:mod:`lifelongpr.data.raw`, real scans) both build their submaps with them.
:data:`RECIPES` holds the real datasets' constants.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ...errors import ConfigError

NORMALISATIONS = ("pnv", "unit_ball", "box", "mulran")
#: axes a dataset stores its submaps in (the generator's world is east-north-up)
FRAMES = ("enu", "ned", "sensor")


def crop(points: np.ndarray, centre: np.ndarray, radius: float, *extra: np.ndarray):
    """Keep the points within ``radius`` metres (horizontal distance) of ``centre``."""
    d = points[:, :2] - np.asarray(centre, dtype=np.float64)[:2]
    keep = (d * d).sum(1) <= radius * radius
    return (points[keep],) + tuple(e[keep] for e in extra)


def fit_ground_plane(points: np.ndarray, rng: np.random.Generator, threshold: float = 0.2,
                     max_tilt_deg: float = 10.0, hypotheses: int = 48, sample: int = 2000,
                     below: float | None = None):
    """RANSAC plane whose normal is within ``max_tilt_deg`` of vertical.

    An unconstrained "largest plane" picks a facade in street canyons; here the hypotheses whose
    normal is too tilted are discarded before scoring. ``below`` restricts the minimal samples to
    points lower than that height (the sensor's), which speeds up finding the ground. Returns
    ``(normal (3,), offset)`` with ``normal . p + offset = 0`` and ``normal_z > 0``, or ``None``.
    """
    if len(points) < 3:
        return None
    cand = points if below is None else points[points[:, 2] < below]
    if len(cand) < 3:
        cand = points
    sub = points[rng.choice(len(points), min(sample, len(points)), replace=False)]
    tri = cand[rng.integers(0, len(cand), (hypotheses, 3))]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(n, axis=1)
    ok = norm > 1e-9
    n = n[ok] / norm[ok, None]
    tri = tri[ok]
    n *= np.where(n[:, 2] < 0, -1.0, 1.0)[:, None]
    ok = n[:, 2] >= math.cos(math.radians(max_tilt_deg))
    n, tri = n[ok], tri[ok]
    if len(n) == 0:
        return None
    d = -(n * tri[:, 0]).sum(1)
    dist = np.abs(sub @ n.T + d)                  # (sample, hypotheses)
    score = (dist < threshold).sum(0)
    best = int(np.argmax(score))
    normal, offset = n[best], d[best]
    # least-squares refinement z = a x + b y + c on the inliers, kept near-horizontal
    inl = sub[np.abs(sub @ normal + offset) < threshold]
    if len(inl) >= 10:
        A = np.column_stack([inl[:, 0], inl[:, 1], np.ones(len(inl))])
        coef, *_ = np.linalg.lstsq(A, inl[:, 2], rcond=None)
        refined = np.array([-coef[0], -coef[1], 1.0])
        length = np.linalg.norm(refined)
        if refined[2] / length >= math.cos(math.radians(max_tilt_deg)):
            normal, offset = refined / length, -coef[2] / length
    return normal, float(offset)


def remove_ground(points: np.ndarray, rng: np.random.Generator, threshold: float = 0.2,
                  max_tilt_deg: float = 10.0, below: float | None = None) -> np.ndarray:
    """Boolean mask of the points kept: those more than ``threshold`` above the fitted plane."""
    plane = fit_ground_plane(points, rng, threshold, max_tilt_deg, below=below)
    if plane is None:
        return np.ones(len(points), dtype=bool)
    normal, offset = plane
    return points @ normal + offset > threshold


def _voxel_keys(shifted: np.ndarray, extent: np.ndarray, voxel: float) -> np.ndarray:
    keys = (shifted / voxel).astype(np.int64)
    span = (extent / voxel).astype(np.int64) + 1
    return (keys[:, 0] * span[1] + keys[:, 1]) * span[2] + keys[:, 2]


def _voxel_centroids(points: np.ndarray, shifted: np.ndarray, extent: np.ndarray, voxel: float):
    flat = _voxel_keys(shifted, extent, voxel)
    _, inverse, counts = np.unique(flat, return_inverse=True, return_counts=True)
    out = np.empty((len(counts), points.shape[1]))
    for c in range(points.shape[1]):
        out[:, c] = np.bincount(inverse, weights=points[:, c], minlength=len(counts))
    return out / counts[:, None]


def _voxel_count(shifted: np.ndarray, extent: np.ndarray, voxel: float) -> int:
    flat = _voxel_keys(shifted, extent, voxel)
    flat.sort()
    return int(1 + np.count_nonzero(flat[1:] != flat[:-1])) if len(flat) else 0


def voxel_downsample_exact(points: np.ndarray, n: int, rng: np.random.Generator,
                           start_voxel: float = 0.3, max_iter: int = 12):
    """Voxel-downsample to exactly ``n`` points: grow the voxel until at most ``n``, then pad.

    The voxel starts at ``start_voxel`` and grows (a secant step on the count, which falls roughly
    as voxel^-2 for surfaces) until the voxel centroids number at most ``n``; the remainder is
    padded with randomly chosen input points. Extra columns (reflectance) are averaged too.
    Returns ``(points (n, C), voxel_size)``.
    """
    if len(points) == 0:
        raise ConfigError("cannot downsample an empty cloud: the sensor saw nothing (field of "
                          "view, range or crop too small?)")
    voxel = float(start_voxel)
    shifted = points[:, :3] - points[:, :3].min(0)
    extent = shifted.max(0)
    count = _voxel_count(shifted, extent, voxel)
    lo = None  # largest voxel known to give > n
    for _ in range(max_iter):
        if count <= n:
            break
        lo = voxel
        voxel *= max(1.02, math.sqrt(count / n) * 1.01)
        count = _voxel_count(shifted, extent, voxel)
    while count > n:                                   # safety: always end at <= n
        voxel *= 1.1
        count = _voxel_count(shifted, extent, voxel)
    # one refinement step back towards n from below (closer to n points, fewer pads)
    if lo is not None and count < 0.93 * n:
        mid = math.sqrt(lo * voxel)
        c2 = _voxel_count(shifted, extent, mid)
        if c2 <= n:
            voxel, count = mid, c2
    out = _voxel_centroids(points, shifted, extent, voxel)
    if len(out) < n:
        pad = points[rng.integers(0, len(points), n - len(out))]
        out = np.concatenate([out, pad])
    return out[rng.permutation(n)], voxel


def to_frame(points: np.ndarray, frame: str, heading: float = 0.0) -> np.ndarray:
    """Express world-frame (east, north, up) xyz in a dataset's storage frame.

    - ``enu``: unchanged (gravity-aligned, north-aligned map frame);
    - ``ned``: north, east, down -- the frame of a RobotCar-style INS, in which map-frame submaps
      are accumulated: the z axis points to the ground;
    - ``sensor``: forward, left, up of the vehicle at ``heading`` (radians from east): single
      scans kept in the scanner's own frame, as MulRan stores them, so the heading varies.

    Real datasets differ in exactly this way, and a network learns the frame it is trained in:
    it is one of the domain shifts that make fine-tuning forget. Extra columns are kept.
    """
    if frame not in FRAMES:
        raise ConfigError(f"frame {frame!r} is unknown; valid: {', '.join(FRAMES)}")
    out = np.array(points, dtype=np.float64, copy=True)
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    if frame == "ned":
        out[:, 0], out[:, 1], out[:, 2] = y, x, -z
    elif frame == "sensor":
        c, s = math.cos(heading), math.sin(heading)
        out[:, 0], out[:, 1] = c * x + s * y, -s * x + c * y
    return out


def normalise(points: np.ndarray, convention: str, centre: np.ndarray | None = None) -> np.ndarray:
    """Normalise xyz per a dataset's convention (extra columns are left as they are).

    - ``pnv`` (Oxford / PointNetVLAD): centroid at 0, mean distance 0.5, then shrunk into [-1, 1]
      if a point still lies outside;
    - ``box``: centroid at 0, scaled so the largest absolute coordinate is 1;
    - ``unit_ball`` (Wuhan): centroid at 0, scaled so the farthest point is at distance 1;
    - ``mulran``: centred (on ``centre`` or the centroid), metres divided by 1000.
    """
    if convention not in NORMALISATIONS:
        raise ConfigError(f"normalisation {convention!r} is unknown; valid: "
                          f"{', '.join(NORMALISATIONS)}")
    out = np.array(points, dtype=np.float64, copy=True)
    xyz = out[:, :3]
    xyz -= xyz.mean(0) if centre is None or convention != "mulran" else np.asarray(centre)[:3]
    if convention == "pnv":
        xyz *= 0.5 / max(np.linalg.norm(xyz, axis=1).mean(), 1e-9)
        m = np.abs(xyz).max()
        if m > 1:
            xyz /= m
    elif convention == "box":
        xyz /= max(np.abs(xyz).max(), 1e-9)
    elif convention == "unit_ball":
        xyz /= max(np.linalg.norm(xyz, axis=1).max(), 1e-9)
    else:
        xyz /= 1000.0
    return out


# ----------------------------------------------------------------------------------------------
# the datasets' recipes as data, and the steps the generator and `prepare --recipe` share


@dataclass(frozen=True)
class SubmapRecipe:
    """How a dataset turns scans into benchmark submaps (REFERENCE.md section 1, "Submap recipes").

    ``window``: metres of travel accumulated into one submap (0: one scan). ``frame``: the axes the
    submaps are stored in (``sensor``: a single scan as recorded; ``enu`` / ``ned``: scans
    registered into the gravity-aligned map frame by their poses). ``spacing``: metres of travel
    between submaps (0: every scan). ``submap_folder`` / ``csv_name``: the names the public release
    uses for a run's submaps and its location CSV.
    """

    name: str
    description: str
    window: float
    crop: float
    min_range: float
    max_range: float
    ground_threshold: float
    start_voxel: float
    normalisation: str
    frame: str
    spacing: float
    extension: str
    columns: int
    submap_folder: str
    csv_name: str
    positive: float
    negative: float
    mode: str


RECIPES: dict[str, SubmapRecipe] = {
    # one Ouster OS1-64 scan, 0.1-80 m, ground plane (0.2 m) removed, cropped to 25 m, voxel grown
    # from 0.3 m until <= 4096 points, padded; centred and divided by 1000 (the public script's
    # units); x, y, z, reflectance in the sensor frame. The paper is silent on the spacing: every
    # scan, as the public pickles of DCC / Riverside hold.
    "mulran": SubmapRecipe(
        "mulran", "MulRan (one scan, 25 m crop, ground removed, /1000)", window=0.0, crop=25.0,
        min_range=0.1, max_range=80.0, ground_threshold=0.2, start_voxel=0.3, normalisation="mulran",
        frame="sensor", spacing=0.0, extension=".npy", columns=4, submap_folder="Ouster",
        csv_name="pd_northing_easting.csv", positive=10.0, negative=20.0, mode="single-session"),
    # 20 m of scans accumulated along the trajectory in the map frame (the INS's north-east-down
    # axes), ground plane (0.5 m) removed, voxel-downsampled to 4096, centroid at 0 and mean
    # distance 0.5; a submap every 10 m (the training sets' 10 m overlap; the paper's test sets
    # use 20 m: pass --spacing 20)
    "oxford": SubmapRecipe(
        "oxford", "Oxford RobotCar (20 m accumulated, ground removed, PointNetVLAD normalisation)",
        window=20.0, crop=25.0, min_range=0.1, max_range=120.0, ground_threshold=0.5,
        start_voxel=0.1, normalisation="pnv", frame="ned", spacing=10.0, extension=".bin", columns=3,
        submap_folder="pointcloud_20m", csv_name="pointcloud_locations_20m.csv", positive=10.0,
        negative=50.0, mode="multi-session"),
    # Velodyne HDL-64E scans, 25 m submaps; the release does not document its steps beyond that,
    # so the generator's In-house-like choices stand: one scan turned into the map axes (east,
    # north, up), ground removed (0.25 m), 4096 points scaled into [-1, 1]
    "inhouse": SubmapRecipe(
        "inhouse", "In-house (one HDL-64E scan, 25 m, ground removed, scaled into [-1, 1])",
        window=0.0, crop=25.0, min_range=0.1, max_range=120.0, ground_threshold=0.25,
        start_voxel=0.15, normalisation="box", frame="enu", spacing=10.0, extension=".bin",
        columns=3, submap_folder="pointcloud_25m_25", csv_name="pointcloud_centroids_25.csv",
        positive=10.0, negative=50.0, mode="multi-session"),
    # Livox scans accumulated over 25 m of travel into 30 m submaps every 2 m, unit ball; stored
    # under the names of LifelongPR's Wuhan scripts (pointcloud_30m_2m_clean). The window length
    # is not published: the generator's vehicle setting (25 m) stands.
    "wuhan": SubmapRecipe(
        "wuhan", "Wuhan Hankou / Campus (Livox, 30 m submaps every 2 m, unit ball)", window=25.0,
        crop=30.0, min_range=0.1, max_range=200.0, ground_threshold=0.2, start_voxel=0.15,
        normalisation="unit_ball", frame="enu", spacing=2.0, extension=".npy", columns=3,
        submap_folder="pointcloud_30m_2m_clean", csv_name="pointcloud_30m_2m_clean.csv", positive=15.0,
        negative=60.0, mode="multi-session"),
}


def get_recipe(name: str) -> SubmapRecipe:
    if name not in RECIPES:
        raise ConfigError(f"--recipe {name!r}: unknown recipe; valid: {', '.join(RECIPES)}")
    return RECIPES[name]


def finish_submap(points: np.ndarray, rng: np.random.Generator, n_points: int, start_voxel: float,
                  centre: np.ndarray, frame: str, heading: float, normalisation: str) -> np.ndarray:
    """The recipe's last steps, shared by the generator and ``prepare --recipe``: voxel-downsample
    to exactly ``n_points``, subtract ``centre``, express in ``frame``, normalise."""
    cloud, _ = voxel_downsample_exact(points, n_points, rng, start_voxel=start_voxel)
    cloud[:, :3] -= centre
    cloud = to_frame(cloud, frame, heading)
    return normalise(cloud, normalisation)


def cumulative_distance(positions: np.ndarray) -> np.ndarray:
    """Metres travelled along (n, 2) positions, 0 at the first."""
    pos = np.asarray(positions, dtype=np.float64).reshape(-1, 2)
    if len(pos) == 0:
        return np.zeros(0)
    steps = np.linalg.norm(np.diff(pos, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])


def select_references(distance: np.ndarray, spacing: float) -> np.ndarray:
    """Indices of the scans that start a submap: the first, then the first at least ``spacing``
    metres of travel after the previous one (``spacing`` 0: every scan)."""
    d = np.asarray(distance, dtype=np.float64)
    if spacing <= 0:
        return np.arange(len(d), dtype=np.int64)
    chosen, last = [], -np.inf
    for i, value in enumerate(d):
        if value - last >= spacing:
            chosen.append(i)
            last = value
    return np.asarray(chosen, dtype=np.int64)


def heading_rotation(heading: float) -> np.ndarray:
    """3x3 rotation of a sensor (forward, left, up) at ``heading`` (radians from east, counter-
    clockwise) into east, north, up."""
    c, s = math.cos(heading), math.sin(heading)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def register_scans(scans: list, rotations: list, offsets: list) -> np.ndarray:
    """Scans (sensor-frame (n_i, C) float64) moved into one map frame: ``R_i p + t_i`` per scan,
    where ``t_i`` is the scan's position relative to the submap centre (small numbers: the centring
    is done in float64 before the points are touched). Extra columns are carried."""
    parts = []
    for points, rotation, offset in zip(scans, rotations, offsets):
        moved = np.array(points, dtype=np.float64, copy=True)
        moved[:, :3] = points[:, :3] @ np.asarray(rotation, dtype=np.float64).T + np.asarray(offset)
        parts.append(moved)
    if not parts:
        return np.zeros((0, 3))
    return np.concatenate(parts, axis=0)


def range_mask(points: np.ndarray, min_range: float, max_range: float) -> np.ndarray:
    """Points of a sensor-frame scan between ``min_range`` and ``max_range`` metres of the sensor."""
    r = np.linalg.norm(points[:, :3], axis=1)
    return (r >= min_range) & (r <= max_range)
