"""Reports over finished runs: comparison tables, recall-matrix heatmaps, recall over stages and
replay allocation charts.

A run directory holds a ``results.json`` (written by the lifelong runner) with at least
``protocol``, ``method``, ``backbone``, ``environments`` and ``recall_matrix``; ``seed`` (or
``config.seed``), ``metrics`` and ``stages`` are read when present. The metrics shown are always
recomputed from the recall matrix (:class:`RecallMatrix`), so every row of a table uses one
definition; ``F`` follows the paper's formula unless ``forgetting="published"`` is asked for.

Runs are grouped by what they are, as their ``results.json`` records it: (protocol, backbone,
label), the label being the run's name (``label``, written by the runner; the method when absent).
A group with several runs (seeds) shows ``mean ± std [95% interval]``: the sample standard
deviation (ddof = 1) and the Student-t interval of the mean; a single run shows its value. Every
two labels of one (protocol, backbone) are compared seed by seed (paired t-test over the seeds both
ran, :mod:`.statistics`). ``summary.json`` holds all of these numbers; the file format is in
docs/metrics.md.

A run that has not finished (a run folder with no ``results.json`` yet, or one whose ``status`` is
not ``finished``) is skipped with a warning naming it; two runs of one group with the same seed are
an error naming both folders, since one of them would silently count twice.

matplotlib is imported inside the plotting functions and used through its object API with the
Agg canvas, so no global backend is switched and nothing is shown on screen.
"""

from __future__ import annotations

import csv
import io
import json
import logging
import math
import os
import re
import tempfile
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import DataError
from ..figures import new_figure as _new_figure
from ..figures import save_figure as _save_figure
from .metrics import FORGETTING_MODES, RecallMatrix
from .statistics import CONFIDENCE, describe, excludes_zero, paired_difference

log = logging.getLogger(__name__)

RESULTS_FILE = "results.json"
SUMMARY_FILE = "summary.json"
# files the lifelong runner writes into a run folder before its results.json: a folder holding one
# of them is a run that has not finished
RUN_IN_PROGRESS_FILES = ("checkpoint.pt", "config.json", "metrics.jsonl")
METRIC_KEYS = ("mIR@1", "mR@1", "F")
# order of the methods in tables and legends; others follow alphabetically
METHOD_ORDER = ("joint", "ft", "finetune", "incloud", "ccl", "lifelongpr", "lifelongpr-plus")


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


@dataclass
class SkippedRun:
    """A run folder left out of a report, and why."""

    path: Path
    reason: str


def _unfinished(folder: Path) -> bool:
    return any((folder / name).is_file() for name in RUN_IN_PROGRESS_FILES)


def _skip(skipped: list[SkippedRun], folder: Path, reason: str) -> None:
    log.warning("report: skipping %s (%s)", folder, reason)
    skipped.append(SkippedRun(folder, reason))


def load_runs(dirs: Iterable, skipped: list[SkippedRun] | None = None) -> list[Run]:
    """Read the finished runs in ``dirs``. A directory is a run when it holds ``results.json``;
    otherwise every sub-directory holding one is taken (one level down); a ``results.json`` path
    is also accepted. Runs that have not finished (a run folder without ``results.json``, or
    ``status`` other than ``finished``) are skipped with a warning and appended to ``skipped``.
    Anything else raises :class:`DataError` naming it, and so do two runs of one (protocol,
    backbone, label) with the same seed."""
    if isinstance(dirs, (str, os.PathLike)):
        dirs = [dirs]
    if skipped is None:
        skipped = []
    runs: list[Run] = []
    seen: set[Path] = set()
    for entry in dirs:
        path = Path(entry)
        if path.is_file() and path.name == RESULTS_FILE:
            candidates = [path]
        elif (path / RESULTS_FILE).is_file():
            candidates = [path / RESULTS_FILE]
        elif path.is_dir() and _unfinished(path):
            _skip(skipped, path, f"not finished: no {RESULTS_FILE} yet")
            continue
        elif path.is_dir():
            subs = sorted(sub for sub in path.iterdir() if sub.is_dir())
            candidates = [sub / RESULTS_FILE for sub in subs if (sub / RESULTS_FILE).is_file()]
            unfinished = [sub for sub in subs if not (sub / RESULTS_FILE).is_file() and _unfinished(sub)]
            if not candidates and not unfinished:
                raise DataError(f"{path}: no {RESULTS_FILE} in it or in its sub-folders (not a run directory)")
            for sub in unfinished:
                _skip(skipped, sub, f"not finished: no {RESULTS_FILE} yet")
        elif path.exists():
            raise DataError(f"{path}: not a run directory (expected a folder holding {RESULTS_FILE})")
        else:
            raise DataError(f"{path}: no such run directory")
        for results in candidates:
            key = results.resolve()
            if key in seen:
                continue
            seen.add(key)
            run = _read_run(results)
            status = run.data.get("status", "finished")  # results written by hand may omit it
            if status != "finished":
                _skip(skipped, run.path, f"not finished: status {status!r} in {RESULTS_FILE}")
                continue
            runs.append(run)
    if not runs:
        if skipped:
            raise DataError("no finished run to report: " + "; ".join(f"{s.path} ({s.reason})" for s in skipped))
        raise DataError("no run directories given")
    _check_duplicates(runs)
    return runs


