"""Figures drawn without pyplot: a matplotlib ``Figure`` on its own Agg canvas, saved atomically.

pyplot keeps global state (the current figure, the backend); a library that switched the backend
would break a notebook's inline plots. Every picture the package draws goes through here instead.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path


def new_figure(width: float, height: float, layout: str | None = None, dpi: int = 100):
    """A ``matplotlib.figure.Figure`` of ``width`` x ``height`` inches with an Agg canvas."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=dpi, layout=layout)
    FigureCanvasAgg(fig)
    return fig


def save_figure(fig, path, dpi: int | None = None) -> Path:
    """Write ``fig`` as a PNG at ``path`` (folders made), through a temporary file and a rename so
    that a reader never sees half a picture."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        fig.savefig(tmp, format="png", dpi=dpi or fig.dpi)
        os.chmod(tmp, 0o644)  # mkstemp's 0600 would keep the picture from everyone else
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path
