"""A map of places: descriptors of known submaps with their positions, searchable by descriptor."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import DataError


@dataclass
class PlaceIndex:
    """Descriptors (n, d) of the map's submaps, their paths and (northing, easting) positions."""

    descriptors: np.ndarray
    paths: list[str]
    positions: np.ndarray

    def __post_init__(self) -> None:
        n = len(self.paths)
        if self.descriptors.ndim != 2 or self.descriptors.shape[0] != n or self.positions.shape != (n, 2):
            raise DataError(f"place index: {self.descriptors.shape} descriptors, {n} paths and "
                            f"{self.positions.shape} positions do not match")

    def __len__(self) -> int:
        return len(self.paths)

    def search(self, queries: np.ndarray, k: int = 5) -> list[list[dict]]:
        """For each query descriptor, the ``k`` nearest places: path, position, distance, rank."""
        from ..evaluation import nearest_neighbours

        queries = np.atleast_2d(np.asarray(queries, dtype=np.float32))
        if queries.shape[1] != self.descriptors.shape[1]:
            raise DataError(f"query descriptors have {queries.shape[1]} dimensions, the map "
                            f"{self.descriptors.shape[1]}")
        distances, indices = nearest_neighbours(self.descriptors, queries, k)
        return [[{"rank": r + 1, "path": self.paths[j], "northing": float(self.positions[j, 0]),
                  "easting": float(self.positions[j, 1]), "distance": float(d)}
                 for r, (j, d) in enumerate(zip(idx, dist))]
                for idx, dist in zip(indices, distances)]

    def save(self, path: str | Path) -> None:
        """An ``.npz`` (no pickle inside), written atomically."""
        path = Path(path)
        tmp = path.with_name(f".{path.name}.tmp.npz")
        np.savez(tmp, descriptors=self.descriptors.astype(np.float32),
                 paths=np.asarray(self.paths, dtype=str), positions=self.positions.astype(np.float64))
        os.replace(tmp, path)

    @classmethod
    def load(cls, path: str | Path) -> "PlaceIndex":
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as data:
                return cls(data["descriptors"], [str(p) for p in data["paths"]], data["positions"])
        except (OSError, KeyError, ValueError) as exc:
            raise DataError(f"{path}: not a place index written by lifelongpr ({exc})") from None
