"""Benchmark pickles: training tuples and evaluation sets, read through an allow-list unpickler.

Training pickles come in two flavours (REFERENCE.md section 1), both read by
:func:`load_training_tuples`:

* PointNetVLAD: ``{i: {"query": path, "positives": [...], "negatives": [...]}}``, optionally with
  ``"non_negatives"``, ``"northing"``, ``"easting"``, ``"timestamp"`` (our writer adds them).
  Without ``non_negatives`` they are the complement of ``negatives`` over all indices (so they
  include the tuple itself). Without ``northing``/``easting`` the position is NaN (the sibling CSV
  is not consulted). Without ``timestamp`` it is the file name's stem when that is an integer
  (benchmark submaps are named by timestamp), else -1.
* MinkLoc3D / InCloud / LifelongPR: ``{i: TrainingTuple(id, timestamp, rel_scan_filepath,
  positives, non_negatives, position)}`` pickled as ``datasets.oxford.TrainingTuple``, a plain class
  whose ``__init__`` stores its arguments as attributes; the pickle holds the class name and the
  instance ``__dict__``. We never import that module: the name maps to :class:`_PickledTrainingTuple`,
  a stand-in that only records the state.

Entries without positives (PointNetVLAD's ``construct_query_dict`` writes them for isolated submaps)
are loaded as they are: they are never anchors, as in the public trainers, but still serve as the
other tuples' positives and negatives. One warning line gives their count.

Evaluation pickles (:func:`load_evaluation_sets`):

* multi-session (PointNetVLAD protocol; Oxford, In-house): a database pickle and a query pickle, each a
  list over runs of ``{k: {"query": path, "northing": float, "easting": float}}`` (``"timestamp"``
  optional). A query entry of run ``j`` also holds, for every other run ``i != j``, the key ``i`` ->
  list of indices of run ``i``'s database within 25 m (its true neighbours).
* single-session (MulRan, as InCloud's ``generating_queries/MulRan/generate_test.py`` writes it): one
  pickle ``{k: {"query": path, "northing": float, "easting": float, "timestamp": float seconds}}`` for
  one run in chronological order; no query pickle. Our writer uses the same layout (a one-element list
  of such a dict is accepted too).

Paths stored in pickles are resolved under ``root`` (default: the pickle's folder): a relative path is
joined to ``root``; an absolute path from another machine (``/home/someone/benchmark_datasets/oxford/
run/pointcloud_20m/123.bin``) is resolved by the longest suffix of its components that exists under
``root``. With ``check_files=False`` a path that cannot be found is returned joined to ``root``
(relative) or unchanged (absolute) instead of raising.

Pickles are code: :func:`safe_load_pickle` is the only pickle reader of the package. It resolves only
the globals needed for numpy arrays and scalars, plain containers and the TrainingTuple stand-in;
any other global raises :class:`UnsafePickleError` before anything is called.
"""

from __future__ import annotations

import io
import logging
import pickle
import re
from dataclasses import dataclass
from pathlib import Path, PurePosixPath, PureWindowsPath
from typing import Any, Literal, Optional, Sequence

import numpy as np

from ..errors import DataError
from .clouds import PathLike, atomic_open, safe_is_file

log = logging.getLogger(__name__)

__all__ = [
    "TrainingTuple", "EvaluationRun", "EvaluationSets", "UnsafePickleError", "safe_load_pickle",
    "load_training_tuples", "write_training_tuples", "load_evaluation_sets", "write_evaluation_sets",
    "PathResolver",
]


# --------------------------------------------------------------------------------------------
# data classes
# --------------------------------------------------------------------------------------------


@dataclass
class TrainingTuple:
    """One training submap: its index, timestamp, resolved path, positives and non-negatives.

    ``positives`` (within the positive radius, self excluded) and ``non_negatives`` (within the
    negative radius, self included) are sorted int64 index arrays; ``position`` is
    ``[northing, easting]`` in metres (NaN when the pickle does not store it).
    """

    id: int
    timestamp: int
    path: str
    positives: np.ndarray
    non_negatives: np.ndarray
    position: np.ndarray


