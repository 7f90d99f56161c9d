"""The heat map of an envelope (:mod:`quadguard.study.envelope`): one outcome's rate per
cell, annotated with the count and its 95 % Wilson interval."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from quadguard.plots.figures import save_figure


def plot_envelope(env: dict[str, Any], outcome: str, path: Path) -> Path:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    axes = env["axes"]
    xs = axes[0]["values"]
    ys = axes[1]["values"] if len(axes) == 2 else [None]
    rate = np.full((len(ys), len(xs)), np.nan)
    text = {}
    for c in env["cells"]:
        i = c["index"][0]
        j = c["index"][1] if len(axes) == 2 else 0
        r = c[outcome]
        rate[j, i] = r["rate"]
        lo, hi = r["wilson95"]
        text[(j, i)] = f"{r['count']}/{r['n']}\n[{lo:.0%}, {hi:.0%}]"
    fig = Figure(figsize=(1.2 + 1.3 * len(xs), 1.2 + 0.9 * len(ys)))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    im = ax.imshow(rate, origin="lower", cmap="Reds", vmin=0.0, vmax=1.0, aspect="auto")
    for (j, i), s in text.items():
        ax.text(i, j, s, ha="center", va="center", fontsize=7, color="black" if rate[j, i] < 0.6 else "white")
    ax.set_xticks(range(len(xs)), [f"{v:g}" for v in xs])
    ax.set_xlabel(axes[0]["path"])
    if len(axes) == 2:
        ax.set_yticks(range(len(ys)), [f"{v:g}" for v in ys])
        ax.set_ylabel(axes[1]["path"])
    else:
        ax.set_yticks([])
    what = {"safety": "safety-violation", "performance": "performance-violation", "not_completed": "not-completed"}[outcome]
    ax.set_title(f"{what} rate, {env['n_per_cell']} runs per cell")
    fig.colorbar(im, ax=ax, label="rate")
    fig.tight_layout()
    return save_figure(fig, path, dpi=150)
