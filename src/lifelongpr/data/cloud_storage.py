"""How a replay memory keeps its clouds, and what that costs in bytes.

The faithful methods keep every replayed cloud as it was read: float32 coordinates, 12 bytes a
point (256 place pairs of 4096-point clouds: 24 MiB, 24.5 MiB with the pairs' state below). A
memory of a fixed size in bytes holds more place pairs when each cloud is kept smaller:

- ``float32``: 12 bytes a point, exact;
- ``float16``: 6 bytes a point; in the models' normalised units (|x| <= about 1) the error is at
  most 2^-11 = 0.0005, a twentieth of MinkLoc3D's 0.01 voxel;
- ``int8``: 3 bytes a point plus, per cloud, a float32 centre and half-range per axis (24 bytes);
  each axis is quantised to 255 levels over the cloud's own extent, an error of at most
  half-range / 254 (0.004 over [-1, 1]).

Besides its two clouds, a stored pair keeps state that a memory of more pairs keeps more of, and
the byte counts include it (:func:`pair_state_bytes`): the anchor's descriptor, as
:class:`lifelongpr.memory.ReplayMemory` holds it (float64) for the diversity and forgetting terms,
and each cloud's position (two float64) and timestamp (int64). Not counted: the ids of each
cloud's positives and non-negatives (they follow from the stored positions and the protocol's
thresholds: a cache), the anchors' positions kept a second time beside their descriptors (the
same values), and each cloud's id and path (how this code finds the cloud on disk; a memory
that holds the clouds themselves needs neither).

Pure functions: clouds (N, 3) in, clouds or byte counts out. ``stored_cloud`` gives back what the
memory would return for a cloud (encode, then decode), which is what replay trains on.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from ..errors import ConfigError

STORAGE_FORMATS = ("float32", "float16", "int8")
_BYTES_PER_POINT = {"float32": 12, "float16": 6, "int8": 3}
_BYTES_PER_CLOUD = {"float32": 0, "float16": 0, "int8": 24}  # the int8 centre and half-range
_INT8_LEVELS = 127


class MemoryLayout(NamedTuple):
    """What a method's replay memory holds: ``pairs`` place pairs kept in ``storage``, ``bytes`` in
    all (the pairs and anything else the method keeps of the data it has seen)."""

    pairs: int
    storage: str
    bytes: int


def check_storage(storage: str, where: str = "storage") -> str:
    if storage not in STORAGE_FORMATS:
        raise ConfigError(f"{where}: expected one of {', '.join(STORAGE_FORMATS)}, got {storage!r}")
    return storage


def bytes_per_cloud(storage: str, points: int) -> int:
    """Bytes one stored cloud of ``points`` points takes."""
    check_storage(storage)
    if points < 1:
        raise ConfigError(f"points per stored cloud: expected >= 1, got {points!r}")
    return _BYTES_PER_POINT[storage] * int(points) + _BYTES_PER_CLOUD[storage]


def pair_state_bytes(descriptor_dim: int) -> int:
    """Bytes a stored pair keeps besides its clouds: the anchor's float64 descriptor and, per
    cloud, a float64 (x, y) position and an int64 timestamp."""
    if isinstance(descriptor_dim, bool) or int(descriptor_dim) < 1:
        raise ConfigError(f"descriptor dimension: expected >= 1, got {descriptor_dim!r}")
    return 8 * int(descriptor_dim) + 2 * (2 * 8 + 8)


def pair_bytes(storage: str, points: int, descriptor_dim: int) -> int:
    """Bytes of one stored place pair: its two clouds and its state."""
    return 2 * bytes_per_cloud(storage, points) + pair_state_bytes(descriptor_dim)


def memory_bytes(pairs: int, storage: str, points: int, descriptor_dim: int) -> int:
    """Bytes of a memory of ``pairs`` place pairs."""
    return int(pairs) * pair_bytes(storage, points, descriptor_dim)


def pairs_in_budget(budget_bytes: int, storage: str, points: int, descriptor_dim: int) -> int:
    """The most place pairs a memory of ``budget_bytes`` holds in ``storage``."""
    return max(0, int(budget_bytes)) // pair_bytes(storage, points, descriptor_dim)


def stored_cloud(cloud: torch.Tensor, storage: str) -> torch.Tensor:
    """The float32 cloud (N, 3) the memory gives back after keeping ``cloud`` in ``storage``."""
    check_storage(storage)
    cloud = cloud.to(torch.float32)
    if storage == "float32":
        return cloud
    if storage == "float16":
        return cloud.to(torch.float16).to(torch.float32)
    lo, hi = cloud.min(0).values, cloud.max(0).values
    centre = (hi + lo) / 2
    half = ((hi - lo) / 2).clamp(min=torch.finfo(torch.float32).tiny)
    codes = torch.round((cloud - centre) / half * _INT8_LEVELS).clamp(-_INT8_LEVELS, _INT8_LEVELS).to(torch.int8)
    return centre + codes.to(torch.float32) * (half / _INT8_LEVELS)
