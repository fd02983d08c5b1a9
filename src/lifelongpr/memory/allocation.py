"""Replay sample size allocation (paper Eq. 5): temperature softmax over InfoQ values, rounded to
integers that sum to exactly ``k_total`` by the largest-remainder method."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from lifelongpr.errors import LifelongPRError

__all__ = ["allocate", "largest_remainder", "allocate_capped"]


def _check_k(k_total) -> int:
    if isinstance(k_total, bool) or not isinstance(k_total, (int, np.integer)):
        if isinstance(k_total, float) and k_total.is_integer():
            k_total = int(k_total)
        else:
            raise LifelongPRError(f"allocate: k_total must be an integer >= 0, got {k_total!r}")
    k_total = int(k_total)
    if k_total < 0:
        raise LifelongPRError(f"allocate: k_total must be >= 0, got {k_total}")
    return k_total


def largest_remainder(weights: Sequence[float], k_total: int) -> list[int]:
    """Integers proportional to ``weights`` (>= 0, not all 0) summing to exactly ``k_total``.

    Each share gets ``floor(k_total * w_i / sum w)``; the remaining units go to the largest
    fractional parts, ties broken by the lower index (deterministic).
    """
    k_total = _check_k(k_total)
    w = np.asarray(weights, dtype=np.float64).ravel()
    if w.size == 0:
        raise LifelongPRError("allocate: no environments to allocate to")
    if not np.isfinite(w).all() or (w < 0).any() or w.sum() <= 0:
        raise LifelongPRError(f"allocate: weights must be finite, >= 0 and not all 0, got {w.tolist()}")
    raw = k_total * (w / w.sum())
    base = np.floor(raw).astype(np.int64)
    base = np.minimum(base, k_total)
    rest = k_total - int(base.sum())
    frac = raw - base
    # Stable sort on -frac: equal remainders keep index order.
    order = np.argsort(-frac, kind="stable")
    if rest > 0:
        base[order[:rest]] += 1
    elif rest < 0:  # cannot happen with exact arithmetic; guard against rounding anyway
        for i in order[::-1]:
            if rest == 0:
                break
            if base[i] > 0:
                base[i] -= 1
                rest += 1
    return [int(x) for x in base]


def _softmax_weights(infoqs, tau) -> np.ndarray:
    q = np.asarray(infoqs, dtype=np.float64).ravel()
    if q.size == 0:
        raise LifelongPRError("allocate: infoqs is empty (no environments)")
    if not np.isfinite(q).all():
        raise LifelongPRError(f"allocate: infoqs must be finite, got {q.tolist()}")
    try:
        tau = float(tau)
    except (TypeError, ValueError):
        raise LifelongPRError(f"allocate: tau must be a number > 0, got {tau!r}") from None
    if math.isnan(tau) or tau <= 0:
        raise LifelongPRError(f"allocate: tau must be > 0 (tau = inf gives equal shares), got {tau}")
    if math.isinf(tau):
        return np.ones_like(q)
    z = q / tau
    z -= z.max()
    return np.exp(z)


def allocate(infoqs: Sequence[float], k_total: int, tau: float) -> list[int]:
    """Eq. 5: ``k_t = k_total * softmax(InfoQ / tau)_t``, rounded by largest remainder.

    ``tau = float('inf')`` gives equal shares; ``tau <= 0`` (or NaN) raises ``LifelongPRError``.
    The result always sums to exactly ``k_total``; ties go to the earlier environment.
    """
    k_total = _check_k(k_total)
    return largest_remainder(_softmax_weights(infoqs, tau), k_total)


def allocate_capped(infoqs: Sequence[float], k_total: int, tau: float,
                    capacities: Sequence[int]) -> tuple[list[int], int]:
    """Eq. 5 with a capacity per environment (the number of pairs it can still provide).

    Water-filling: allocate over the uncapped environments; any environment whose share exceeds its
    capacity gets exactly its capacity and leaves the pool; the others share what is left by the
    same softmax (restricted to them) and the same rounding; repeat.  Returns ``(quotas,
    shortfall)``; ``shortfall = k_total - sum(quotas) > 0`` only when the capacities add up to less
    than ``k_total`` (then every environment gets all it has).  Without binding caps the result is
    exactly ``allocate(infoqs, k_total, tau)``.
    """
    k_total = _check_k(k_total)
    w = _softmax_weights(infoqs, tau)
    caps = np.asarray(capacities, dtype=np.int64).ravel()
    if caps.size != w.size:
        raise LifelongPRError(f"allocate: {w.size} infoqs but {caps.size} capacities")
    if (caps < 0).any():
        raise LifelongPRError(f"allocate: capacities must be >= 0, got {caps.tolist()}")
    quotas = np.zeros(w.size, dtype=np.int64)
    if int(caps.sum()) <= k_total:
        quotas[:] = caps
        return [int(x) for x in quotas], k_total - int(caps.sum())
    active = np.ones(w.size, dtype=bool)
    budget = k_total
    while True:
        idx = np.flatnonzero(active)
        share = np.asarray(largest_remainder(w[idx], budget), dtype=np.int64)
        over = share > caps[idx]
        if not over.any():
            quotas[idx] = share
            break
        capped = idx[over]
        quotas[capped] = caps[capped]
        budget -= int(caps[capped].sum())
        active[capped] = False
    return [int(x) for x in quotas], 0
