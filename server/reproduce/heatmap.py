"""A sweep's heatmap: a metric (mean over seeds) over two swept keys, one panel a
strategy, one colour scale. Its own module so that a sweep without --plot does not
import matplotlib (1.1 s of the command's start-up)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure


def heatmap(out: Path, table: Sequence[dict[str, Any]], metric: str, key1: str,
            key2: str) -> Path:
    """A PNG of `metric` (mean over seeds) over two swept keys, one panel a strategy
    (matplotlib's object API and the Agg canvas, as server.reproduce.figures)."""
    strategies = sorted({row["strategy"] for row in table})
    xs = sorted({row[key1] for row in table})
    ys = sorted({row[key2] for row in table})
    figure = Figure(figsize=(4.2 * len(strategies), 3.6))
    FigureCanvasAgg(figure)
    panels = figure.subplots(1, len(strategies), squeeze=False)
    grids = {}
    for strategy in strategies:
        grid = np.full((len(ys), len(xs)), np.nan)
        for i, y in enumerate(ys):
            for j, x in enumerate(xs):
                values = [row[metric] for row in table
                          if row["strategy"] == strategy and row[key1] == x
                          and row[key2] == y and isinstance(row.get(metric), int | float)]
                if values:
                    grid[i, j] = float(np.mean(values))
        grids[strategy] = grid
    known = np.concatenate([g[np.isfinite(g)] for g in grids.values()])
    # One colour scale for every panel, so that strategies compare at a glance.
    low, high = (float(known.min()), float(known.max())) if len(known) else (0.0, 1.0)
    for panel, strategy in zip(panels[0], strategies, strict=True):
        image = panel.imshow(grids[strategy], origin="lower", aspect="auto",
                             cmap="viridis", vmin=low, vmax=high)
        panel.set_xticks(range(len(xs)), [f"{x:g}" if isinstance(x, float) else str(x)
                                          for x in xs], rotation=45, fontsize=7)
        panel.set_yticks(range(len(ys)), [f"{y:g}" if isinstance(y, float) else str(y)
                                          for y in ys], fontsize=7)
        panel.set_xlabel(key1, fontsize=8)
        panel.set_ylabel(key2, fontsize=8)
        panel.set_title(f"{strategy} (blank: no value)", fontsize=9)
        figure.colorbar(image, ax=panel, label=metric)
    figure.tight_layout()
    path = out / f"{metric}__{key1}__{key2}.png".replace("/", "_")
    figure.savefig(path, dpi=110)
    return path