@dataclass
class EvaluationRun:
    """One run of an evaluation set: submap paths, (n, 2) northing/easting, optional timestamps."""

    paths: list[str]
    positions: np.ndarray
    timestamps: Optional[np.ndarray] = None

    def __len__(self) -> int:
        return len(self.paths)


@dataclass
class EvaluationSets:
    """Evaluation sets of an environment.

    multi-session: ``database[i]`` and ``queries[j]`` are runs; ``true_neighbours[j][k]`` maps every
    other run ``i`` to the indices of ``database[i]`` within the true-neighbour radius of query ``k``
    of run ``j``. single-session: ``database`` holds the one run (timestamps in seconds, chronological),
    ``queries`` and ``true_neighbours`` are None.
    """

    mode: Literal["multi-session", "single-session"]
    database: list[EvaluationRun]
    queries: Optional[list[EvaluationRun]] = None
    true_neighbours: Optional[list[list[dict[int, np.ndarray]]]] = None


# --------------------------------------------------------------------------------------------
# allow-list unpickler
# --------------------------------------------------------------------------------------------


class UnsafePickleError(DataError):
    """A pickle refers to a global outside the allow-list (it could run code on load)."""


class _PickledTrainingTuple:
    """Stand-in for ``datasets.oxford.TrainingTuple``: records the pickled state, runs nothing."""

    __slots__ = ("state", "args")

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        # Reached only if a pickle calls the class (REDUCE); keep the arguments as data.
        names = ("id", "timestamp", "rel_scan_filepath", "positives", "non_negatives", "position")
        self.args = args
        self.state = dict(zip(names, args))
        self.state.update(kwargs)

    def __setstate__(self, state: Any) -> None:
        if isinstance(state, tuple) and len(state) == 2:  # (dict state, slot state)
            merged: dict = {}
            for part in state:
                if part is not None:
                    if not isinstance(part, dict):
                        raise pickle.UnpicklingError("TrainingTuple state must be a dict")
                    merged.update(part)
            state = merged
        if not isinstance(state, dict):
            raise pickle.UnpicklingError(f"TrainingTuple state must be a dict, got {type(state).__name__}")
        if not hasattr(self, "state"):
            self.state = {}
            self.args = ()
        self.state.update(state)


class _Sealed:
    """A Python function handed to the unpickler without its mutable attributes.

    A pickle's BUILD opcode can set attributes on any object it holds (``__defaults__`` of a plain
    function, say); this wrapper has no ``__dict__`` and refuses state, so the allow-listed helpers
    cannot be altered by a pickle.
    """

    __slots__ = ("_fn",)

    def __init__(self, fn: Any) -> None:
        object.__setattr__(self, "_fn", fn)

    def __call__(self, *args: Any) -> Any:
        return self._fn(*args)

    def __setattr__(self, name: str, value: Any) -> None:
        raise pickle.UnpicklingError("allow-listed pickle helpers cannot be modified")

    def __setstate__(self, state: Any) -> None:
        raise pickle.UnpicklingError("allow-listed pickle helpers cannot be modified")


def _safe_reconstructor(cls: Any, base: Any, state: Any) -> Any:
    """``copyreg._reconstructor`` limited to the TrainingTuple stand-in on top of ``object``."""
    if cls is not _PickledTrainingTuple or base is not object or state is not None:
        raise pickle.UnpicklingError(
            "copyreg._reconstructor is allowed only for datasets.oxford.TrainingTuple on object")
    return _PickledTrainingTuple.__new__(_PickledTrainingTuple)


def _safe_codecs_encode(text: Any, encoding: str = "utf-8", errors: str = "strict") -> bytes:
    """``_codecs.encode`` as protocol 0-2 pickles use it for bytes: latin-1 text only."""
    if not isinstance(text, str) or str(encoding).lower().replace("-", "").replace("_", "") not in (
            "latin1", "iso88591"):
        raise pickle.UnpicklingError("_codecs.encode is allowed only for latin-1 text")
    return text.encode("latin-1", errors="strict")


def _no_size_argument(kind: type) -> Any:
    """``bytes`` / ``bytearray`` as pickles call them (from data), never ``bytes(10**12)``: a size
    argument would allocate that many zero bytes."""
    def build(*args: Any) -> Any:
        if args and isinstance(args[0], int):
            raise pickle.UnpicklingError(f"{kind.__name__}() of a size is refused (allocates memory)")
        return kind(*args)

    return _Sealed(build)


