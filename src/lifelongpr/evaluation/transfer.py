"""Transfer matrix: Recall@1 of models trained on one environment (rows) on every environment
(columns), and how much better each environment's own model does than the others' models.

The in-domain advantage is read per column, because environments differ in difficulty: the
in-domain cell of column B is compared with the other rows on the same column B (models trained
elsewhere, evaluated on the same test sets), never with other columns.
"""

from __future__ import annotations

import numpy as np

from ..errors import ConfigError


def transfer_summary(rows: list[str], columns: list[str], matrix) -> dict:
    """``rows``: the environment each model was trained on; ``columns``: the evaluated ones;
    ``matrix[r][c]``: Recall@1 (percent). Returns the matrix with, per column that has its own
    model, ``in_domain``, ``cross_domain`` (mean of the other rows) and ``advantage`` (their
    difference), and the means of those over columns."""
    values = np.asarray(matrix, dtype=np.float64)
    if values.shape != (len(rows), len(columns)):
        raise ConfigError(f"transfer matrix: shape {values.shape}, expected "
                          f"({len(rows)} trained models, {len(columns)} environments)")
    seen = [r for r in set(rows) if rows.count(r) > 1]
    if seen:
        raise ConfigError(f"transfer matrix: several models trained on {sorted(seen)}; give one per environment")
    per_column = {}
    for c, name in enumerate(columns):
        if name not in rows or len(rows) < 2:
            continue
        own = rows.index(name)
        others = [values[r, c] for r in range(len(rows)) if r != own]
        per_column[name] = {"in_domain": float(values[own, c]), "cross_domain": float(np.mean(others)),
                            "advantage": float(values[own, c] - np.mean(others))}
    summary = {"trained_on": list(rows), "environments": list(columns),
               "matrix": values.round(2).tolist(), "per_environment": per_column}
    if per_column:
        for key in ("in_domain", "cross_domain", "advantage"):
            summary[key] = float(np.mean([v[key] for v in per_column.values()]))
    return summary