def _check_duplicates(runs: list[Run]) -> None:
    """Two runs of one (protocol, backbone, label) with the same seed would count one seed twice
    in every mean and interval; refuse them, naming both folders."""
    first: dict[tuple, Run] = {}
    for run in runs:
        key = (run.protocol, run.backbone, run.method, run.seed)
        other = first.setdefault(key, run)
        if other is not run:
            seed = "no seed recorded" if run.seed is None else f"seed {run.seed}"
            raise DataError(f"duplicate runs: {other.path} and {run.path} are both {run.method!r} on "
                            f"{run.protocol} / {run.backbone} with {seed}; report one of them "
                            "(or give one another label with --set name=...)")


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


def _fmt(value: float, digits: int = 2, signed: bool = False) -> str:
    return f"{value:+.{digits}f}" if signed else f"{value:.{digits}f}"


def format_value(stats: Mapping, digits: int = 2) -> str:
    """``"83.75"`` for one run, ``"83.75 ± 0.42 [79.98, 87.52]"`` (mean ± std [95% interval])
    for several; ``stats`` as :func:`~.statistics.describe` returns it."""
    if stats["std"] is None:
        return _fmt(stats["mean"], digits)
    lo, hi = stats["ci95"]
    return f"{_fmt(stats['mean'], digits)} ± {_fmt(stats['std'], digits)} [{_fmt(lo, digits)}, {_fmt(hi, digits)}]"


def summary_groups(runs: Iterable[Run], forgetting: str = "paper") -> list[dict]:
    """One entry per (protocol, backbone, label), in table order: ``{"protocol", "backbone",
    "method" (the label), "n", "seeds", "runs", "metrics": {metric: {"mean", "std", "ci95"}}}``."""
    if forgetting not in FORGETTING_MODES:
        raise DataError(f"forgetting must be one of {FORGETTING_MODES}, got {forgetting!r}")
    out = []
    for (protocol, backbone, method), members in group_runs(runs).items():
        per_run = [r.metrics(forgetting) for r in members]
        out.append({
            "protocol": protocol, "backbone": backbone, "method": method, "n": len(members),
            "seeds": [r.seed for r in members], "runs": [str(r.path) for r in members],
            "metrics": {key: describe([m[key] for m in per_run]) for key in METRIC_KEYS},
            # kept for the CSV: F by the other definition, mean and std only
            "F_published": describe([m["F_published"] for m in per_run]),
        })
    return out


