"""Figures that compare controllers on one scenario: d_a overlaid (per attacker, with the
nearest threat's margin, when there are several), the trajectories overlaid, and the
margins per controller (written by :mod:`quadguard.study.compare`)."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np

from quadguard.plots.figures import plot_safety_comparison, plot_trajectory_overlay  # noqa: F401
from quadguard.errors import QuadguardError
from quadguard.simulate import MARGIN_NAMES, SimulationResult

_MARGIN_LABEL = {
    "safety": r"$d_\mathrm{a} - \Omega_\mathrm{a}$",
    "upper": r"$\Omega_\mathrm{H} - d_\mathrm{e}$",
    "lower": r"$d_\mathrm{e} - \varepsilon$",
    "bound": r"$\Omega_\mathrm{H} - 2\varepsilon$",
}
#: the safety margin's label with several attackers: the nearest threat's
_NEAREST_SAFETY_LABEL = r"$\min_i\,(d_{\mathrm{a},i} - \Omega_{\mathrm{a},i})$"

#: figure files written by :func:`write_comparison_figures`
COMPARISON_FIGURES: tuple[str, ...] = (
    "fig4_safety_comparison.png",
    "trajectory_overlay.png",
    "margins_comparison.png",
)


def plot_margin_comparison(results: Mapping[str, SimulationResult]):
    """Every constraint margin of every controller against time, one panel per
    constraint; each violation interval is shaded in the run's colour and labelled
    with its depth and duration. With several attackers the safety panel is the
    nearest threat's margin ``min_i (d_a,i - Omega_a,i)`` (``margin_safety``).

    Returns:
        A matplotlib Figure (Agg canvas, no pyplot state).
    """
    import matplotlib
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from quadguard.plots import figures as plots
    from quadguard.metrics import violation_intervals
    from quadguard.plots.style import per_attacker

    if not results:
        raise QuadguardError("pass the runs to compare as a non-empty dict {controller name: SimulationResult}")
    several = any(per_attacker(r.signals["d_a"]).shape[1] > 1 for r in results.values())
    with matplotlib.rc_context(dict(plots.STYLE)):
        fig = Figure(figsize=(plots.DOUBLE_COLUMN, 6.0), layout="constrained")
        FigureCanvasAgg(fig)
        axes = fig.subplots(len(MARGIN_NAMES), 1, sharex=True)
        for ax, name in zip(axes, MARGIN_NAMES):
            lows, notes = [], []
            for i, (label, res) in enumerate(results.items()):
                colour = plots.RUN_COLOURS[i % len(plots.RUN_COLOURS)]
                t = np.asarray(res.t)
                margin = np.asarray(res.signals[f"margin_{name}"])
                finite = np.isfinite(margin)
                ax.plot(t[finite], margin[finite], color=colour, label=label)
                lows.append(np.nanmin(margin[finite]) if finite.any() else 0.0)
                for iv in violation_intervals(t, margin):
                    ax.axvspan(iv["t_start"], iv["t_end"], color=colour, alpha=0.15, lw=0)
                    notes.append(
                        (colour, f"{label}: {iv['t_start']:.2f}-{iv['t_end']:.2f} s, "
                                 f"depth {iv['depth']:.3g} m, {iv['duration_s']:.2f} s")
                    )
                if res.status != "completed":
                    ax.axvline(float(t[-1]), color=colour, ls="-.", lw=0.8)
            # each violation interval, listed in the run's colour
            for k, (colour, text) in enumerate(reversed(notes)):
                ax.text(0.01, 0.05 + 0.13 * k, text, transform=ax.transAxes, fontsize=6, color=colour,
                        ha="left", va="bottom", zorder=6,
                        bbox=dict(boxstyle="square,pad=0.15", fc="white", ec="none", alpha=0.8))
            ax.axhline(0.0, color="k", lw=0.7)
            label = _NEAREST_SAFETY_LABEL if (several and name == "safety") else _MARGIN_LABEL[name]
            ax.set_ylabel(f"{label} (m)")
            # keep the bulk visible when a run blows up at its end
            bulk = [
                np.percentile(np.asarray(r.signals[f"margin_{name}"])[np.isfinite(r.signals[f"margin_{name}"])], 99)
                for r in results.values()
                if np.isfinite(r.signals[f"margin_{name}"]).any()
            ]
            top = max(bulk) if bulk else 1.0
            low = min(min(lows), 0.0)
            pad = 0.12 * (top - low) if top > low else 1.0
            ax.set_ylim(low - pad - 0.13 * len(notes) * (top - low + 2 * pad), top + pad)
        axes[0].legend(loc="upper right")
        axes[-1].set_xlabel(r"time $t$ (s)")
        fig.suptitle("constraint margins (negative: violated; shaded: violation interval, depth and duration)")
    return fig


def write_comparison_figures(results: Mapping[str, SimulationResult], out: Path) -> list[Path]:
    """Write :data:`COMPARISON_FIGURES` into ``out``; returns their paths."""
    from quadguard.plots import figures as plots

    out = Path(out)
    makers = (plots.plot_safety_comparison, plots.plot_trajectory_overlay, plot_margin_comparison)
    paths = []
    for name, make in zip(COMPARISON_FIGURES, makers):
        fig = make(results)
        paths.append(plots.save_figure(fig, out / name))
        fig.clear()
    return paths


__all__ = ["COMPARISON_FIGURES", "plot_margin_comparison", "plot_safety_comparison", "plot_trajectory_overlay", "write_comparison_figures"]