def _small_reconstruct(reconstruct: Any) -> Any:
    """numpy's ``_reconstruct`` as its pickles call it: an ndarray of shape (0,) whose data comes
    from ``__setstate__`` (checked against the shape there); a large shape would allocate."""
    def build(subtype: Any, shape: Any, dtype: Any) -> Any:
        if subtype is not np.ndarray or tuple(shape) not in ((0,), ()):
            raise pickle.UnpicklingError("numpy _reconstruct is allowed only for an empty ndarray")
        return reconstruct(subtype, shape, dtype)

    return _Sealed(build)


def _numpy_globals() -> dict[tuple[str, str], Any]:
    try:
        from numpy._core import multiarray as _ma  # numpy >= 2
        from numpy._core import numeric as _num
    except ImportError:  # pragma: no cover - numpy 1.x
        from numpy.core import multiarray as _ma  # type: ignore[no-redef]
        from numpy.core import numeric as _num  # type: ignore[no-redef]
    table: dict[tuple[str, str], Any] = {("numpy", "ndarray"): np.ndarray, ("numpy", "dtype"): np.dtype}
    for module in ("numpy.core.multiarray", "numpy._core.multiarray"):
        table[(module, "_reconstruct")] = _small_reconstruct(_ma._reconstruct)
        table[(module, "scalar")] = _ma.scalar
    for module in ("numpy.core.numeric", "numpy._core.numeric"):
        table[(module, "_frombuffer")] = _Sealed(_num._frombuffer)
    return table


_BUILTIN_CONTAINERS = ("dict", "list", "tuple", "set", "frozenset", "bytearray", "bytes", "str", "int",
                       "float", "complex", "bool")

TRAINING_TUPLE_GLOBALS = ("datasets.oxford.TrainingTuple", "datasets.base_datasets.TrainingTuple",
                          "__main__.TrainingTuple")
"""Class names under which the public scripts pickled their TrainingTuple (all mapped to the stand-in)."""

_ALLOWED: dict[tuple[str, str], Any] = {}
_PY2_MODULES = {"copy_reg": "copyreg", "__builtin__": "builtins"}
_PY2_BUILTINS = {"unicode": "str", "long": "int"}


def _allowed() -> dict[tuple[str, str], Any]:
    if not _ALLOWED:
        table = _numpy_globals()
        import builtins
        import collections

        for name in _BUILTIN_CONTAINERS:
            table[("builtins", name)] = getattr(builtins, name)
        for kind in (bytes, bytearray):
            table[("builtins", kind.__name__)] = _no_size_argument(kind)
        table[("collections", "OrderedDict")] = collections.OrderedDict
        table[("copyreg", "_reconstructor")] = _Sealed(_safe_reconstructor)
        table[("builtins", "object")] = object  # only meaningful as _reconstructor's base
        table[("_codecs", "encode")] = _Sealed(_safe_codecs_encode)
        for dotted in TRAINING_TUPLE_GLOBALS:
            module, _, name = dotted.rpartition(".")
            table[(module, name)] = _PickledTrainingTuple
        _ALLOWED.update(table)
    return _ALLOWED


class _AllowListUnpickler(pickle.Unpickler):
    def __init__(self, handle: Any, source: str) -> None:
        super().__init__(handle, encoding="latin1")  # latin1: Python 2 numpy pickles
        self._source = source

    def find_class(self, module: str, name: str) -> Any:
        # Python 2 names (also written by Python 3 for protocols 0-2): map them as pickle's
        # fix_imports does, which an overridden find_class bypasses.
        py3_module = _PY2_MODULES.get(module, module)
        py3_name = _PY2_BUILTINS.get(name, name) if py3_module == "builtins" else name
        found = _allowed().get((py3_module, py3_name))
        if found is None:
            raise UnsafePickleError(
                f"{self._source}: refused global '{module}.{name}': the pickle refers to code outside "
                f"the allow-list (numpy arrays, plain containers, datasets.oxford.TrainingTuple); "
                f"nothing was run")
        return found

    def persistent_load(self, pid: Any) -> Any:
        raise UnsafePickleError(f"{self._source}: refused persistent id {pid!r}; nothing was run")


