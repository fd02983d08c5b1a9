"""Place-recognition retrieval metrics of the two published evaluation protocols.

Multi-session (Oxford RobotCar, In-house; the PointNetVLAD protocol as kept by MinkLoc3D and
InCloud, ``eval/evaluate.py`` / ``eval/eval_multisession.py``):

* every ordered pair of runs (database ``i``, queries ``j``), ``i != j``, is evaluated;
* a query with no true neighbour in run ``i`` is skipped;
* Recall@N (N = 1..25) is cumulative: a query counts at N if one of its N nearest database
  embeddings is a true neighbour;
* Recall@1% counts a query if one of its ``max(round(len(db_i) / 100), 1)`` nearest embeddings is
  a true neighbour (Python's ``round``, i.e. halves to even, as the public code);
* each pair gives percentages over its evaluated queries, and the result is the plain mean over
  pairs (not weighted by query count).

Choices where the public code is silent or broken, documented here:

* a pair with an empty database run, an empty query run, or no query with a true neighbour in
  the database run is left out of the mean (the public code divides by zero there); ``pairs``
  reports how many pairs were used. If no pair is usable a :class:`DataError` is raised.
* the public code asks its KD-tree for exactly 25 neighbours, so Recall@1% silently looks at
  only 25 candidates when a run has more than 2550 submaps, and crashes when a run has fewer
  than 25. Here ``max(25, one_percent)`` neighbours are retrieved (clamped to the run size), so
  Recall@1% is exact and small runs work (Recall@N for N above the run size equals Recall@n).

Single-session (MulRan DCC / Riverside; InCloud ``eval/eval_singlesession.py``, itself following
the MinkLoc3D / EgoNN MulRan evaluation), see :func:`singlesession_recall`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import torch

from ..errors import DataError
from .neighbours import nearest_neighbours, squared_distances

NUM_NEIGHBOURS = 25

# at most this many float64 distances per block in the single-session search (32 MiB)
_BLOCK_ELEMENTS = 1 << 22


def one_percent_threshold(database_size: int) -> int:
    """Number of candidates behind Recall@1%: ``max(round(n / 100), 1)`` (round halves to even)."""
    return max(int(round(database_size / 100.0)), 1)


def _embedding_runs(name: str, runs) -> list[np.ndarray]:
    if isinstance(runs, np.ndarray) or not isinstance(runs, Sequence):
        raise DataError(f"multisession_recall: {name} must be a list over runs of (n, d) arrays")
    out = []
    for r, run in enumerate(runs):
        arr = np.asarray(run, dtype=np.float64)
        if arr.ndim == 1 and arr.size == 0:
            arr = arr.reshape(0, 0)
        if arr.ndim != 2:
            raise DataError(f"multisession_recall: {name}[{r}] must be an (n, d) array, got shape {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise DataError(f"multisession_recall: {name}[{r}] contains NaN or infinite values")
        out.append(arr)
    return out


def _true_indices(entry, j: int, q: int, i: int, n_db: int) -> np.ndarray | None:
    """Indices of the true matches of query q of run j in database run i (None when none)."""
    if not isinstance(entry, Mapping):
        raise DataError(f"multisession_recall: true_neighbours[{j}][{q}] must be a dict "
                        f"(database run -> indices), got {type(entry).__name__}")
    found = entry.get(i)
    if found is None:
        return None
    idx = np.asarray(found).reshape(-1)
    if idx.size == 0:
        return None
    if idx.dtype.kind not in "iu":
        if idx.dtype.kind != "f" or not np.all(idx == np.round(idx)):
            raise DataError(f"multisession_recall: true_neighbours[{j}][{q}][{i}] must hold integer indices")
        idx = idx.astype(np.int64)
    low, high = idx.min(), idx.max()
    if low < 0 or high >= n_db:
        raise DataError(f"multisession_recall: true_neighbours[{j}][{q}][{i}] has index "
                        f"{int(high if high >= n_db else low)} outside database run {i} of {n_db} entries")
    return idx


def _first_hits(db: np.ndarray, queries: np.ndarray, truths: list[np.ndarray], k: int,
                search: str) -> np.ndarray:
    """0-based rank of the first true neighbour among the k nearest, or k when there is none."""
    _, indices = nearest_neighbours(db, queries, k, backend=search)
    n_db = len(db)
    first = np.full(len(queries), k, dtype=np.int64)
    chunk = max(1, (1 << 24) // n_db)  # bound the (rows, n_db) truth mask
    for start in range(0, len(queries), chunk):
        part = truths[start:start + chunk]
        mask = np.zeros((len(part), n_db), dtype=bool)
        rows = np.repeat(np.arange(len(part)), [len(t) for t in part])
        mask[rows, np.concatenate(part)] = True
        hit = np.take_along_axis(mask, indices[start:start + chunk], axis=1)
        found = hit.any(axis=1)
        first[start:start + chunk] = np.where(found, hit.argmax(axis=1), k)
    return first


def multisession_recall(database_embeddings, query_embeddings, true_neighbours,
                        search: str = "torch") -> dict:
    """Recall@1, Recall@1% and Recall@N (N = 1..25) of the PointNetVLAD multi-session protocol.

    Args:
        database_embeddings: list over runs of (n_i, d) arrays.
        query_embeddings: list over runs of (m_j, d) arrays (same number of runs).
        true_neighbours: ``true_neighbours[j][k]`` is a dict mapping a database run ``i`` to the
            array of database indices in run ``i`` that are true matches of query ``k`` of run ``j``
            (a missing key means none).
        search: the nearest-neighbour backend (:func:`nearest_neighbours`): exact ``"torch"``
            unless ``"faiss"`` is asked for.

    Returns:
        ``{"recall@1", "recall@1%", "recall@N" (list of 25 floats), "pairs", "queries"}``, recalls
        in percent, the plain mean over the usable (database run, query run) pairs; ``queries`` is
        the number of evaluated queries summed over those pairs.
    """
    dbs = _embedding_runs("database_embeddings", database_embeddings)
    qss = _embedding_runs("query_embeddings", query_embeddings)
    if len(dbs) != len(qss):
        raise DataError(f"multisession_recall: {len(dbs)} database runs but {len(qss)} query runs "
                        "(run i of the database and of the queries must be the same traversal)")
    if isinstance(true_neighbours, np.ndarray) or not isinstance(true_neighbours, Sequence) \
            or len(true_neighbours) != len(qss):
        raise DataError(f"multisession_recall: true_neighbours must be a list over the {len(qss)} query runs")
    dims = {a.shape[1] for a in dbs + qss if len(a)}
    if len(dims) > 1:
        raise DataError(f"multisession_recall: embeddings have different dimensions {sorted(dims)}")
    for j, qs in enumerate(qss):
        if len(true_neighbours[j]) != len(qs):
            raise DataError(f"multisession_recall: true_neighbours[{j}] has {len(true_neighbours[j])} entries "
                            f"but query run {j} has {len(qs)} embeddings")

    ns = np.arange(1, NUM_NEIGHBOURS + 1)
    pair_recall_n, pair_recall_1pc = [], []
    total_queries = 0
    for i, db in enumerate(dbs):
        if len(db) == 0:
            continue
        one_pc = one_percent_threshold(len(db))
        # the evaluated queries of every query run j != i, searched in run i in one go
        counts, blocks, truths = [], [], []
        for j, qs in enumerate(qss):
            if i == j or len(qs) == 0:
                continue
            rows = []
            for q, entry in enumerate(true_neighbours[j]):
                truth = _true_indices(entry, j, q, i, len(db))
                if truth is not None:
                    rows.append(q)
                    truths.append(truth)
            if rows:
                counts.append(len(rows))
                blocks.append(qs[rows])
        if not counts:
            continue
        first = _first_hits(db, np.concatenate(blocks), truths, max(NUM_NEIGHBOURS, one_pc),
                            search)
        for pair_first in np.split(first, np.cumsum(counts)[:-1]):
            n_eval = len(pair_first)
            total_queries += n_eval
            pair_recall_n.append(100.0 * (pair_first[:, None] < ns[None, :]).sum(axis=0) / n_eval)
            pair_recall_1pc.append(100.0 * float((pair_first < one_pc).sum()) / n_eval)
    if not pair_recall_n:
        raise DataError("multisession_recall: no (database run, query run) pair has a query with a "
                        "true neighbour in the database run: nothing to evaluate")
    recall_n = np.mean(np.stack(pair_recall_n), axis=0)
    return {
        "recall@1": float(recall_n[0]),
        "recall@1%": float(np.mean(pair_recall_1pc)),
        "recall@N": [float(x) for x in recall_n],
        "pairs": len(pair_recall_n),
        "queries": int(total_queries),
    }


def _checked(name: str, value, ndim: int, n: int | None = None) -> np.ndarray:
    """A finite float64 array of ``ndim`` dimensions with ``n`` rows (when given)."""
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim != ndim:
        raise DataError(f"singlesession_recall: {name} must be a {ndim}-d array, got shape {arr.shape}")
    if n is not None and len(arr) != n:
        unit = "entries" if ndim == 1 else "rows"
        raise DataError(f"singlesession_recall: {name} has {len(arr)} {unit}, embeddings have {n}")
    if not np.all(np.isfinite(arr)):
        raise DataError(f"singlesession_recall: {name} contains NaN or infinite values")
    return arr


def _vector(name: str, value, n: int | None = None) -> np.ndarray:
    return _checked(name, value, 1, n)


def _matrix(name: str, value, n: int | None = None) -> np.ndarray:
    return _checked(name, value, 2, n)


def f1_max(top1_distance, true_positive, false_positive, revisit) -> float:
    """Maximum F1 over every threshold on the top-1 descriptor distance (exact sweep).

    At threshold ``t`` a query is predicted positive when ``top1_distance < t``; a positive
    prediction is a true positive when ``true_positive`` (top-1 within the revisit radius) and a
    false positive when ``false_positive`` (top-1 beyond the false-positive radius), and counts as
    neither otherwise; a negative prediction of a revisit is a false negative. ``F1 = 2 TP /
    (2 TP + FP + FN)`` (0 when TP = 0). Every distinct threshold is tried, which is the limit of
    the public code's fixed grid (``linspace(0, 1, 1000)``) and does not depend on the scale of
    the descriptors.
    """
    s = np.asarray(top1_distance, dtype=np.float64)
    if s.size == 0:
        return 0.0
    tp = np.asarray(true_positive, dtype=bool)
    fp = np.asarray(false_positive, dtype=bool)
    rev = np.asarray(revisit, dtype=bool)
    _, group = np.unique(s, return_inverse=True)
    groups = int(group.max()) + 1
    tp_cum = np.cumsum(np.bincount(group, weights=tp, minlength=groups))
    fp_cum = np.cumsum(np.bincount(group, weights=fp, minlength=groups))
    rev_pos_cum = np.cumsum(np.bincount(group, weights=rev, minlength=groups))
    fn = rev.sum() - rev_pos_cum
    denom = 2.0 * tp_cum + fp_cum + fn
    f1 = np.where(tp_cum > 0, 2.0 * tp_cum / np.maximum(denom, 1e-300), 0.0)
    return float(f1.max())


def singlesession_recall(embeddings, positions, timestamps, time_window: float = 90,
                         revisit_radius: float = 10, false_positive_radius: float = 20) -> dict:
    """Recall@1 and F1max of the MulRan single-session protocol (revisits within one run).

    Args:
        embeddings: (n, d) descriptors of the run's scans.
        positions: (n, 2) metric positions (northing, easting; any extra columns are used too).
        timestamps: (n,) times in **seconds** (convert microsecond stamps before calling).
        time_window: queries in the first ``time_window`` seconds of the run are skipped, and
            the database of a query is every scan at least ``time_window`` seconds older.
        revisit_radius: a query is a revisit when a database scan lies closer than this (metres);
            a top-1 closer than this is correct.
        false_positive_radius: a positive prediction whose top-1 lies farther than this is a
            false positive; one between the two radii counts as neither (as the public code).

    Returns:
        ``{"recall@1" (percent; NaN when there are no revisits), "F1max" (in [0, 1]),
        "revisits", "queries"}``.

    Semantics follow InCloud's ``eval_singlesession.py`` (the MinkLoc3D/EgoNN MulRan protocol):
    strict ``<`` for the revisit and correctness tests, strict ``>`` for false positives, the
    run start is the earliest timestamp, a query is evaluated when ``t_q - t_0 >= time_window``.
    Two deliberate differences: the database is exactly the scans with ``t <= t_q -
    time_window`` (the public code also includes the first scan newer than that, an
    off-by-one), and Recall@1 is in percent (it returns a fraction). Nearest neighbours are
    exact, ties go to the older (lower-index) scan.
    """
    emb = _matrix("embeddings", embeddings)
    n = len(emb)
    pos = _matrix("positions", positions, n)
    ts = _vector("timestamps", timestamps, n)
    for name, value in (("time_window", time_window), ("revisit_radius", revisit_radius),
                        ("false_positive_radius", false_positive_radius)):
        if not np.isfinite(value) or value < 0:
            raise DataError(f"singlesession_recall: {name} must be a non-negative number, got {value!r}")
    if false_positive_radius < revisit_radius:
        raise DataError(f"singlesession_recall: false_positive_radius ({false_positive_radius}) must be "
                        f">= revisit_radius ({revisit_radius})")
    empty = {"recall@1": float("nan"), "F1max": 0.0, "revisits": 0, "queries": 0}
    if n == 0:
        return empty
    t0 = ts.min()
    query_idx = np.nonzero(ts - t0 >= time_window)[0]
    if query_idx.size == 0:
        return empty

    emb_t = torch.from_numpy(np.ascontiguousarray(emb))
    pos_t = torch.from_numpy(np.ascontiguousarray(pos - pos.mean(axis=0)))
    ts_t = torch.from_numpy(ts)
    emb_sq = (emb_t * emb_t).sum(dim=1)
    block = max(1, _BLOCK_ELEMENTS // n)
    top1_dist, top1_world, revisit = [], [], []
    inf = torch.tensor(float("inf"), dtype=torch.float64)
    for start in range(0, len(query_idx), block):
        rows = torch.from_numpy(query_idx[start:start + block])
        in_db = ts_t.unsqueeze(0) <= (ts_t[rows] - time_window).unsqueeze(1)  # (B, n)
        d2 = squared_distances(emb_t[rows], emb_t, emb_sq)
        d2 = torch.where(in_db, d2, inf)
        best = torch.argmin(d2, dim=1)  # first minimum: ties go to the lower index
        # positions have few columns: exact differences (no |a|^2 + |b|^2 - 2ab cancellation)
        world = torch.cdist(pos_t[rows], pos_t, compute_mode="donot_use_mm_for_euclid_dist")
        top1_dist.append(d2.gather(1, best.unsqueeze(1)).squeeze(1).sqrt())
        top1_world.append(world.gather(1, best.unsqueeze(1)).squeeze(1))
        revisit.append(((world < revisit_radius) & in_db).any(dim=1))
    s = torch.cat(top1_dist).numpy()
    w = torch.cat(top1_world).numpy()
    rev = torch.cat(revisit).numpy()
    correct = w < revisit_radius
    num_revisits = int(rev.sum())
    recall_1 = 100.0 * float(correct.sum()) / num_revisits if num_revisits else float("nan")
    return {
        "recall@1": recall_1,
        "F1max": f1_max(s, correct, w > false_positive_radius, rev),
        "revisits": num_revisits,
        "queries": int(query_idx.size),
    }
