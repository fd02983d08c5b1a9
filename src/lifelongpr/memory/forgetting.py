"""How much the model has forgotten each stored replay sample (beyond the paper).

A stored anchor keeps the descriptor it had when its environment was added. Forgetting is measured
on the anchor's relations to the other anchors of its environment, not on the descriptor itself::

    forgetting_i = mean_{j != i} | cos(now_i, now_j) - cos(then_i, then_j) |

Relations, because a later stage may turn or stretch the whole descriptor space without losing
any place (InCloud's structure-aware distillation, which every replay method here uses, preserves
exactly these relations and leaves the absolute descriptors free): a per-descriptor drift
``1 - cos(now_i, then_i)`` would rank such a global change as forgetting. The score is 0 for a set
of one sample, which has no relation to lose; two samples share their one relation, so they
score alike and the earlier one is kept.

``keep_most_forgotten`` keeps the samples with the highest score: replaying what the model is
losing is the hypothesis (as in maximally interfered retrieval, Aljundi et al. 2019) that
``memory.forget: forgetting`` puts to the test against the paper's greedy diversity.
"""

from __future__ import annotations

import numpy as np

from lifelongpr.errors import LifelongPRError

__all__ = ["structure_forgetting", "keep_most_forgotten"]


def _unit_rows(features, name: str) -> np.ndarray:
    f = np.asarray(features, dtype=np.float64)
    if f.ndim != 2 or f.shape[1] < 1:
        raise LifelongPRError(f"structure_forgetting: {name} must be an (m, d) array, got shape {f.shape}")
    if not np.isfinite(f).all():
        raise LifelongPRError(f"structure_forgetting: {name} contain NaN or infinite values")
    norms = np.linalg.norm(f, axis=1, keepdims=True)
    if (norms == 0).any():
        raise LifelongPRError(f"structure_forgetting: {int((norms == 0).sum())} rows of {name} are all zero "
                              "(cosine undefined)")
    return f / norms


def structure_forgetting(then, now) -> np.ndarray:
    """The forgetting score of each of ``m`` samples: ``then`` their descriptors when stored,
    ``now`` the current model's, both ``(m, d)`` (any scale: rows are L2-normalised here; the two
    may differ in ``d``, as the relations are compared, not the descriptors)."""
    a, b = _unit_rows(then, "then"), _unit_rows(now, "now")
    if a.shape[0] != b.shape[0]:
        raise LifelongPRError(f"structure_forgetting: {a.shape[0]} stored descriptors but {b.shape[0]} current ones")
    m = a.shape[0]
    if m < 2:
        return np.zeros(m)
    change = np.abs(b @ b.T - a @ a.T)
    np.fill_diagonal(change, 0.0)
    return change.sum(axis=1) / (m - 1)


def keep_most_forgotten(scores, k: int) -> np.ndarray:
    """Sorted indices of the ``k`` highest ``scores`` (ties: the earlier sample)."""
    s = np.asarray(scores, dtype=np.float64).reshape(-1)
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or not 0 <= int(k) <= s.size:
        raise LifelongPRError(f"keep_most_forgotten: k must be an integer in [0, {s.size}], got {k!r}")
    if not np.isfinite(s).all():
        raise LifelongPRError("keep_most_forgotten: scores contain NaN or infinite values")
    order = np.argsort(-s, kind="stable")
    return np.sort(order[: int(k)]).astype(np.int64)