def safe_load_pickle(path: PathLike) -> Any:
    """Load a pickle allowing only numpy arrays/scalars, plain containers and TrainingTuple objects.

    TrainingTuple objects come back as stand-ins with a ``state`` dict (their pickled attributes).
    Raises :class:`UnsafePickleError` naming the refused global and the file, or
    :class:`~lifelongpr.errors.DataError` for a missing or corrupt file.
    """
    p = Path(path)
    if not p.is_file():
        raise DataError(f"{p}: pickle file not found")
    try:
        # read from memory: a length field of 10^12 then asks io.BytesIO for at most what the file
        # holds, where a file object's read(n) would allocate n bytes first
        with open(p, "rb") as handle:
            data = handle.read()
        return _AllowListUnpickler(io.BytesIO(data), str(p)).load()
    except UnsafePickleError:
        raise
    except DataError:
        raise
    except Exception as exc:  # UnpicklingError, EOFError, TypeError from a crafted stream, ...
        raise DataError(f"{p}: cannot read pickle ({type(exc).__name__}: {exc})") from exc


def _dump_pickle(path: PathLike, obj: Any) -> None:
    with atomic_open(path, "wb") as handle:
        pickle.dump(obj, handle, protocol=4)


# --------------------------------------------------------------------------------------------
# path resolution
# --------------------------------------------------------------------------------------------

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


def _relative_to_root(path: str, root: Optional[PathLike], where: str) -> str:
    if root is None:
        return str(path)
    root_p = Path(root).expanduser()
    p = Path(path)
    if not p.is_absolute():
        return PurePosixPath(*p.parts).as_posix() if p.parts else str(path)
    for base, candidate in ((root_p, p), (root_p.resolve(), p), (root_p.resolve(), p.resolve())):
        try:
            return candidate.relative_to(base).as_posix()
        except ValueError:
            continue
    raise DataError(f"{where}: path {path} is not inside root {root_p}")


def _default_root(pickle_path: PathLike, root: Optional[PathLike]) -> Path:
    return Path(root) if root is not None else Path(pickle_path).parent


# --------------------------------------------------------------------------------------------
# training tuples
# --------------------------------------------------------------------------------------------


def _index_array(value: Any, n: int, source: str, what: str) -> np.ndarray:
    try:
        arr = np.asarray(list(value) if isinstance(value, (set, frozenset)) else value)
    except Exception as exc:
        raise DataError(f"{source}: {what}: expected a list of indices ({exc})") from exc
    if arr.size == 0:
        return np.zeros(0, dtype=np.int64)
    if arr.dtype == object:
        try:
            arr = arr.astype(np.int64)
        except (TypeError, ValueError, OverflowError) as exc:
            raise DataError(f"{source}: {what}: expected integer indices") from exc
    if arr.ndim != 1 or arr.dtype.kind not in "iu":
        raise DataError(f"{source}: {what}: expected a 1-d list of integer indices, got "
                        f"dtype {arr.dtype} shape {arr.shape}")
    arr = arr.astype(np.int64)
    if arr.min() < 0 or arr.max() >= n:
        raise DataError(f"{source}: {what}: index out of range 0..{n - 1}")
    return np.unique(arr)  # sorted, no duplicates


def _number(value: Any, source: str, what: str) -> float:
    try:
        out = float(value)
    except (TypeError, ValueError, OverflowError):
        raise DataError(f"{source}: {what}: expected a number, got {_short(value)}") from None
    return out


def _integer(value: Any, source: str, what: str) -> int:
    """An integer field (a float of integral value is accepted, as Python 2 pickles store them)."""
    number = _number(value, source, what)
    if not np.isfinite(number) or number != int(number):
        raise DataError(f"{source}: {what}: expected an integer, got {_short(value)}")
    return int(value) if isinstance(value, (int, np.integer)) else int(number)