def summary_paired(runs: Iterable[Run], forgetting: str = "paper") -> list[dict]:
    """Every two labels of one (protocol, backbone), compared over the seeds both ran, one entry
    per metric: ``{"protocol", "backbone", "a", "b", "metric", "n", "seeds", "mean_diff" (a - b),
    "ci95", "p_value"}``. ``a`` is the label further down the table (the methods are listed
    baselines first, so a positive mR@1 difference is ``a``'s gain)."""
    by_setting: dict[tuple[str, str], dict[str, list[Run]]] = {}
    for (protocol, backbone, method), members in group_runs(runs).items():
        by_setting.setdefault((protocol, backbone), {})[method] = members
    out = []
    for (protocol, backbone), labels in by_setting.items():
        names = list(labels)  # table order
        for i, b in enumerate(names):
            for a in names[i + 1:]:
                runs_a = {r.seed: r.metrics(forgetting) for r in labels[a] if r.seed is not None}
                runs_b = {r.seed: r.metrics(forgetting) for r in labels[b] if r.seed is not None}
                common = sorted(set(runs_a) & set(runs_b))
                for key in METRIC_KEYS:
                    diff = paired_difference([runs_a[s][key] for s in common],
                                             [runs_b[s][key] for s in common])
                    out.append({"protocol": protocol, "backbone": backbone, "a": a, "b": b,
                                "metric": key, "seeds": common, **diff})
    return out


def summary(runs: Iterable[Run], forgetting: str = "paper", skipped: Iterable[SkippedRun] = ()) -> dict:
    """The content of ``summary.json`` (see docs/metrics.md)."""
    runs = list(runs)
    return {
        "forgetting": forgetting,
        "confidence": CONFIDENCE,
        "groups": [{k: v for k, v in g.items() if k != "F_published"} for g in summary_groups(runs, forgetting)],
        "paired": summary_paired(runs, forgetting),
        "skipped": [{"path": str(s.path), "reason": s.reason} for s in skipped],
    }


def comparison_rows(runs: Iterable[Run], forgetting: str = "paper") -> list[dict]:
    """One dict per (protocol, backbone, method): formatted cells and the numbers behind them."""
    rows = []
    for group in summary_groups(runs, forgetting):
        row = {"protocol": group["protocol"], "backbone": group["backbone"], "method": group["method"],
               "seeds": group["n"]}
        stats = {**group["metrics"], "F_published": group["F_published"]}
        for key, values in stats.items():
            if key in METRIC_KEYS:
                row[key] = format_value(values)
            row[f"{key}_mean"] = values["mean"]
            row[f"{key}_std"] = values["std"]
            row[f"{key}_ci95_low"], row[f"{key}_ci95_high"] = values["ci95"] or (None, None)
        rows.append(row)
    return rows


def comparison_table(runs: Iterable[Run], forgetting: str = "paper") -> str:
    """Markdown table of mIR@1, mR@1 and F (percent) per (protocol, backbone, method)."""
    rows = comparison_rows(runs, forgetting)
    header = ["protocol", "backbone", "method", "n", "mIR@1", "mR@1", "F"]
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    for row in rows:
        cells = [str(row["seeds"]) if h == "n" else str(row[h]) for h in header]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _paired_cell(entry: Mapping) -> str:
    if entry["mean_diff"] is None:
        return "no common seed"
    if entry["ci95"] is None:
        return f"{_fmt(entry['mean_diff'], signed=True)} (1 common seed: no interval)"
    lo, hi = entry["ci95"]
    mark = " *" if excludes_zero(entry["ci95"]) else ""
    p = entry["p_value"]
    p_text = f"p {p:.3f}" if p >= 0.001 else "p < 0.001"
    return f"{_fmt(entry['mean_diff'], signed=True)} [{_fmt(lo, signed=True)}, {_fmt(hi, signed=True)}] {p_text}{mark}"


