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
  instance ``__dict__``. We never import that module: the name maps to :class:`PickledTrainingTuple`,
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

Paths stored in pickles are resolved under ``root`` (default: the pickle's folder) by
:mod:`.stored_paths`. With ``check_files=False`` a path that cannot be found is returned joined to
``root`` (relative) or unchanged (absolute) instead of raising.

Pickles are code: every one is read through :func:`.safe_pickle.safe_load_pickle`, the package's
only pickle reader (an allow-list unpickler).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import PurePosixPath
from typing import Any, Literal, Optional, Sequence

import numpy as np

from ..errors import DataError
from .clouds import PathLike
from .safe_pickle import PickledTrainingTuple, UnsafePickleError, dump_pickle, safe_load_pickle
from .stored_paths import PathResolver, default_root, relative_to_root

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
    resolver = PathResolver(default_root(pickle_path, root), source, check_files)
    tuples: list[TrainingTuple] = []
    isolated = 0
    for key, entry in items:
        where = f"tuple {key}"
        if isinstance(entry, PickledTrainingTuple):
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
            "query": relative_to_root(t.path, root, f"{source}: tuple {i}"),
            "positives": positives,
            "non_negatives": non_negatives,
            "northing": float(position[0]),
            "easting": float(position[1]),
            "timestamp": int(t.timestamp),
        }
        if include_negatives:
            entry["negatives"] = np.setdiff1d(all_ids, non_negatives, assume_unique=True)
        out[i] = entry
    dump_pickle(pickle_path, out)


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
    resolver = PathResolver(default_root(database_pickle, root), db_source, check_files)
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
    q_resolver = PathResolver(default_root(query_pickle, root), q_source, check_files)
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
    resolver = PathResolver(default_root(database_pickle, root), source, check_files)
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
        entry: dict[Any, Any] = {"query": relative_to_root(path, root, f"{where} entry {k}"),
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
        dump_pickle(database_pickle, _run_entries(run, root, f"{db_source}: run 0"))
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
    dump_pickle(database_pickle, database)
    dump_pickle(query_pickle, queries)
