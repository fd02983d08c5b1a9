"""Domain presets mirroring the paper's datasets, protocol presets and the scale table.

Edit :data:`SCALES` to tune how much each ``--scale`` generates: it is the only place sizes live.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from ...errors import ConfigError

# ----------------------------------------------------------------------------------------------
# scales: runs x submaps per run, for the training region and the test region of every domain.
# multi-session domains use test_runs x test_submaps; single-session ones (MulRan-like) use
# single_runs x single_submaps (each run loops single_laps times over its route, so it revisits
# itself).
SCALES: dict[str, dict[str, int]] = {
    "tiny": dict(train_runs=2, train_submaps=8, test_runs=2, test_submaps=8,
                 single_runs=1, single_submaps=40, single_laps=2),
    # `lifelongpr demo`: the four synth-seq1 domains (80 training submaps each, 200 for the
    # MulRan-like ones), sized so that FT and LifelongPR finish within 10 minutes on 2 cores.
    # Three laps per single-session run: two thirds of its scans are revisit queries, so the
    # MulRan-like recalls are not left to a few dozen queries
    "demo": dict(train_runs=2, train_submaps=40, test_runs=3, test_submaps=40,
                 single_runs=2, single_submaps=120, single_laps=3),
    # `small`: the research setting (configs/experiments/small.yaml). 240 scans per single-session
    # test run give the MulRan-like domains ~125 revisit queries a run (80 gave 25, so one
    # Recall@1 moved by +-7 points from the queries drawn alone; Oxford-like has 300)
    "small": dict(train_runs=4, train_submaps=50, test_runs=3, test_submaps=50,
                  single_runs=2, single_submaps=240, single_laps=3),
    "full": dict(train_runs=8, train_submaps=500, test_runs=6, test_submaps=200,
                 single_runs=2, single_submaps=1500, single_laps=2),
}


@dataclass(frozen=True)
class Capture:
    """How one run of a domain records: a platform carrying a sensor."""

    platform: str            # key of sensors.PLATFORMS
    sensor: str              # key of sensors.SENSORS
    window: float = 0.0      # metres of travel accumulated into one submap (0: a single scan)
    rays: int = 40000        # ray budget per submap


@dataclass(frozen=True)
class DomainSpec:
    name: str                # e.g. "oxford-like" (the output folder)
    environment: str         # e.g. "oxford" (the protocol's environment name)
    mirrors: str             # the real dataset
    style: str               # world style (world.STYLES)
    captures: tuple          # Capture per run, cycled over the runs
    extension: str           # ".bin" or ".npy"
    columns: int             # 3, or 4 with reflectance (MulRan)
    normalisation: str       # recipes.NORMALISATIONS
    crop: float              # metres around the submap position
    ground_threshold: float  # metres above the fitted plane
    start_voxel: float       # metres
    spacing_train: float     # metres between training submaps
    spacing_test: float
    mode: str                # "multi-session" | "single-session"
    thresholds: dict = field(default_factory=dict)
    gps_noise: float = 0.5   # metres (per submap); a per-run bias of the same size is added too
    origin: tuple = (0.0, 0.0)   # northing, easting offset of the world origin
    frame: str = "enu"       # recipes.FRAMES: the axes the dataset stores its submaps in
    #: separate test areas as (name, world style), each with its own database and queries;
    #: empty: one test region of ``style``
    test_areas: tuple = ()
    #: training submaps per run relative to the scale's ``train_submaps``, each run ``spacing_train``
    #: apart along a route as much longer: more places to learn for the harder domains
    train_density: float = 1.0


_T_OXFORD = dict(positive=10, negative=50, true_neighbour=25)
_T_MULRAN = dict(positive=10, negative=20, time_window=90, revisit_radius=10,
                 false_positive_radius=20)
# MulRan-like training runs sample a scan every 2 m (2.5x the other domains' submaps over the same
# route), as MulRan's dense scans do: a 25 m crop of one scan changes fast along the road, negatives
# start at 20 m, and at 5 m spacing a MinkLoc3D trained on 200 such submaps did not even fit its own
# training set (60% R@1 on it; 58% on the test runs, where an Oxford-like model reached 81%).
# Measured on dcc-like `small` (MinkLoc3D, 10 epochs, test R@1): 5 m x 200 submaps 58.0;
# 2 m x 500 (this) 86.0; 5 m x 400 over a 2x longer route 82.0; 8 runs x 100 at 5 m 80.0.
_T_WUHAN = dict(positive=15, negative=60, true_neighbour=25)
# Wuhan-like domains: their training runs are 2.5x as long as the scale's (500 submaps at 4 m,
# against 200 for Oxford-like), and Hankou-like streets are the urban style's. Through a
# 70-degree forward Livox a high-rise world (wide streets, long blank facades) was barely
# learnable: a MinkLoc3D trained 6 epochs on Hankou-like `small` alone reached 37% R@1 (high-rise),
# 35% with 360-degree sensors instead, 37% without estates, 36% with low buildings, 42% with
# narrow streets, 46% 2.5x as long, 65% in the urban style, 73% urban and 2.5x as long;
# Campus-like 45% either way (its sessions mix three sensors on two platforms). A domain learned
# to a third can hardly be forgotten: FT's F on synth-seq2 stayed near 6.
# (The paper does not describe the Wuhan streets beyond "urban road"; this is our choice.)

DOMAINS: dict[str, DomainSpec] = {
    "oxford-like": DomainSpec(
        "oxford-like", "oxford", "Oxford RobotCar (SICK LMS-151 pushbroom, 20 m accumulated)",
        "urban", (Capture("vehicle", "lms151", window=20.0, rays=40000),), ".bin", 3, "pnv",
        crop=25.0, ground_threshold=0.4, start_voxel=0.1, spacing_train=5.0, spacing_test=10.0,
        mode="multi-session", thresholds=_T_OXFORD, gps_noise=0.7, origin=(5735000.0, 620000.0),
        frame="ned"),
    "dcc-like": DomainSpec(
        "dcc-like", "dcc", "MulRan DCC (Ouster OS1-64, single scan, 25 m crop)",
        "highrise", (Capture("vehicle", "os1_64", rays=65536),), ".npy", 4, "mulran",
        crop=25.0, ground_threshold=0.2, start_voxel=0.3, spacing_train=2.0, spacing_test=5.0,
        mode="single-session", thresholds=_T_MULRAN, gps_noise=0.3, train_density=2.5, origin=(4026000.0, 355000.0),
        frame="sensor"),
    "riverside-like": DomainSpec(
        "riverside-like", "riverside", "MulRan Riverside (Ouster OS1-64, single scan, 25 m crop)",
        "riverside", (Capture("vehicle", "os1_64", rays=65536),), ".npy", 4, "mulran",
        crop=25.0, ground_threshold=0.2, start_voxel=0.3, spacing_train=2.0, spacing_test=5.0,
        mode="single-session", thresholds=_T_MULRAN, gps_noise=0.3, train_density=2.5, origin=(4152000.0, 318000.0),
        frame="sensor"),
    "inhouse-like": DomainSpec(
        "inhouse-like", "inhouse", "In-house (Velodyne HDL-64E, 25 m submaps)",
        "suburban", (Capture("vehicle", "hdl64", rays=32768),), ".bin", 3, "box",
        crop=25.0, ground_threshold=0.25, start_voxel=0.15, spacing_train=5.0, spacing_test=10.0,
        mode="multi-session", thresholds=_T_OXFORD, gps_noise=0.5, origin=(140000.0, 370000.0),
        # In-house is tested on three areas of one city, scored separately and averaged
        test_areas=(("university", "campus"), ("residential", "suburban"),
                    ("business", "urban"))),
    "hankou-like": DomainSpec(
        "hankou-like", "hankou", "Wuhan Hankou (Livox Avia rosette on vehicle and helmet, 30 m)",
        "urban", (Capture("vehicle", "livox_avia", window=25.0, rays=60000),
                  Capture("helmet", "livox_avia", window=10.0, rays=60000)),
        ".npy", 3, "unit_ball", crop=30.0, ground_threshold=0.2, start_voxel=0.15,
        spacing_train=4.0, spacing_test=8.0, mode="multi-session", thresholds=_T_WUHAN,
        gps_noise=0.6, origin=(3385000.0, 235000.0), train_density=2.5),
    "campus-like": DomainSpec(
        "campus-like", "campus", "Wuhan Campus (Livox Mid-70 / Avia, 16-beam helmet, 30 m)",
        "campus", (Capture("vehicle", "livox_mid70", window=25.0, rays=60000),
                   Capture("helmet", "livox_avia", window=10.0, rays=60000),
                   Capture("helmet", "vlp16", window=4.0, rays=43200)),
        ".npy", 3, "unit_ball", crop=30.0, ground_threshold=0.2, start_voxel=0.15,
        spacing_train=4.0, spacing_test=8.0, mode="multi-session", thresholds=_T_WUHAN,
        gps_noise=0.6, origin=(3378000.0, 232000.0), train_density=2.5),
}

PROTOCOLS: dict[str, tuple] = {
    "synth-seq1": ("oxford-like", "dcc-like", "riverside-like", "inhouse-like"),
    "synth-seq2": ("oxford-like", "hankou-like", "campus-like", "inhouse-like"),
}


def train_submaps_per_run(spec: DomainSpec, sizes: dict) -> int:
    """Training submaps per run of a domain at a scale (``train_submaps`` x ``train_density``)."""
    return max(2, round(sizes["train_submaps"] * spec.train_density))


def get_domain(name: str) -> DomainSpec:
    if name not in DOMAINS:
        raise ConfigError(f"unknown domain {name!r}; valid domains: {', '.join(DOMAINS)}")
    return DOMAINS[name]


def get_protocol(name: str) -> tuple:
    if name not in PROTOCOLS:
        raise ConfigError(f"unknown protocol preset {name!r}; valid presets: {', '.join(PROTOCOLS)}")
    return PROTOCOLS[name]


def get_scale(scale) -> dict[str, int]:
    if isinstance(scale, dict):
        sizes = dict(SCALES["tiny"])
        unknown = sorted(set(scale) - set(sizes))
        if unknown:
            raise ConfigError(f"scale: unknown key {unknown[0]!r}; valid keys: {', '.join(sizes)}")
        sizes.update(scale)
    elif scale in SCALES:
        sizes = dict(SCALES[scale])
    else:
        raise ConfigError(f"unknown scale {scale!r}; valid scales: {', '.join(SCALES)}")
    for key, value in sizes.items():
        if not isinstance(value, int) or value < 1:
            raise ConfigError(f"scale: {key} must be a positive integer, got {value!r}")
    if sizes["train_submaps"] < 2 or sizes["test_submaps"] < 2 or sizes["single_submaps"] < 4:
        raise ConfigError("scale: a run needs at least 2 submaps (4 for a single-session run)")
    if sizes["test_runs"] < 2:
        raise ConfigError("scale: multi-session evaluation needs at least 2 test runs")
    return sizes