def paired_table(runs: Iterable[Run], forgetting: str = "paper") -> str:
    """Markdown: the paired differences of every (protocol, backbone) whose labels have at least
    two seeds, with the 95% interval, the p-value and ``*`` where the interval excludes 0; a
    plain sentence for a (protocol, backbone) with one seed per label."""
    runs = list(runs)
    groups = summary_groups(runs, forgetting)
    paired = summary_paired(runs, forgetting)
    parts = []
    header = ["protocol", "backbone", "a − b", "n", "mIR@1", "mR@1", "F"]
    rows = []
    for protocol, backbone in dict.fromkeys((g["protocol"], g["backbone"]) for g in groups):
        members = [g for g in groups if (g["protocol"], g["backbone"]) == (protocol, backbone)]
        if len(members) < 2:
            continue
        if all(g["n"] == 1 for g in members):
            seeds = sorted({s for g in members for s in g["seeds"]}, key=lambda s: (s is None, s or 0))
            seed_text = ", ".join("none recorded" if s is None else str(s) for s in seeds)
            parts.append(f"{protocol} / {backbone}: one seed per method (seed {seed_text}), so no "
                         "intervals and no paired tests; run two or more seeds of each method for them.")
            continue
        entries = [p for p in paired if (p["protocol"], p["backbone"]) == (protocol, backbone)]
        for i in range(0, len(entries), len(METRIC_KEYS)):
            by_metric = {e["metric"]: e for e in entries[i:i + len(METRIC_KEYS)]}
            first = entries[i]
            rows.append([protocol, backbone, f"{first['a']} − {first['b']}", str(first["n"])]
                        + [_paired_cell(by_metric[k]) for k in ("mIR@1", "mR@1", "F")])
    if rows:
        lines = [f"Paired differences a − b over the seeds both ran: mean [{CONFIDENCE:.0%} Student-t "
                 "interval], two-sided paired t-test p; * the interval excludes 0.", "",
                 "| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
        lines += ["| " + " | ".join(r) + " |" for r in rows]
        parts.insert(0, "\n".join(lines))
    return "\n\n".join(parts) + ("\n" if parts else "")


def comparison_markdown(runs: Iterable[Run], forgetting: str = "paper",
                        skipped: Iterable[SkippedRun] = ()) -> str:
    """The content of ``comparison.md``: the table of every group, the paired differences and the
    runs left out."""
    runs = list(runs)
    legend = (f"mean ± sample std (ddof 1) [{CONFIDENCE:.0%} Student-t interval of the mean] over n "
              f"seeds; one seed: its value. F: {forgetting} definition.")
    parts = [comparison_table(runs, forgetting), legend + "\n"]
    paired = paired_table(runs, forgetting)
    if paired:
        parts.append(paired)
    skipped = list(skipped)
    if skipped:
        parts.append("Skipped: " + "; ".join(f"{s.path} ({s.reason})" for s in skipped) + "\n")
    return "\n".join(parts)


def comparison_csv(runs: Iterable[Run], forgetting: str = "paper") -> str:
    rows = comparison_rows(runs, forgetting)
    fields = ["protocol", "backbone", "method", "seeds", "mIR@1", "mR@1", "F"]
    for key in METRIC_KEYS:
        fields += [f"{key}_mean", f"{key}_std", f"{key}_ci95_low", f"{key}_ci95_high"]
    fields += ["F_published_mean", "F_published_std"]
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
    """Write ``comparison.md``, ``comparison.csv``, ``summary.json``,
    ``heatmaps_<protocol>_<backbone>.png``, ``recall_over_stages_<protocol>_<backbone>.png`` and,
    when some run keeps a replay memory, ``allocation_<protocol>_<backbone>.png`` into ``out``;
    return the markdown of ``comparison.md``."""
    skipped: list[SkippedRun] = []
    runs = load_runs(dirs, skipped)
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise DataError(f"{out}: --out must be a directory")
    out.mkdir(parents=True, exist_ok=True)
    markdown = comparison_markdown(runs, forgetting, skipped)
    _write_text(out / "comparison.md", markdown)
    _write_text(out / "comparison.csv", comparison_csv(runs, forgetting))
    _write_text(out / SUMMARY_FILE, json.dumps(summary(runs, forgetting, skipped), indent=2, allow_nan=False) + "\n")
    by_figure: dict[tuple[str, str], list[Run]] = {}
    for run in runs:
        by_figure.setdefault((run.protocol, run.backbone), []).append(run)
    for (protocol, backbone), members in sorted(by_figure.items()):
        name = f"{_slug(protocol)}_{_slug(backbone)}"
        plot_heatmaps(members, out / f"heatmaps_{name}.png")
        plot_recall_over_stages(members, out / f"recall_over_stages_{name}.png")
        if any(allocation_table(r) for r in members):
            plot_allocation(members, out / f"allocation_{name}.png")
    return markdown
