"""Submap paths as the benchmark pickles store them, resolved on this machine and written back.

A relative stored path is joined to ``root``; an absolute one from another machine
(``/home/someone/benchmark_datasets/oxford/run/pointcloud_20m/123.bin``, POSIX or Windows) is
resolved by the longest suffix of its components that exists under ``root``. Written pickles
store paths relative to ``root``, in POSIX form.
"""

from __future__ import annotations

import os
import re
from pathlib import Path, PurePosixPath, PureWindowsPath
from typing import Any, Optional

from ..errors import DataError
from .clouds import PathLike, safe_is_file

__all__ = ["PathResolver", "relative_to_root", "default_root"]

_WINDOWS_ABS = re.compile(r"^[A-Za-z]:[\\/]")


def _split_stored(stored: str) -> tuple[bool, tuple[str, ...]]:
    """(is_absolute, components) of a stored path, POSIX or Windows style."""
    if _WINDOWS_ABS.match(stored) or ("\\" in stored and "/" not in stored):
        win = PureWindowsPath(stored)
        parts = win.parts[1:] if win.anchor else win.parts
        return bool(win.anchor), tuple(parts)
    posix = PurePosixPath(stored)
    parts = posix.parts[1:] if posix.is_absolute() else posix.parts
    return posix.is_absolute(), tuple(part for part in parts if part not in ("", "."))


class PathResolver:
    """Resolve stored submap paths under ``root`` (see the module docstring); caches the prefix found."""

    def __init__(self, root: PathLike, source: PathLike, check_files: bool = True) -> None:
        self.root = Path(root).expanduser()
        self.source = str(source)
        self.check_files = check_files
        self._strip_cache: dict[tuple[str, ...], int] = {}

    def resolve(self, stored: Any, what: str) -> str:
        if isinstance(stored, bytes):
            stored = stored.decode("utf-8", errors="replace")
        if not isinstance(stored, (str, Path)) or not str(stored):
            raise DataError(f"{self.source}: {what}: expected a path string, got {stored!r}")
        stored = str(stored)
        absolute, parts = _split_stored(stored)
        if not parts:
            raise DataError(f"{self.source}: {what}: empty path {stored!r}")
        if absolute and safe_is_file(Path(stored)):
            return stored
        candidates: list[Path] = [] if absolute else [self.root.joinpath(*parts)]
        for prefix, strip in self._strip_cache.items():  # the prefix that worked for earlier paths
            if parts[: len(prefix)] == prefix and strip < len(parts):
                candidates.append(self.root.joinpath(*parts[strip:]))
        for candidate in candidates:
            if safe_is_file(candidate):
                return str(candidate)
        first = 0 if not absolute else 1
        for strip in range(first, len(parts)):
            candidate = self.root.joinpath(*parts[strip:])
            if safe_is_file(candidate):
                if strip > 0:
                    self._strip_cache[parts[:strip]] = strip
                return str(candidate)
        if not self.check_files:
            return str(self.root.joinpath(*parts)) if not absolute else stored
        raise DataError(
            f"{self.source}: {what}: submap file {stored!r} not found under root {self.root} "
            f"(tried the path and every suffix of it)")


def relative_to_root(path: str, root: Optional[PathLike], where: str) -> str:
    """``path`` as a pickle stores it: relative to ``root``, in POSIX form.

    A relative ``path`` that names a file under ``root`` as it stands is relative to ``root``
    already and kept. Otherwise it is read as a path on this machine, relative to the working
    directory (as the loaders give them: ``root / stored``), and stored relative to ``root`` when
    it lies under it (spelt as given: symbolic links are not followed); else kept. An absolute
    one must lie under ``root``.
    """
    if root is None:
        return str(path)
    root_p = Path(root).expanduser()
    p = Path(path)
    if not p.is_absolute():
        kept = PurePosixPath(*p.parts).as_posix() if p.parts else str(path)
        if safe_is_file(root_p / p):
            return kept
        # the same folder spelt from the working directory: a data set generated or prepared
        # into `data/x` stores `runs/...`, not `data/x/runs/...`
        for base, candidate in ((root_p, p), (Path(os.path.abspath(root_p)), Path(os.path.abspath(p)))):
            try:
                return candidate.relative_to(base).as_posix()
            except ValueError:
                continue
        return kept
    for base, candidate in ((root_p, p), (root_p.resolve(), p), (root_p.resolve(), p.resolve())):
        try:
            return candidate.relative_to(base).as_posix()
        except ValueError:
            continue
    raise DataError(f"{where}: path {path} is not inside root {root_p}")


def default_root(pickle_path: PathLike, root: Optional[PathLike]) -> Path:
    return Path(root) if root is not None else Path(pickle_path).parent
