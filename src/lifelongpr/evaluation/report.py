"""Reports over finished runs: comparison tables, recall-matrix heatmaps, recall over stages and
replay allocation charts.

A run directory holds a ``results.json`` (written by the lifelong runner) with at least
``protocol``, ``method``, ``backbone``, ``environments`` and ``recall_matrix``; ``seed`` (or
``config.seed``), ``metrics`` and ``stages`` are read when present. The metrics shown are always
recomputed from the recall matrix (:class:`RecallMatrix`), so every row of a table uses one
definition; ``F`` follows the paper's formula unless ``forgetting="published"`` is asked for.

Runs are grouped by (protocol, backbone, method); a group with several runs (seeds) shows
``mean ± std (n seeds)`` with the sample standard deviation (ddof = 1), a single run its value.

matplotlib is imported inside the plotting functions and used through its object API with the
Agg canvas, so no global backend is switched and nothing is shown on screen.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import re
import tempfile
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import DataError
from .metrics import FORGETTING_MODES, RecallMatrix

RESULTS_FILE = "results.json"
METRIC_KEYS = ("mIR@1", "mR@1", "F")
# order of the methods in tables and legends; others follow alphabetically
METHOD_ORDER = ("joint", "ft", "finetune", "incloud", "ccl", "lifelongpr")


@dataclass
class Run:
    """One finished lifelong run, as read from its ``results.json``."""

    path: Path
    protocol: str
    backbone: str
    method: str
    seed: int | None
    matrix: RecallMatrix
    stages: list = field(default_factory=list)
    data: dict = field(default_factory=dict)

    @property
    def environments(self) -> list[str]:
        return self.matrix.environments

    def metrics(self, forgetting: str = "paper") -> dict:
        out = self.matrix.metrics(forgetting=forgetting)
        out["F_published"] = self.matrix.forgetting("published")
        out["F_paper"] = self.matrix.forgetting("paper")
        return out


# -- loading ----------------------------------------------------------------------------------
def _read_run(results: Path) -> Run:
    try:
        data = json.loads(results.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as exc:
        raise DataError(f"{results}: cannot read ({exc})") from None
    except json.JSONDecodeError as exc:
        raise DataError(f"{results}: not valid JSON ({exc})") from None
    if not isinstance(data, Mapping):
        raise DataError(f"{results}: expected a JSON object")
    for key in ("protocol", "method", "backbone", "environments", "recall_matrix"):
        if key not in data:
            raise DataError(f"{results}: missing field {key!r}")
    for key in ("protocol", "method", "backbone"):
        if not isinstance(data[key], str) or not data[key]:
            raise DataError(f"{results}: field {key!r} must be a non-empty string, got {data[key]!r}")
    matrix = RecallMatrix.from_json(data, source=str(results))
    seed = data.get("seed")
    if seed is None and isinstance(data.get("config"), Mapping):
        seed = data["config"].get("seed")
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int)):
        raise DataError(f"{results}: field 'seed' must be an integer, got {seed!r}")
    stages = data.get("stages") or []
    if not isinstance(stages, list):
        raise DataError(f"{results}: field 'stages' must be a list")
    return Run(path=results.parent, protocol=data["protocol"], backbone=data["backbone"],
               # a run's label (ablation variants of one method) groups it when present
               method=data.get("label") or data["method"], seed=seed, matrix=matrix, stages=stages, data=dict(data))


def load_runs(dirs: Iterable) -> list[Run]:
    """Read the runs in ``dirs``. A directory is a run when it holds ``results.json``; otherwise
    every sub-directory holding one is taken (one level down); a ``results.json`` path is also
    accepted. Anything else raises :class:`DataError` naming it."""
    if isinstance(dirs, (str, os.PathLike)):
        dirs = [dirs]
    runs: list[Run] = []
    seen: set[Path] = set()
    for entry in dirs:
        path = Path(entry)
        if path.is_file() and path.name == RESULTS_FILE:
            candidates = [path]
        elif (path / RESULTS_FILE).is_file():
            candidates = [path / RESULTS_FILE]
        elif path.is_dir():
            candidates = sorted(sub / RESULTS_FILE for sub in path.iterdir()
                                if sub.is_dir() and (sub / RESULTS_FILE).is_file())
            if not candidates:
                raise DataError(f"{path}: no {RESULTS_FILE} in it or in its sub-folders (not a run directory)")
        elif path.exists():
            raise DataError(f"{path}: not a run directory (expected a folder holding {RESULTS_FILE})")
        else:
            raise DataError(f"{path}: no such run directory")
        for results in candidates:
            key = results.resolve()
            if key in seen:
                continue
            seen.add(key)
            runs.append(_read_run(results))
    if not runs:
        raise DataError("no run directories given")
    return runs


# -- grouping and tables ----------------------------------------------------------------------
def _method_rank(method: str) -> tuple:
    """Known methods in table order, then labels in natural order (tau-2 before tau-16)."""
    low = method.lower()
    if low in METHOD_ORDER:
        return (METHOD_ORDER.index(low), ())
    parts = re.split(r"(\d+(?:\.\d+)?)", low)
    return (len(METHOD_ORDER), tuple((0, float(x), "") if i % 2 else (1, 0.0, x) for i, x in enumerate(parts)))


def group_runs(runs: Iterable[Run]) -> dict[tuple[str, str, str], list[Run]]:
    """``{(protocol, backbone, method): [runs sorted by seed]}`` in table order."""
    groups: dict[tuple[str, str, str], list[Run]] = {}
    for run in runs:
        groups.setdefault((run.protocol, run.backbone, run.method), []).append(run)
    order = sorted(groups, key=lambda k: (k[0], k[1], _method_rank(k[2])))
    return {k: sorted(groups[k], key=lambda r: (r.seed is None, r.seed or 0, str(r.path))) for k in order}


def _stats(values: list[float]) -> tuple[float, float | None]:
    mean = float(np.mean(values))
    std = float(np.std(values, ddof=1)) if len(values) > 1 else None
    return mean, std


def format_value(mean: float, std: float | None, n: int, digits: int = 2) -> str:
    """``"83.75"`` for one run, ``"83.75 ± 0.42 (2 seeds)"`` for several."""
    if n <= 1 or std is None:
        return f"{mean:.{digits}f}"
    return f"{mean:.{digits}f} ± {std:.{digits}f} ({n} seeds)"


def comparison_rows(runs: Iterable[Run], forgetting: str = "paper") -> list[dict]:
    """One dict per (protocol, backbone, method): formatted cells and the numbers behind them."""
    if forgetting not in FORGETTING_MODES:
        raise DataError(f"forgetting must be one of {FORGETTING_MODES}, got {forgetting!r}")
    rows = []
    for (protocol, backbone, method), members in group_runs(runs).items():
        per_run = [r.metrics(forgetting) for r in members]
        row = {"protocol": protocol, "backbone": backbone, "method": method, "seeds": len(members)}
        numbers = {}
        for key in METRIC_KEYS + ("F_published",):
            mean, std = _stats([m[key] for m in per_run])
            numbers[f"{key}_mean"] = mean
            numbers[f"{key}_std"] = std
            if key in METRIC_KEYS:
                row[key] = format_value(mean, std, len(members))
        row.update(numbers)
        rows.append(row)
    return rows


def comparison_table(runs: Iterable[Run], forgetting: str = "paper") -> str:
    """Markdown table of mIR@1, mR@1 and F (percent) per (protocol, backbone, method)."""
    rows = comparison_rows(runs, forgetting)
    header = ["protocol", "backbone", "method", "mIR@1", "mR@1", "F"]
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    for row in rows:
        lines.append("| " + " | ".join(str(row[h]) for h in header) + " |")
    return "\n".join(lines) + "\n"


def comparison_csv(runs: Iterable[Run], forgetting: str = "paper") -> str:
    rows = comparison_rows(runs, forgetting)
    fields = ["protocol", "backbone", "method", "seeds", "mIR@1", "mR@1", "F",
              "mIR@1_mean", "mIR@1_std", "mR@1_mean", "mR@1_std", "F_mean", "F_std",
              "F_published_mean", "F_published_std"]
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=fields, lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: ("" if row[k] is None else row[k]) for k in fields})
    return buf.getvalue()


# -- plots ------------------------------------------------------------------------------------
def _common_environments(runs: list[Run], what: str) -> list[str]:
    envs = runs[0].environments
    for run in runs[1:]:
        if run.environments != envs:
            raise DataError(f"{what}: {run.path} has environments {run.environments}, "
                            f"{runs[0].path} has {envs}; plot runs of one protocol together")
    return envs


def _panels(runs: list[Run]) -> list[tuple[str, list[Run]]]:
    groups = group_runs(runs)
    several_backbones = len({k[1] for k in groups}) > 1
    several_protocols = len({k[0] for k in groups}) > 1
    out = []
    for (protocol, backbone, method), members in groups.items():
        label = method
        if several_backbones:
            label = f"{backbone} / {label}"
        if several_protocols:
            label = f"{protocol} / {label}"
        out.append((label, members))
    return out


def _mean_matrix(members: list[Run]) -> np.ndarray:
    return np.mean(np.stack([m.matrix.seen() for m in members]), axis=0)


def _new_figure(width: float, height: float, layout: str | None = None):
    from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: PLC0415 - lazy
    from matplotlib.figure import Figure  # noqa: PLC0415

    fig = Figure(figsize=(width, height), dpi=100, layout=layout)
    FigureCanvasAgg(fig)
    return fig


def _save_figure(fig, path: Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        fig.savefig(tmp, format="png")
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def plot_heatmaps(runs: Iterable[Run], path) -> Path:
    """Recall-matrix heatmaps, one panel per method (mean over seeds): rows = after stage t,
    columns = environment, unseen cells blank, values annotated. Writes a PNG at ``path``."""
    import matplotlib  # noqa: PLC0415 - lazy

    runs = list(runs)
    if not runs:
        raise DataError("plot_heatmaps: no runs")
    envs = _common_environments(runs, "plot_heatmaps")
    panels = _panels(runs)
    T = len(envs)
    cell = 0.55 + 0.05 * max(len(e) for e in envs) / 4
    width = len(panels) * (T * cell + 0.3) + 2.2
    height = T * cell + 1.6
    fig = _new_figure(width, height, layout="constrained")
    axes = fig.subplots(1, len(panels), squeeze=False)[0]
    means = [_mean_matrix(members) for _, members in panels]
    lowest = min(float(np.nanmin(m)) for m in means)
    vmin, vmax = max(0.0, math.floor(lowest / 10.0) * 10.0), 100.0
    if vmin >= vmax:
        vmin = vmax - 10.0
    cmap = matplotlib.colormaps["YlGnBu"].with_extremes(bad="white")
    image = None
    for ax, (label, members), mean in zip(axes, panels, means):
        image = ax.imshow(np.ma.masked_invalid(mean), cmap=cmap, vmin=vmin, vmax=vmax, aspect="equal")
        for t in range(T):
            for e in range(t + 1):
                v = mean[t, e]
                dark = (v - vmin) / (vmax - vmin) > 0.6
                ax.text(e, t, f"{v:.1f}", ha="center", va="center", fontsize=7,
                        color="white" if dark else "black")
        ax.set_xticks(range(T), envs, rotation=45, ha="right", fontsize=7)
        ax.set_yticks(range(T), [f"after {e}" for e in envs] if ax is axes[0] else [], fontsize=7)
        ax.set_xlabel("environment", fontsize=8)
        n = len(members)
        ax.set_title(label + (f" ({n} seeds)" if n > 1 else ""), fontsize=9)
    axes[0].set_ylabel("training stage", fontsize=8)
    protocol_names = sorted({r.protocol for r in runs})
    backbone_names = sorted({r.backbone for r in runs})
    fig.suptitle(f"Recall@1 (%): {', '.join(protocol_names)} / {', '.join(backbone_names)}", fontsize=10)
    fig.colorbar(image, ax=list(axes), shrink=0.8, pad=0.02)
    return _save_figure(fig, path)


def plot_recall_over_stages(runs: Iterable[Run], path) -> Path:
    """Recall@1 of every environment over the training stages: one subplot per environment,
    one line per method (mean over seeds, shaded ± std when several). Writes a PNG."""
    import matplotlib  # noqa: PLC0415 - lazy

    runs = list(runs)
    if not runs:
        raise DataError("plot_recall_over_stages: no runs")
    envs = _common_environments(runs, "plot_recall_over_stages")
    panels = _panels(runs)
    T = len(envs)
    cols = min(T, 4)
    rows = math.ceil(T / cols)
    fig = _new_figure(2.6 * cols + 0.6, 2.2 * rows + 0.8)
    axes = fig.subplots(rows, cols, squeeze=False).ravel()
    colours = matplotlib.colormaps["tab10"]
    stages = np.arange(T)
    for e, ax in enumerate(axes):
        if e >= T:
            ax.set_visible(False)
            continue
        for p, (label, members) in enumerate(panels):
            stack = np.stack([m.matrix.seen()[:, e] for m in members])
            xs = stages[e:]
            mean = stack[:, e:].mean(axis=0)
            ax.plot(xs, mean, marker="o", markersize=3, linewidth=1.2, color=colours(p % 10), label=label)
            if len(members) > 1:
                std = stack[:, e:].std(axis=0, ddof=1)
                ax.fill_between(xs, mean - std, mean + std, color=colours(p % 10), alpha=0.2, linewidth=0)
        ax.set_title(envs[e], fontsize=9)
        ax.set_xlim(-0.3, T - 0.7)
        ax.set_xticks(stages, envs, rotation=45, ha="right", fontsize=7)
        ax.tick_params(axis="y", labelsize=7)
        ax.grid(alpha=0.3)
        if e % cols == 0:
            ax.set_ylabel("Recall@1 (%)", fontsize=8)
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="upper right", fontsize=7, frameon=False)
    fig.suptitle("Recall@1 after each training stage", fontsize=10)
    fig.tight_layout(rect=(0, 0, 0.88, 0.95))
    return _save_figure(fig, path)


def allocation_table(run: Run) -> list[dict[str, int]]:
    """The replay quotas of ``run`` after each memory update: one ``{environment: pairs}`` per
    stage that updated the memory (every stage but the last). Empty for runs without memory."""
    out = []
    for stage in run.stages[:-1] if run.stages else []:
        quotas = stage.get("memory_quotas") if isinstance(stage, Mapping) else None
        if quotas:
            out.append({str(k): int(v) for k, v in quotas.items()})
    return out


def plot_allocation(runs: Iterable[Run], path) -> Path:
    """Replay samples per environment after each memory update: one panel per method or
    variant (the first seed's run), one stacked bar per stage, each environment's share
    annotated. Comparing a run with ``memory.infoq=true`` against one with ``false`` gives
    the paper's allocation figure (with and without information quantity). Writes a PNG."""
    import matplotlib  # noqa: PLC0415 - lazy

    runs = list(runs)
    panels = [(label, members[0], allocation_table(members[0])) for label, members in _panels(runs)]
    panels = [p for p in panels if p[2]]
    if not panels:
        raise DataError("plot_allocation: none of the runs keeps a replay memory (no memory_quotas)")
    envs = _common_environments([p[1] for p in panels], "plot_allocation")
    colours = matplotlib.colormaps["tab10"]
    fig = _new_figure(2.4 * len(panels) + 1.8, 3.2, layout="constrained")
    axes = fig.subplots(1, len(panels), squeeze=False, sharey=True)[0]
    for ax, (label, run, table) in zip(axes, panels):
        bottoms = np.zeros(len(table))
        xs = np.arange(len(table))
        for e, env in enumerate(envs):
            values = np.array([row.get(env, 0) for row in table], dtype=float)
            if not values.any():
                continue
            ax.bar(xs, values, bottom=bottoms, color=colours(e % 10), label=env, width=0.7)
            for x, v, b in zip(xs, values, bottoms):
                if v > 0:
                    ax.text(x, b + v / 2, f"{int(v)}", ha="center", va="center", fontsize=7)
            bottoms += values
        infoq = run.data.get("config", {}).get("memory", {}).get("infoq") \
            if isinstance(run.data.get("config"), Mapping) else None
        title = label if infoq is None else f"{label} (InfoQ {'on' if infoq else 'off'})"
        ax.set_title(title, fontsize=9)
        ax.set_xticks(xs, [f"after {envs[t]}" for t in range(len(table))], rotation=45, ha="right",
                      fontsize=7)
        ax.tick_params(axis="y", labelsize=7)
    axes[0].set_ylabel("replay place pairs", fontsize=8)
    handles, labels = [], []
    for ax in axes:
        for h, lab in zip(*ax.get_legend_handles_labels()):
            if lab not in labels:
                handles.append(h)
                labels.append(lab)
    fig.legend(handles, labels, loc="outside right center", fontsize=7, frameon=False)
    fig.suptitle("Replay samples per environment after each stage", fontsize=10)
    return _save_figure(fig, path)


# -- whole report -----------------------------------------------------------------------------
def _slug(text: str) -> str:
    slug = re.sub(r"[^A-Za-z0-9._-]+", "-", text).strip("-.")
    return slug or "unnamed"


def _write_text(path: Path, text: str) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="") as fh:
            fh.write(text)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_report(dirs, out, forgetting: str = "paper") -> str:
    """Write ``comparison.md``, ``comparison.csv``, ``heatmaps_<protocol>_<backbone>.png``,
    ``recall_over_stages_<protocol>_<backbone>.png`` and, when some run keeps a replay memory,
    ``allocation_<protocol>_<backbone>.png`` into ``out``; return the markdown table."""
    runs = load_runs(dirs)
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise DataError(f"{out}: --out must be a directory")
    out.mkdir(parents=True, exist_ok=True)
    table = comparison_table(runs, forgetting)
    _write_text(out / "comparison.md", table)
    _write_text(out / "comparison.csv", comparison_csv(runs, forgetting))
    by_figure: dict[tuple[str, str], list[Run]] = {}
    for run in runs:
        by_figure.setdefault((run.protocol, run.backbone), []).append(run)
    for (protocol, backbone), members in sorted(by_figure.items()):
        name = f"{_slug(protocol)}_{_slug(backbone)}"
        plot_heatmaps(members, out / f"heatmaps_{name}.png")
        plot_recall_over_stages(members, out / f"recall_over_stages_{name}.png")
        if any(allocation_table(r) for r in members):
            plot_allocation(members, out / f"allocation_{name}.png")
    return table
