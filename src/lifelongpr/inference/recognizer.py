"""Load a trained model, describe clouds, build a map and recognise places."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from .index import PlaceIndex


class PlaceRecognizer:
    """A trained model ready to query: ``PlaceRecognizer("runs/x/model.pt").recognise(cloud)``."""

    def __init__(self, checkpoint: str | Path, device: str = "cpu", precision: str = "fp32",
                 batch_size: int = 32) -> None:
        from ..engine.devices import resolve_device, resolve_precision
        from ..engine.runner import load_trained_model

        self.device = resolve_device(device)
        self.precision = resolve_precision(precision, self.device)
        self.model, self.info = load_trained_model(checkpoint, self.device)
        self.batch_size = batch_size
        self.index: PlaceIndex | None = None

    def describe_paths(self, paths: list[str], progress: str | None = None) -> np.ndarray:
        from ..engine.describe import compute_descriptors

        return compute_descriptors(self.model, list(paths), self.device, self.batch_size,
                                   self.precision, progress=progress)

    @torch.no_grad()
    def describe(self, clouds: np.ndarray) -> np.ndarray:
        """Descriptors of in-memory clouds, (N, 3) or (B, N, 3)."""
        from ..engine.devices import autocast
        from ..models.base import Backbone

        batch = torch.as_tensor(np.asarray(clouds, dtype=np.float32))
        if batch.dim() == 2:
            batch = batch[None]
        Backbone.check_input(batch, None, 0)
        with autocast(self.precision, self.device):
            return self.model(batch.to(self.device)).float().cpu().numpy()

    def build_map(self, paths: list[str], positions: np.ndarray, progress: str | None = "map") -> PlaceIndex:
        self.index = PlaceIndex(self.describe_paths(paths, progress), list(map(str, paths)),
                                np.asarray(positions, dtype=np.float64).reshape(-1, 2))
        return self.index

    def build_map_from_pickle(self, database_pickle: str | Path, root: str | Path | None = None,
                              run: int | None = None, progress: str | None = "map") -> PlaceIndex:
        """A map from an evaluation database pickle: every run, or only ``run``."""
        from ..data.benchmark import load_database_runs
        from ..errors import DataError

        runs = load_database_runs(database_pickle, root=root)
        if run is not None:
            if not 0 <= run < len(runs):
                raise DataError(f"{database_pickle}: no run {run} (the database has {len(runs)} runs)")
            runs = [runs[run]]
        paths = [p for r in runs for p in r.paths]
        positions = np.concatenate([r.positions for r in runs], axis=0)
        return self.build_map(paths, positions, progress)

    def recognise(self, cloud, k: int = 5) -> list[dict]:
        """The ``k`` nearest places of one cloud (an array or a path).

        The cloud must be a benchmark submap like the map's (4096 normalised points): a raw or
        metric cloud is refused, naming it, instead of answering with a wrong place."""
        from ..data.clouds import check_submap, read_submap

        if self.index is None:
            raise RuntimeError("no map: call build_map / build_map_from_pickle or set .index first")
        if isinstance(cloud, (str, Path)):
            cloud = read_submap(cloud)
        else:
            cloud = check_submap(np.asarray(cloud, dtype=np.float32), "the query cloud")
        return self.index.search(self.describe(cloud), k)[0]