def _short(value: Any, limit: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[:limit] + "..."


def _timestamp_from_path(path: str) -> int:
    stem = PurePosixPath(str(path).replace("\\", "/")).stem
    return int(stem) if stem.isascii() and stem.isdigit() else -1


def _sorted_entries(data: Any, source: str) -> list[tuple[int, Any]]:
    if isinstance(data, list):
        items = list(enumerate(data))
    elif isinstance(data, dict):
        items = []
        for key, value in data.items():
            if isinstance(key, (bool, np.bool_)) or not isinstance(key, (int, np.integer)):
                raise DataError(f"{source}: expected integer keys 0..n-1, got key {key!r}")
            items.append((int(key), value))
        items.sort(key=lambda kv: kv[0])
    else:
        raise DataError(f"{source}: expected a dict {{index: entry}}, got {type(data).__name__}")
    keys = [k for k, _ in items]
    if keys != list(range(len(keys))):
        raise DataError(f"{source}: expected consecutive integer keys 0..{len(keys) - 1}")
    return items


def load_training_tuples(pickle_path: PathLike, root: Optional[PathLike] = None,
                         check_files: bool = True) -> list[TrainingTuple]:
    """Read a training pickle of either flavour (see the module docstring) into TrainingTuples.

    ``root``: the folder stored paths are relative to (default: the pickle's folder); absolute paths
    from another machine are resolved by their longest suffix existing under it. ``check_files``:
    raise a DataError naming the pickle, the tuple id and the file when a submap is missing.
    """
    source = str(pickle_path)
    data = safe_load_pickle(pickle_path)
    items = _sorted_entries(data, source)
    n = len(items)
    if n == 0:
        raise DataError(f"{source}: the training pickle holds no tuples")
    resolver = PathResolver(_default_root(pickle_path, root), source, check_files)
    tuples: list[TrainingTuple] = []
    isolated = 0
    for key, entry in items:
        where = f"tuple {key}"
        if isinstance(entry, _PickledTrainingTuple):
            state = entry.state
            missing = [f for f in ("rel_scan_filepath", "positives", "non_negatives") if f not in state]
            if missing:
                raise DataError(f"{source}: {where}: TrainingTuple lacks fields {missing}")
            stored_id = state.get("id", key)
            if _integer(stored_id, source, f"{where} field 'id'") != key:
                raise DataError(f"{source}: {where}: TrainingTuple id {stored_id} differs from its key {key}")
            stored_path = state["rel_scan_filepath"]
            positives = _index_array(state["positives"], n, source, f"{where} field 'positives'")
            non_negatives = _index_array(state["non_negatives"], n, source, f"{where} field 'non_negatives'")
            position_raw = state.get("position")
            if position_raw is None:
                position = np.full(2, np.nan)
            else:
                try:
                    position = np.asarray(position_raw, dtype=np.float64).reshape(-1)
                except (TypeError, ValueError) as exc:
                    raise DataError(f"{source}: {where} field 'position': expected 2 numbers") from exc
                if position.shape != (2,):
                    raise DataError(f"{source}: {where} field 'position': expected [northing, easting], "
                                    f"got shape {position.shape}")
            ts_raw = state.get("timestamp")
            timestamp = (_integer(ts_raw, source, f"{where} field 'timestamp'") if ts_raw is not None
                         else _timestamp_from_path(str(stored_path)))
        elif isinstance(entry, dict):
            if "query" not in entry or "positives" not in entry:
                raise DataError(f"{source}: {where}: expected keys 'query' and 'positives', "
                                f"got {sorted(map(str, entry))}")
            stored_path = entry["query"]
            positives = _index_array(entry["positives"], n, source, f"{where} field 'positives'")
            if "non_negatives" in entry:
                non_negatives = _index_array(entry["non_negatives"], n, source, f"{where} field 'non_negatives'")
            elif "negatives" in entry:
                negatives = _index_array(entry["negatives"], n, source, f"{where} field 'negatives'")
                keep = np.ones(n, dtype=bool)
                keep[negatives] = False
                non_negatives = np.flatnonzero(keep).astype(np.int64)
            else:
                raise DataError(f"{source}: {where}: expected 'negatives' or 'non_negatives'")
            if "northing" in entry and "easting" in entry:
                position = np.array([_number(entry["northing"], source, f"{where} field 'northing'"),
                                     _number(entry["easting"], source, f"{where} field 'easting'")])
            else:
                position = np.full(2, np.nan)
            if entry.get("timestamp") is not None:
                timestamp = _integer(entry["timestamp"], source, f"{where} field 'timestamp'")
            else:
                timestamp = _timestamp_from_path(str(stored_path))
        else:
            raise DataError(f"{source}: {where}: expected a dict or a TrainingTuple, got {type(entry).__name__}")
        positives = positives[positives != key]
        if positives.size == 0:
            isolated += 1
        path = resolver.resolve(stored_path, where)
        tuples.append(TrainingTuple(id=key, timestamp=timestamp, path=path, positives=positives,
                                    non_negatives=non_negatives, position=position))
    if isolated:
        # PointNetVLAD's construct_query_dict writes such entries; the public trainers skip them as
        # anchors, and so does our sampler (they still serve as others' positives and negatives)
        log.warning("%s: %d of %d training tuples have no positives: they are never anchors, only "
                    "others' positives and negatives", source, isolated, n)
    return tuples


def write_training_tuples(pickle_path: PathLike, tuples: Sequence[TrainingTuple],
                          root: Optional[PathLike] = None, include_negatives: bool = True) -> None:
    """Write tuples as a PointNetVLAD-flavour pickle (plain builtins + numpy int64 arrays), atomically.

    Entries: ``{"query", "positives", "negatives", "non_negatives", "northing", "easting",
    "timestamp"}``; paths relative to ``root`` when given (a path outside it is an error).
    ``negatives`` (the complement of ``non_negatives``) grows as n^2 over a data set:
    ``include_negatives=False`` leaves it out (our reader does not need it).
    """
    source = str(pickle_path)
    n = len(tuples)
    all_ids = np.arange(n, dtype=np.int64)
    out: dict[int, dict[str, Any]] = {}
    for i, t in enumerate(tuples):
        if int(t.id) != i:
            raise DataError(f"{source}: tuple at position {i} has id {t.id}; ids must be 0..n-1 in order")
        positives = _index_array(t.positives, n, source, f"tuple {i} field 'positives'")
        if positives.size == 0:
            raise DataError(f"{source}: tuple {i} has no positives")
        non_negatives = _index_array(t.non_negatives, n, source, f"tuple {i} field 'non_negatives'")
        position = np.asarray(t.position, dtype=np.float64).reshape(-1)
        if position.shape != (2,):
            raise DataError(f"{source}: tuple {i} field 'position': expected [northing, easting]")
        entry: dict[str, Any] = {
            "query": _relative_to_root(t.path, root, f"{source}: tuple {i}"),
            "positives": positives,
            "non_negatives": non_negatives,
            "northing": float(position[0]),
            "easting": float(position[1]),
            "timestamp": int(t.timestamp),
        }
        if include_negatives:
            entry["negatives"] = np.setdiff1d(all_ids, non_negatives, assume_unique=True)
        out[i] = entry
    _dump_pickle(pickle_path, out)


# --------------------------------------------------------------------------------------------
# evaluation sets
# --------------------------------------------------------------------------------------------


def _parse_run(run: Any, source: str, where: str, resolver: PathResolver, own_index: Optional[int],
               n_runs: int, db_sizes: Optional[Sequence[int]]) -> tuple[EvaluationRun, list[dict[int, np.ndarray]]]:
    items = _sorted_entries(run, f"{source}: {where}")
    paths: list[str] = []
    positions = np.zeros((len(items), 2), dtype=np.float64)
    timestamps: list[Any] = []
    neighbours: list[dict[int, np.ndarray]] = []
    for k, entry in items:
        here = f"{where} entry {k}"
        if not isinstance(entry, dict):
            raise DataError(f"{source}: {here}: expected a dict, got {type(entry).__name__}")
        for field in ("query", "northing", "easting"):
            if field not in entry:
                raise DataError(f"{source}: {here}: missing field {field!r}")
        paths.append(resolver.resolve(entry["query"], here))
        positions[k, 0] = _number(entry["northing"], source, f"{here} field 'northing'")
        positions[k, 1] = _number(entry["easting"], source, f"{here} field 'easting'")
        if not np.isfinite(positions[k]).all():
            raise DataError(f"{source}: {here}: northing/easting must be finite")
        timestamps.append(entry.get("timestamp"))
        if db_sizes is not None:
            found: dict[int, np.ndarray] = {}
            for i in range(n_runs):
                if i == own_index:
                    continue
                if i not in entry:
                    raise DataError(f"{source}: {here}: missing key {i} (true neighbours in database run {i})")
                found[i] = _index_array(entry[i], db_sizes[i], source, f"{here} key {i}")
            neighbours.append(found)
    if timestamps and all(t is not None for t in timestamps):
        values = [_number(t, source, f"{where} field 'timestamp'") for t in timestamps]
        if all(isinstance(t, (int, np.integer)) and -2**63 <= int(t) < 2**63 for t in timestamps):
            ts_arr: Optional[np.ndarray] = np.asarray([int(t) for t in timestamps], dtype=np.int64)
        else:
            ts_arr = np.asarray(values, dtype=np.float64)
    else:
        ts_arr = None
    return EvaluationRun(paths=paths, positions=positions, timestamps=ts_arr), neighbours


def load_evaluation_sets(database_pickle: PathLike, query_pickle: Optional[PathLike] = None,
                         root: Optional[PathLike] = None, check_files: bool = True) -> EvaluationSets:
    """Read evaluation pickles (see the module docstring for both layouts).

    With ``query_pickle`` the sets are multi-session; without it the database pickle is one run
    evaluated single-session (every entry needs a ``timestamp``, in seconds).
    """
    db_source = str(database_pickle)
    db_data = safe_load_pickle(database_pickle)
    resolver = PathResolver(_default_root(database_pickle, root), db_source, check_files)
    if query_pickle is None:
        if isinstance(db_data, list):
            if len(db_data) != 1:
                raise DataError(f"{db_source}: a list of {len(db_data)} runs is a multi-session database: "
                                f"give its query pickle too (single-session expects one run)")
            db_data = db_data[0]
        run, _ = _parse_run(db_data, db_source, "run 0", resolver, None, 1, None)
        if len(run) == 0:
            raise DataError(f"{db_source}: the single-session run holds no submaps")
        if run.timestamps is None:
            raise DataError(f"{db_source}: single-session evaluation needs a 'timestamp' field in every entry")
        return EvaluationSets(mode="single-session", database=[run])
    q_source = str(query_pickle)
    q_data = safe_load_pickle(query_pickle)
    if not isinstance(db_data, list):
        raise DataError(f"{db_source}: expected a list over runs of {{index: entry}} dicts "
                        f"(multi-session database), got {type(db_data).__name__}")
    if not isinstance(q_data, list):
        raise DataError(f"{q_source}: expected a list over runs of {{index: entry}} dicts "
                        f"(multi-session queries), got {type(q_data).__name__}")
    if len(db_data) != len(q_data):
        raise DataError(f"{q_source}: {len(q_data)} query runs but the database {db_source} has "
                        f"{len(db_data)} runs; expected the same number")
    n_runs = len(db_data)
    database = [_parse_run(run, db_source, f"run {i}", resolver, None, n_runs, None)[0]
                for i, run in enumerate(db_data)]
    sizes = [len(run) for run in database]
    q_resolver = PathResolver(_default_root(query_pickle, root), q_source, check_files)
    queries: list[EvaluationRun] = []
    true_neighbours: list[list[dict[int, np.ndarray]]] = []
    for j, run in enumerate(q_data):
        parsed, neighbours = _parse_run(run, q_source, f"run {j}", q_resolver, j, n_runs, sizes)
        queries.append(parsed)
        true_neighbours.append(neighbours)
    return EvaluationSets(mode="multi-session", database=database, queries=queries,
                          true_neighbours=true_neighbours)


def load_database_runs(database_pickle: PathLike, root: Optional[PathLike] = None,
                       check_files: bool = True) -> list[EvaluationRun]:
    """The runs of an evaluation database pickle of either layout, for building a map.

    A multi-session database (a list over runs) gives every run; a single-session one gives its
    one run. Timestamps are kept when present and not required.
    """
    source = str(database_pickle)
    data = safe_load_pickle(database_pickle)
    resolver = PathResolver(_default_root(database_pickle, root), source, check_files)
    runs = data if isinstance(data, list) else [data]
    parsed = [_parse_run(run, source, f"run {i}", resolver, None, len(runs), None)[0]
              for i, run in enumerate(runs)]
    if not any(len(run) for run in parsed):
        raise DataError(f"{source}: the database holds no submaps")
    return parsed


def _run_entries(run: EvaluationRun, root: Optional[PathLike], where: str) -> dict[int, dict[Any, Any]]:
    positions = np.asarray(run.positions, dtype=np.float64)
    if positions.shape != (len(run.paths), 2):
        raise DataError(f"{where}: positions must have shape ({len(run.paths)}, 2), got {positions.shape}")
    if run.timestamps is not None and len(run.timestamps) != len(run.paths):
        raise DataError(f"{where}: {len(run.timestamps)} timestamps for {len(run.paths)} paths")
    entries: dict[int, dict[Any, Any]] = {}
    for k, path in enumerate(run.paths):
        entry: dict[Any, Any] = {"query": _relative_to_root(path, root, f"{where} entry {k}"),
                                 "northing": float(positions[k, 0]), "easting": float(positions[k, 1])}
        if run.timestamps is not None:
            value = np.asarray(run.timestamps)[k]
            entry["timestamp"] = int(value) if np.issubdtype(np.asarray(run.timestamps).dtype, np.integer) \
                else float(value)
        entries[k] = entry
    return entries


def write_evaluation_sets(sets: EvaluationSets, database_pickle: PathLike,
                          query_pickle: Optional[PathLike] = None, root: Optional[PathLike] = None) -> None:
    """Write evaluation sets in the layouts :func:`load_evaluation_sets` reads, atomically.

    multi-session needs ``query_pickle``; single-session writes the one run's dict to
    ``database_pickle`` (InCloud's MulRan layout). Paths relative to ``root`` when given.
    """
    db_source = str(database_pickle)
    if sets.mode == "single-session":
        if query_pickle is not None:
            raise DataError(f"{query_pickle}: single-session sets have no query pickle")
        if len(sets.database) != 1:
            raise DataError(f"{db_source}: single-session sets hold exactly one run, got {len(sets.database)}")
        run = sets.database[0]
        if run.timestamps is None:
            raise DataError(f"{db_source}: single-session run needs timestamps")
        _dump_pickle(database_pickle, _run_entries(run, root, f"{db_source}: run 0"))
        return
    if sets.mode != "multi-session":
        raise DataError(f"{db_source}: unknown evaluation mode {sets.mode!r}; expected multi-session or "
                        f"single-session")
    if query_pickle is None:
        raise DataError(f"{db_source}: multi-session sets need a query pickle path")
    q_source = str(query_pickle)
    if sets.queries is None or sets.true_neighbours is None:
        raise DataError(f"{q_source}: multi-session sets need queries and true_neighbours")
    n_runs = len(sets.database)
    if len(sets.queries) != n_runs or len(sets.true_neighbours) != n_runs:
        raise DataError(f"{q_source}: expected {n_runs} query runs and true-neighbour lists")
    database = [_run_entries(run, root, f"{db_source}: run {i}") for i, run in enumerate(sets.database)]
    sizes = [len(run) for run in sets.database]
    queries = []
    for j, run in enumerate(sets.queries):
        entries = _run_entries(run, root, f"{q_source}: run {j}")
        if len(sets.true_neighbours[j]) != len(run):
            raise DataError(f"{q_source}: run {j}: {len(sets.true_neighbours[j])} true-neighbour dicts "
                            f"for {len(run)} queries")
        for k, neighbours in enumerate(sets.true_neighbours[j]):
            for i in range(n_runs):
                if i == j:
                    continue
                if i not in neighbours:
                    raise DataError(f"{q_source}: run {j} query {k}: missing true neighbours for run {i}")
                idx = _index_array(neighbours[i], sizes[i], q_source, f"run {j} query {k} run {i}")
                entries[k][i] = [int(v) for v in idx]
        queries.append(entries)
    _dump_pickle(database_pickle, database)
    _dump_pickle(query_pickle, queries)
