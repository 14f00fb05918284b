"""A sweep's heat map: one metric over two swept keys, a panel per run (matplotlib, Agg)."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["write_heatmap"]


def _axis(values: Sequence[Any]) -> list[Any]:
    distinct = list(dict.fromkeys(values))
    if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in distinct):
        return sorted(distinct)
    return distinct


def _label(value: Any) -> str:
    return f"{value:g}" if isinstance(value, float) else str(value)


def write_heatmap(
    path: Path,
    rows: Sequence[Mapping[str, Any]],
    *,
    x_key: str,
    y_key: str,
    metric: str,
    title: str,
    unit: str = "",
    panel_key: str = "run",
) -> None:
    """``metric`` of ``rows`` on a grid of ``x_key`` by ``y_key``; cells without a row are blank.

    Each cell is annotated with its value; the best (lowest) cell of each panel is framed.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.patches import Rectangle

    xs = _axis([r[x_key] for r in rows])
    ys = _axis([r[y_key] for r in rows])
    panels = list(dict.fromkeys(r[panel_key] for r in rows)) or [""]
    width = max(4.5, 0.9 * len(xs) + 2.5)
    height = max(3.5, 0.6 * len(ys) + 2.0)
    figure = Figure(figsize=(width * len(panels), height), layout="constrained")
    FigureCanvasAgg(figure)
    axes = figure.subplots(1, len(panels), squeeze=False)[0]
    for ax, panel in zip(axes, panels):
        grid = np.full((len(ys), len(xs)), np.nan)
        for r in rows:
            if r[panel_key] == panel:
                value = r[metric]
                grid[ys.index(r[y_key]), xs.index(r[x_key])] = value if isinstance(value, (int, float)) else np.nan
        finite = np.isfinite(grid)
        shown = np.where(finite, grid, np.nan)
        image = ax.imshow(shown, origin="lower", cmap="viridis", aspect="auto")
        lo, hi = (np.nanmin(shown), np.nanmax(shown)) if finite.any() else (0.0, 1.0)
        for i in range(len(ys)):
            for j in range(len(xs)):
                value = grid[i, j]
                text = "" if math.isnan(value) else f"{value:.3g}"
                dark = finite[i, j] and hi > lo and (value - lo) / (hi - lo) < 0.6
                ax.text(j, i, text, ha="center", va="center", fontsize=9, color="white" if dark else "black")
        if finite.any():
            i, j = np.unravel_index(np.nanargmin(shown), shown.shape)
            ax.add_patch(Rectangle((j - 0.5, i - 0.5), 1, 1, fill=False, edgecolor="red", linewidth=2))
        ax.set_xticks(range(len(xs)), [_label(v) for v in xs])
        ax.set_yticks(range(len(ys)), [_label(v) for v in ys])
        ax.set_xlabel(x_key)
        ax.set_ylabel(y_key)
        if len(panels) > 1:
            ax.set_title(f"run: {panel}")
        figure.colorbar(image, ax=ax, label=f"{metric} ({unit})" if unit else metric, shrink=0.9)
    figure.suptitle(f"{title}: {metric} per variant (lower is better; best framed in red)")
    figure.savefig(path, dpi=120)
