"""Figures of a Monte Carlo sweep: the margin histogram, the worst runs, the margin
against the most influential parameter (written by :mod:`quadguard.study.sweep.report`)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from quadguard.plots.figures import save_figure


def _new_axes(size: tuple[float, float]):
    """A Figure on its own Agg canvas: no pyplot state, no backend switch."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=size)
    FigureCanvasAgg(fig)
    return fig, fig.add_subplot()


def plot_margin_histogram(rows, masks, path: Path) -> Path:
    x = np.asarray(rows["min_safety_margin"], dtype=float)[masks["feasible"]]
    x = x[np.isfinite(x)]
    fig, ax = _new_axes((6, 4))
    ax.hist(x, bins=max(10, min(60, int(np.sqrt(max(x.size, 1))) * 2)), color="tab:blue", alpha=0.8)
    ax.axvline(0.0, color="tab:red", lw=1.5, label="violation")
    ax.set_xlabel(r"min safety margin $d_a - \Omega_a$ (m)")
    ax.set_ylabel("runs")
    ax.set_title(f"min safety margin over {x.size} runs")
    ax.legend()
    fig.tight_layout()
    return save_figure(fig, path, dpi=120)


def plot_worst_runs(results: list[tuple[int, Any]], path: Path) -> Path:
    """d_a(t) against Omega_a(s(t)) of the worst runs (full re-simulations); with several
    attackers, of each run's worst attacker (the one whose margin d_a,i - Omega_a,i came
    lowest)."""
    from quadguard.plots.style import per_attacker

    fig, ax = _new_axes((7, 4))
    for k, (run, res) in enumerate(results):
        colour = f"C{k}"
        d_a, Om = per_attacker(res.signals["d_a"]), per_attacker(res.signals["Omega_a"])
        i = 0
        if d_a.shape[1] > 1:
            margin = np.where(np.isfinite(d_a - Om), d_a - Om, np.inf)
            i = int(np.argmin(margin.min(axis=0)))
        who = "$d_a$" if d_a.shape[1] == 1 else f"$d_{{a,{i + 1}}}$ (attacker {i + 1})"
        ax.plot(res.t, d_a[:, i], color=colour, lw=1.5, label=f"run {run}: {who} ({res.status})")
        ax.plot(res.t, Om[:, i], color=colour, lw=1.0, ls="--")
    ax.plot([], [], color="k", ls="--", lw=1.0, label=r"$\Omega_a(s)$")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("m")
    ax.set_title(r"worst runs: distance to the attacker $d_a$ against the bound $\Omega_a$")
    ax.legend(fontsize=8)
    fig.tight_layout()
    return save_figure(fig, path, dpi=120)


def plot_margin_scatter(rows, masks, parameter: str, path: Path) -> Path:
    feas = masks["feasible"]
    x = np.asarray(rows[parameter], dtype=float)[feas]
    y = np.asarray(rows["min_safety_margin"], dtype=float)[feas]
    status = np.asarray(rows["status"], dtype=object)[feas].astype(str)
    fig, ax = _new_axes((6, 4))
    for k, st in enumerate(sorted(set(status))):
        sel = status == st
        ax.scatter(x[sel], y[sel], s=8, color=f"C{k}", label=st, alpha=0.7)
    ax.axhline(0.0, color="tab:red", lw=1.0)
    ax.set_xlabel(parameter)
    ax.set_ylabel(r"min safety margin $d_a - \Omega_a$ (m)")
    ax.set_title(f"min safety margin against {parameter}")
    ax.legend(fontsize=8)
    fig.tight_layout()
    return save_figure(fig, path, dpi=120)


__all__ = ["plot_margin_histogram", "plot_margin_scatter", "plot_worst_runs"]
