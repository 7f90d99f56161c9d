"""Figures of a run: the analogues of Figs 4-10 of Jin & Hu, and comparison figures.

Every public function takes a finished :class:`~quadguard.simulate.SimulationResult`
(it never runs a simulation), draws on the Axes it is given or on a new
:class:`matplotlib.figure.Figure`, and returns the new Figure (``ax=None``) or the
Axes it drew on. Figures are built with the object-oriented API on an Agg canvas;
nothing touches ``matplotlib.pyplot``, so no figure outlives the caller's reference
and no global state changes (the house style is applied through
:func:`matplotlib.rc_context`).

Conventions shared by every figure:

* the paper's notation in mathtext, with units;
* time-series plots shade each interval where a constraint margin was negative
  (:func:`quadguard.metrics.violation_intervals` on ``margin_safety``,
  ``margin_upper``, ``margin_lower``, ``margin_bound``) as translucent red spans, and
  a run that ended early gets a vertical line at its end time labelled with the
  reason;
* a signal that spans orders of magnitude more than its bulk (the printed law's
  thrust reaches ~1e12 N in its last step) has its view clipped to the bulk, with
  off-scale samples marked by arrow heads on the axis edge and the peak stated in
  the legend;
* the frame is z-down (eq 1: gravity is ``+g e_z``), so trajectories are drawn
  against the altitude ``-z``.

:func:`plot_run` writes them all as PNGs with stable names.
"""

from __future__ import annotations

import functools
import math
import os
import secrets
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from types import MappingProxyType
from typing import Any

import matplotlib
import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Circle, Patch
from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter
from matplotlib.transforms import blended_transform_factory

from quadguard.errors import QuadguardError
from quadguard.metrics import violation_intervals
from quadguard.simulate import MARGIN_NAMES, SimulationResult

# --- house style ----------------------------------------------------------------------

#: Single- and double-column widths of a two-column paper, inches.
SINGLE_COLUMN = 3.5
DOUBLE_COLUMN = 7.16
#: Resolution of the PNGs written by :func:`plot_run`.
DPI = 200

#: rc parameters every figure is drawn under (applied with ``rc_context``).
STYLE: Mapping[str, Any] = MappingProxyType(
    {
        "font.family": "serif",
        "font.serif": ["STIXGeneral", "DejaVu Serif"],
        "mathtext.fontset": "stix",
        "font.size": 8.0,
        "axes.labelsize": 8.0,
        "axes.titlesize": 8.0,
        "legend.fontsize": 6.5,
        "xtick.labelsize": 7.0,
        "ytick.labelsize": 7.0,
        "axes.linewidth": 0.6,
        "lines.linewidth": 1.1,
        "xtick.major.width": 0.6,
        "ytick.major.width": 0.6,
        "xtick.direction": "in",
        "ytick.direction": "in",
        "xtick.top": True,
        "ytick.right": True,
        "axes.grid": True,
        "grid.linewidth": 0.4,
        "grid.alpha": 0.35,
        "legend.frameon": True,
        "legend.framealpha": 0.85,
        "legend.edgecolor": "0.8",
        "legend.fancybox": False,
        "legend.handlelength": 2.2,
        "legend.borderpad": 0.3,
        "legend.labelspacing": 0.25,
        "savefig.dpi": DPI,
        "figure.dpi": 100,
        "figure.constrained_layout.use": False,
    }
)

#: Colours (Okabe-Ito, colour-blind safe), one meaning each throughout.
COLOURS: Mapping[str, str] = MappingProxyType(
    {
        "vehicle": "#0072B2",  # the quadrotor's own signals: p, d_a, d_e, Theta, F, tau, sdot
        "desired": "#000000",  # references: p_d, Theta_d, v_d, m g
        "bound": "#D55E00",  # constraint functions: Omega_a, Omega_H
        "eps": "#009E73",  # the lower bound eps and the target 2 eps
        "attacker": "#E69F00",  # the attacker
        "command": "#7F7F7F",  # the filtered attitude command actually tracked
        "violation": "#D62728",  # constraint-violation spans
        "stop": "#000000",  # the early-stop marker
        "obstacle": "#8C8C8C",
    }
)

#: Colours of the runs of a comparison figure, in order.
RUN_COLOURS: tuple[str, ...] = ("#0072B2", "#D55E00", "#009E73", "#CC79A7", "#56B4E9", "#E69F00", "#000000")

#: File names written by :func:`plot_run`, in order.
FIGURE_NAMES: tuple[str, ...] = (
    "fig4_safety.png",
    "fig5_trajectory.png",
    "fig6_tracking.png",
    "fig7_attitude.png",
    "fig8_thrust.png",
    "fig9_torques.png",
    "fig10_path_speed.png",
)

_SHORT_CONSTRAINT = {
    "safety": "safety",
    "upper": "upper bound",
    "lower": "lower bound",
    "bound": r"$\Omega_\mathrm{H} \leq 2\varepsilon$",
    "non_finite": "non-finite state",
    "thrust_reversal": "thrust turned over",
}
_SHORT_STATUS = {
    "thrust_reversed": "thrust turned over",
    "step_size_collapsed": "step size collapsed",
    "max_steps_reached": "step budget used",
    "non_finite": "non-finite state",
    "solver_failed": "solver failed",
}
_TIME_LABEL = r"time $t$ (s)"
_ALTITUDE_LABEL = r"altitude $-z$ (m)"

#: The view of a signal is clipped when its largest deviation from the median exceeds
#: ``_CLIP_TRIGGER`` times its 95th-percentile deviation; it then shows the samples
#: within ``_CLIP_KEEP`` times that deviation.
_CLIP_TRIGGER = 50.0
_CLIP_KEEP = 10.0


def _styled(fn: Callable) -> Callable:
    """Run ``fn`` under the house style (``rc_context``: nothing global changes)."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with matplotlib.rc_context(dict(STYLE)):
            return fn(*args, **kwargs)

    return wrapper


def _new_figure(width: float, height: float) -> Figure:
    fig = Figure(figsize=(width, height), layout="constrained")
    FigureCanvasAgg(fig)
    fig.get_layout_engine().set(w_pad=0.02, h_pad=0.02, wspace=0.02, hspace=0.02)
    return fig


def _axes_or_new(ax: Axes | None, width: float = SINGLE_COLUMN, height: float = 2.4) -> tuple[Axes, Figure | None]:
    if ax is not None:
        return ax, None
    fig = _new_figure(width, height)
    return fig.add_subplot(), fig


# --- input checks -----------------------------------------------------------------------


def _signal(result: SimulationResult, name: str) -> np.ndarray:
    try:
        x = result.signals[name]
    except KeyError:
        raise QuadguardError(
            f"the result has no signal '{name}' (it has: {', '.join(sorted(result.signals))}); "
            "pass a SimulationResult from quadguard.simulate.simulate"
        ) from None
    x = np.asarray(x, dtype=float)
    if x.shape[:1] != np.shape(result.t):
        raise QuadguardError(
            f"signal '{name}' has {x.shape[0] if x.ndim else 0} samples but the result has "
            f"{np.size(result.t)} saved times; slice t and every signal together"
        )
    return x


def _times(result: SimulationResult) -> np.ndarray:
    t = np.asarray(result.t, dtype=float)
    if t.ndim != 1 or t.size < 1:
        raise QuadguardError("the result has no saved samples to plot (result.t is empty)")
    return t


def _check_results(results: Mapping[str, SimulationResult]) -> None:
    if not isinstance(results, Mapping) or not results:
        raise QuadguardError(
            "pass the runs to compare as a non-empty dict {controller name: SimulationResult}"
        )


# --- robust view limits -------------------------------------------------------------------


class _Clip:
    """A clipped view of one signal: ``(lo, hi)`` in data units and what fell outside."""

    def __init__(self, lo: float, hi: float, x_min: float, x_max: float):
        self.lo, self.hi, self.x_min, self.x_max = lo, hi, x_min, x_max


def _robust_view(x: np.ndarray, log: bool = False) -> tuple[float, float, _Clip | None] | None:
    """Data range of ``x`` for the view, clipped to the bulk when a few samples are
    orders of magnitude away from it. ``None`` when nothing is finite."""
    x = np.asarray(x, dtype=float).ravel()
    x = x[np.isfinite(x) & (x > 0)] if log else x[np.isfinite(x)]
    if x.size == 0:
        return None
    y = np.log10(x) if log else x
    lo, hi = float(y.min()), float(y.max())
    if y.size >= 5:
        med = float(np.median(y))
        dev = np.abs(y - med)
        scale = float(np.percentile(dev, 95))
        if scale <= 0.0:
            scale = float(np.percentile(dev, 99))
        if scale > 0.0 and dev.max() > _CLIP_TRIGGER * scale:
            inl = y[dev <= _CLIP_KEEP * scale]
            vlo, vhi = float(inl.min()), float(inl.max())
            back = (lambda v: 10.0**v) if log else (lambda v: v)
            clip = _Clip(back(vlo), back(vhi), float(x.min()), float(x.max()))
            return back(vlo), back(vhi), clip
    back = (lambda v: 10.0**v) if log else (lambda v: v)
    return back(lo), back(hi), None


def _sci(v: float) -> str:
    """``v`` for a legend: plain when moderate, ``a x 10^b`` (mathtext) otherwise."""
    if v == 0 or 1e-3 <= abs(v) < 1e4:
        return f"{v:.4g}"
    exp = int(math.floor(math.log10(abs(v))))
    mant = v / 10.0**exp
    return rf"${mant:.2g}\times10^{{{exp}}}$"


def _apply_view(ax: Axes, series: Sequence[tuple[np.ndarray, np.ndarray, str, str, str]], log: bool = False) -> None:
    """Set the y-limits from the plotted series; clip to the bulk where a signal
    explodes, marking the off-scale samples on the axis edge.

    ``series``: ``(t, x, colour, symbol, unit)`` for each plotted curve.
    """
    views = []
    clipped = []
    for t, x, colour, symbol, unit in series:
        v = _robust_view(x, log=log)
        if v is None:
            continue
        views.append(v[:2])
        if v[2] is not None:
            clipped.append((t, np.asarray(x, dtype=float), colour, symbol, unit, v[2]))
    if not clipped and all(np.all(np.isfinite(np.asarray(s[1], dtype=float))) for s in series):
        return  # matplotlib's autoscaling sees the whole data and is fine
    if not views:
        return
    lo = min(v[0] for v in views)
    hi = max(v[1] for v in views)
    if log:
        llo, lhi = math.log10(lo), math.log10(hi)
        pad = 0.06 * max(lhi - llo, 0.1)
        ax.set_ylim(10 ** (llo - pad), 10 ** (lhi + pad))
    else:
        pad = 0.06 * (hi - lo) if hi > lo else max(abs(hi), 1.0) * 0.05
        ax.set_ylim(lo - pad, hi + pad)
    y0, y1 = ax.get_ylim()
    trans = blended_transform_factory(ax.transData, ax.transAxes)
    for t, x, colour, symbol, unit, _clip in clipped:
        t = np.asarray(t, dtype=float)
        hi_mask = np.isfinite(x) & (x > y1)
        lo_mask = np.isfinite(x) & (x < y0)
        parts = []
        if hi_mask.any():
            i = int(np.nanargmax(np.where(hi_mask, x, -np.inf)))
            parts.append(f"max {_sci(x[i])} {unit} at {t[i]:.2f} s")
            ax.plot(t[hi_mask], np.full(hi_mask.sum(), 0.985), ls="", marker="^", ms=3.5,
                    color=colour, transform=trans, clip_on=False, zorder=5)
        if lo_mask.any():
            i = int(np.nanargmin(np.where(lo_mask, x, np.inf)))
            parts.append(f"min {_sci(x[i])} {unit} at {t[i]:.2f} s")
            ax.plot(t[lo_mask], np.full(lo_mask.sum(), 0.015), ls="", marker="v", ms=3.5,
                    color=colour, transform=trans, clip_on=False, zorder=5)
        if parts:
            ax.plot([], [], ls="", marker="^" if hi_mask.any() else "v", ms=3.5, color=colour,
                    label=f"{symbol} off scale (view clipped): " + ", ".join(parts))


# --- violation spans and the early-stop marker ----------------------------------------------


def _violations(result: SimulationResult, names: Sequence[str] = MARGIN_NAMES) -> list[tuple[str, dict]]:
    """``(constraint, interval)`` for every interval where a margin was negative."""
    t = _times(result)
    out = []
    for name in names:
        key = f"margin_{name}"
        if key not in result.signals:
            continue
        margin = _signal(result, key)
        out.extend((name, iv) for iv in violation_intervals(t, margin))
    return out


def _span_extent(t: np.ndarray, iv: dict) -> tuple[float, float]:
    """The span drawn for an interval of saved samples: half a sample spacing either
    side, inside the run (a one-sample violation stays visible)."""
    dt = float(np.median(np.diff(t))) if t.size > 1 else 0.0
    a = max(iv["t_start"] - 0.5 * dt, float(t[0]))
    b = min(iv["t_end"] + 0.5 * dt, float(t[-1]))
    if b <= a:
        b = a + max(0.5 * dt, 1e-9)
    return a, b


def _mark_violations(ax: Axes, result: SimulationResult, names: Sequence[str] = MARGIN_NAMES,
                     who: str | None = None, label: bool = True) -> list:
    """Shade each violation interval of ``result`` on ``ax`` (translucent red spans)."""
    t = _times(result)
    found = _violations(result, names)
    patches = []
    constraints = []
    for name, iv in found:
        a, b = _span_extent(t, iv)
        patch = ax.axvspan(a, b, color=COLOURS["violation"], alpha=0.18, lw=0, zorder=0)
        patch.set_gid("violation")
        patches.append(patch)
        if _SHORT_CONSTRAINT[name] not in constraints:
            constraints.append(_SHORT_CONSTRAINT[name])
    if patches and label:
        text = "violated: " + ", ".join(constraints)
        if who is not None:
            text = f"{who} " + text
        patches[0].set_label(text)
    return patches


def stop_reason(result: SimulationResult, detail: bool = True) -> str:
    """A short label for how a run ended early (``""`` for a completed run).

    With ``detail``, a solver stop names the constraint whose margin was smallest.
    """
    if result.status == "completed":
        return ""
    if result.violation is not None:
        name = result.violation.constraint
        reason = _SHORT_CONSTRAINT.get(name, name)
        if name not in ("non_finite", "thrust_reversal"):
            reason += " violated"
    else:
        reason = _SHORT_STATUS.get(result.status, result.status.replace("_", " "))
        if detail and result.status == "step_size_collapsed":  # the constraint it was closest to
            last = {k: float(result.signals[f"margin_{k}"][-1]) for k in MARGIN_NAMES
                    if f"margin_{k}" in result.signals}
            last = {k: v for k, v in last.items() if math.isfinite(v)}
            if last:
                reason += f" near {_SHORT_CONSTRAINT[min(last, key=last.get)]}"
    return f"stopped: {reason}"


def _mark_stop(ax: Axes, result: SimulationResult, colour: str | None = None, text: str | None = None,
               label: bool = True, level: int = 0, ha: str = "right") -> None:
    """A vertical line at the end time of a run that ended early; with ``label``, the
    reason is written just above the top spine, ending at the line (outside the data,
    so that it hides nothing); ``level`` stacks the labels of several runs, ``ha="left"``
    starts the label at the line (for a line in the left half of the axes)."""
    if result.status == "completed":
        return
    t_end = float(_times(result)[-1])
    colour = colour or COLOURS["stop"]
    ax.axvline(t_end, color=colour, ls="-.", lw=0.9, zorder=4)
    if label:
        trans = blended_transform_factory(ax.transData, ax.transAxes)
        ax.text(t_end, 1.015 + 0.075 * level, f"{text or stop_reason(result)} at {t_end:.2f} s", transform=trans,
                ha=ha, va="bottom", fontsize=6.5, color=colour)


def _time_limits(ax: Axes, results: Sequence[SimulationResult]) -> None:
    t0 = min(float(_times(r)[0]) for r in results)
    t1 = max(float(_times(r)[-1]) for r in results)
    if t1 <= t0:
        t1 = t0 + 1e-3
    early = any(r.status != "completed" for r in results)
    # room right of an early-stop line so that it does not hide under the spine
    ax.set_xlim(t0, t1 + (0.035 * (t1 - t0) if early else 0.0))


def _finish_time_axes(ax: Axes, result: SimulationResult, series, ylabel: str, *, log: bool = False,
                      legend: bool = True, xlabel: bool = True, stop_label: bool = True) -> None:
    """Shared decoration of a single-run time-series Axes."""
    if log:
        ax.set_yscale("log")
        # 1-2-5 ticks in plain numbers: the bounds eps = 0.05 and 2 eps = 0.1 read off directly
        ax.yaxis.set_major_locator(LogLocator(base=10.0, subs=(1.0, 2.0, 5.0)))
        ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
        ax.yaxis.set_minor_locator(LogLocator(base=10.0, subs=np.arange(1.0, 10.0)))
        ax.yaxis.set_minor_formatter(NullFormatter())
    _apply_view(ax, series, log=log)
    _mark_violations(ax, result)
    _mark_stop(ax, result, label=stop_label)
    _time_limits(ax, [result])
    ax.set_ylabel(ylabel)
    if xlabel:
        ax.set_xlabel(_TIME_LABEL)
    ax.grid(True, which="major")
    if legend:
        ax.legend(loc="best")


# --- Fig 4: safety --------------------------------------------------------------------------


@_styled
def plot_safety(result: SimulationResult, ax: Axes | None = None) -> Figure | Axes:
    """Fig 4: the attacker distance ``d_a(t)`` against the safety bound
    ``Omega_a(s(t))`` of eq (8).

    Args:
        result: a finished run.
        ax: Axes to draw on; a new single-column Figure when ``None``.

    Returns:
        The new Figure, or ``ax``.
    """
    ax, fig = _axes_or_new(ax)
    t = _times(result)
    d_a, Om = _signal(result, "d_a"), _signal(result, "Omega_a")
    ax.plot(t, d_a, color=COLOURS["vehicle"], label=r"$d_\mathrm{a}$")
    ax.plot(t, Om, color=COLOURS["bound"], ls="--", label=r"$\Omega_\mathrm{a}(s)$")
    _finish_time_axes(
        ax, result,
        [(t, d_a, COLOURS["vehicle"], r"$d_\mathrm{a}$", "m"), (t, Om, COLOURS["bound"], r"$\Omega_\mathrm{a}$", "m")],
        r"distance $d_\mathrm{a}$ (m)",
    )
    return fig if fig is not None else ax


@_styled
def plot_safety_comparison(results: Mapping[str, SimulationResult], ax: Axes | None = None) -> Figure | Axes:
    """Fig 4 of the paper: ``d_a(t)`` of each controller, each with its own
    ``Omega_a(s(t))`` (the path parameter ``s`` differs between runs).

    Safety violations (``margin_safety < 0``) are shaded red; a run that ended early
    gets a vertical line in its colour.

    Args:
        results: controller name -> run, in legend order.
        ax: Axes to draw on; a new single-column Figure when ``None``.

    Returns:
        The new Figure, or ``ax``.
    """
    _check_results(results)
    ax, fig = _axes_or_new(ax, height=2.9)
    series, handles, n_stops = [], [], 0
    t_first = min(float(_times(r)[0]) for r in results.values())
    t_last = max(float(_times(r)[-1]) for r in results.values())
    for i, (name, res) in enumerate(results.items()):
        colour = RUN_COLOURS[i % len(RUN_COLOURS)]
        t = _times(res)
        d_a, Om = _signal(res, "d_a"), _signal(res, "Omega_a")
        (line,) = ax.plot(t, d_a, color=colour, label=name)
        handles.append(line)
        ax.plot(t, Om, color=colour, ls="--", lw=0.9)
        series += [(t, d_a, colour, rf"$d_\mathrm{{a}}$ ({name})", "m"), (t, Om, colour, r"$\Omega_\mathrm{a}$", "m")]
        handles += _mark_violations(ax, res, names=("safety",), who=name)[:1]
        if res.status != "completed":  # several runs may stop: stack their labels
            t_end = float(t[-1])
            _mark_stop(ax, res, colour=colour, text=f"{name} {stop_reason(res, detail=False)}", level=n_stops,
                       ha="left" if t_end - t_first < 0.5 * (t_last - t_first) else "right")
            n_stops += 1
    handles += [
        Line2D([], [], color="0.2", label=r"$d_\mathrm{a}$ (solid)"),
        Line2D([], [], color="0.2", ls="--", lw=0.9, label=r"$\Omega_\mathrm{a}(s)$ of that run (dashed)"),
    ]
    _apply_view(ax, series)
    _time_limits(ax, list(results.values()))
    ax.set_xlabel(_TIME_LABEL)
    ax.set_ylabel(r"distance $d_\mathrm{a}$ (m)")
    handles += [h for h in ax.get_legend_handles_labels()[0] if "off scale" in h.get_label()]
    if fig is not None:  # below the axes: with several runs a legend inside hides curves
        fig.legend(handles=handles, loc="outside lower center", ncol=2)
    else:
        ax.legend(handles=handles, loc="best")
    return fig if fig is not None else ax


# --- Fig 5: trajectories ----------------------------------------------------------------------


def _altitude(p: np.ndarray) -> np.ndarray:
    return -p[:, 2]


def _obstacles(results: Sequence[SimulationResult]) -> list:
    """Distinct obstacles of the runs' scenarios (numpy tuples, for drawing)."""
    seen, out = set(), []
    for res in results:
        for c in getattr(res.scenario, "obstacles", ()) or ():
            key = (float(c.centre[0]), float(c.centre[1]), float(c.radius), float(c.z_min), float(c.z_max))
            if key not in seen:
                seen.add(key)
                out.append(key)
    return out


def _draw_cylinder_3d(ax, obstacle, alt_range: tuple[float, float] | None) -> None:
    cx, cy, r, z_min, z_max = obstacle
    a0, a1 = -z_max, -z_min  # altitude span of the cylinder (z-down frame)
    if alt_range is not None:  # keep the drawn part inside the view
        a0, a1 = max(a0, alt_range[0]), min(a1, alt_range[1])
        if a1 <= a0:
            return
    th = np.linspace(0.0, 2.0 * np.pi, 48)
    alt = np.array([a0, a1])
    TH, A = np.meshgrid(th, alt)
    X, Y = cx + r * np.cos(TH), cy + r * np.sin(TH)
    ax.plot_surface(X, Y, A, color=COLOURS["obstacle"], alpha=0.28, linewidth=0, shade=True,
                    antialiased=True, zorder=1)
    for a in alt:
        ax.plot(cx + r * np.cos(th), cy + r * np.sin(th), np.full_like(th, a),
                color=COLOURS["obstacle"], lw=0.5, zorder=1)


def _draw_circle_top(ax: Axes, obstacle) -> None:
    cx, cy, r, _, _ = obstacle
    ax.add_patch(Circle((cx, cy), r, fc=COLOURS["obstacle"], ec="0.35", lw=0.6, alpha=0.45, zorder=1))


def _path_lines(results: Mapping[str, SimulationResult], single: bool):
    """``(name, colour, p, p_d, p_a, result)`` for each run."""
    rows = []
    for i, (name, res) in enumerate(results.items()):
        colour = COLOURS["vehicle"] if single else RUN_COLOURS[i % len(RUN_COLOURS)]
        rows.append((name, colour, _signal(res, "p"), _signal(res, "p_d"), _signal(res, "p_a"), res))
    return rows


def _space_view(rows, obstacles) -> tuple[list[tuple[float, float]], bool]:
    """Per-axis (x, y, altitude) view limits over every drawn path and the obstacles'
    footprints; clipped when a path runs away by orders of magnitude."""
    limits, clipped = [], False
    for k in range(3):
        vals = []
        for _, _, p, p_d, p_a, _ in rows:
            for q in (p, p_d, p_a):
                vals.append(q[:, k] if k < 2 else _altitude(q))
        v = _robust_view(np.concatenate(vals))
        if v is None:
            limits.append((-1.0, 1.0))
            continue
        lo, hi, clip = v
        clipped |= clip is not None
        if k < 2:  # obstacles' footprints stay in view (their height is cut to the paths')
            for ob in obstacles:
                lo, hi = min(lo, ob[k] - ob[2]), max(hi, ob[k] + ob[2])
        if hi - lo < 1e-6:
            lo, hi = lo - 0.5, hi + 0.5
        limits.append((lo, hi))
    return limits, clipped


def _style_legend_handles(single: bool, rows, any_obstacle: bool, stopped: bool) -> list:
    h = []
    if single:
        h.append(Line2D([], [], color=COLOURS["vehicle"], label=r"quadrotor $p$"))
        h.append(Line2D([], [], color=COLOURS["desired"], ls="--", lw=0.9, label=r"desired $p_\mathrm{d}$"))
        h.append(Line2D([], [], color=COLOURS["attacker"], ls="-", label=r"attacker $p_\mathrm{a}$"))
    else:
        for name, colour, *_ in rows:
            h.append(Line2D([], [], color=colour, label=name))
        h.append(Line2D([], [], color="0.2", label=r"quadrotor $p$"))
        h.append(Line2D([], [], color="0.2", ls="--", lw=0.8, label=r"desired $p_\mathrm{d}$"))
        h.append(Line2D([], [], color="0.2", ls=":", lw=1.1, label=r"attacker $p_\mathrm{a}$"))
    h.append(Line2D([], [], ls="", marker="o", mfc="white", mec="0.2", ms=4, label="start"))
    h.append(Line2D([], [], ls="", marker="s", mfc="0.2", mec="0.2", ms=3.5, label="end"))
    if stopped:
        h.append(Line2D([], [], ls="", marker="X", mfc="0.2", mec="0.2", ms=5, label="end (stopped early)"))
    if any_obstacle:
        h.append(Patch(fc=COLOURS["obstacle"], ec="0.35", alpha=0.45, label="obstacle"))
    return h


def _draw_paths(ax, rows, single: bool, three_d: bool) -> None:
    for _name, colour, p, p_d, p_a, res in rows:
        att_colour = COLOURS["attacker"] if single else colour
        att_ls = "-" if single else ":"
        des_colour = COLOURS["desired"] if single else colour

        def coords(q):
            return (q[:, 0], q[:, 1], _altitude(q)) if three_d else (q[:, 0], q[:, 1])

        ax.plot(*coords(p_d), color=des_colour, ls="--", lw=0.8, alpha=0.9 if single else 0.6, zorder=2)
        ax.plot(*coords(p_a), color=att_colour, ls=att_ls, lw=1.0 if single else 1.1, zorder=2)
        ax.plot(*coords(p), color=colour, lw=1.2, zorder=3)
        end_marker = "s" if res.status == "completed" else "X"
        for q, c in ((p, colour), (p_a, att_colour)):
            start, end = [x[0] for x in coords(q)], [x[-1] for x in coords(q)]
            ax.plot(*[[v] for v in start], ls="", marker="o", mfc="white", mec=c, mew=1.0, ms=4, zorder=4)
            ax.plot(*[[v] for v in end], ls="", marker=end_marker, mfc=c, mec=c, ms=3.5 if end_marker == "s" else 5,
                    zorder=4)


def _trajectory_3d(ax, results: Mapping[str, SimulationResult], single: bool, legend: bool) -> None:
    if getattr(ax, "name", "") != "3d":
        raise QuadguardError(
            "plot_trajectory_3d needs a 3D Axes: create it with fig.add_subplot(projection='3d')"
        )
    rows = _path_lines(results, single)
    obstacles = _obstacles([r[-1] for r in rows])
    limits, clipped = _space_view(rows, obstacles)
    for ob in obstacles:
        _draw_cylinder_3d(ax, ob, limits[2])
    _draw_paths(ax, rows, single, three_d=True)
    pads = [0.03 * (hi - lo) for lo, hi in limits]
    floor = limits[2][0] - pads[2]
    for _, colour, p, _, p_a, _ in rows:  # shadows on the floor make the 3D shape readable
        for q, c in ((p, colour), (p_a, COLOURS["attacker"] if single else colour)):
            ax.plot(q[:, 0], q[:, 1], np.full(q.shape[0], floor), color=c, lw=0.6, alpha=0.3, zorder=1)
    ax.set_xlim(limits[0][0] - pads[0], limits[0][1] + pads[0])
    ax.set_ylim(limits[1][0] - pads[1], limits[1][1] + pads[1])
    ax.set_zlim(limits[2][0] - pads[2], limits[2][1] + pads[2])
    # x and y to the same scale; the altitude compressed to a readable box
    xr, yr, zr = (hi - lo + 2 * pad for (lo, hi), pad in zip(limits, pads))
    ax.set_box_aspect((xr, yr, min(zr, 0.9 * max(xr, yr))), zoom=0.92)
    ax.set_xlabel(r"$x$ (m)", labelpad=-4)
    ax.set_ylabel(r"$y$ (m)", labelpad=-4)
    ax.set_zlabel(_ALTITUDE_LABEL, labelpad=-5)
    ax.tick_params(axis="x", pad=-3)
    ax.tick_params(axis="y", pad=-3)
    ax.tick_params(axis="z", pad=-1)
    ax.view_init(elev=30, azim=-70)
    for axis in (ax.xaxis, ax.yaxis, ax.zaxis):
        axis.pane.set_facecolor((1.0, 1.0, 1.0, 0.0))
        axis.pane.set_edgecolor((0.75, 0.75, 0.75, 1.0))
        axis._axinfo["grid"]["linewidth"] = 0.35
        axis._axinfo["grid"]["color"] = (0.82, 0.82, 0.82, 1.0)
    if clipped:
        ax.set_title("view clipped to the bulk of the paths", fontsize=6.5)
    if legend:
        stopped = any(r[-1].status != "completed" for r in rows)
        ax.legend(handles=_style_legend_handles(single, rows, bool(obstacles), stopped), loc="upper left",
                  bbox_to_anchor=(0.0, 1.0))


def _trajectory_top(ax: Axes, results: Mapping[str, SimulationResult], single: bool, legend: bool) -> None:
    rows = _path_lines(results, single)
    obstacles = _obstacles([r[-1] for r in rows])
    limits, clipped = _space_view(rows, obstacles)
    for ob in obstacles:
        _draw_circle_top(ax, ob)
    _draw_paths(ax, rows, single, three_d=False)
    pads = [0.05 * (hi - lo) for lo, hi in limits[:2]]
    ax.set_xlim(limits[0][0] - pads[0], limits[0][1] + pads[0])
    ax.set_ylim(limits[1][0] - pads[1], limits[1][1] + pads[1])
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel(r"$x$ (m)")
    ax.set_ylabel(r"$y$ (m)")
    ax.set_title("top-down view" + (" (view clipped to the bulk of the paths)" if clipped else ""), fontsize=7)
    if legend:
        stopped = any(r[-1].status != "completed" for r in rows)
        ax.legend(handles=_style_legend_handles(single, rows, bool(obstacles), stopped), loc="best")


@_styled
def plot_trajectory_3d(result: SimulationResult, ax=None) -> Figure | Axes:
    """Fig 5 (left): the quadrotor path ``p``, the desired path ``p_d`` (which moves
    away from the attacker, eq 7) and the attacker path ``p_a`` in 3D, with start
    and end markers and the scenario's obstacles as cylinders. The vertical axis is
    the altitude ``-z`` (the frame is z-down).

    Args:
        result: a finished run.
        ax: a 3D Axes (``projection='3d'``) to draw on; a new Figure when ``None``.

    Returns:
        The new Figure, or ``ax``.
    """
    fig = None
    if ax is None:
        fig = _new_figure(SINGLE_COLUMN, 3.3)
        ax = fig.add_subplot(projection="3d")
    _trajectory_3d(ax, {"run": result}, single=True, legend=True)
    return fig if fig is not None else ax


@_styled
def plot_trajectory_top(result: SimulationResult, ax: Axes | None = None) -> Figure | Axes:
    """Fig 5 (right): the paths of :func:`plot_trajectory_3d` seen from above (x-y
    plane), with the obstacles as circles.

    Args:
        result: a finished run.
        ax: Axes to draw on; a new Figure when ``None``.

    Returns:
        The new Figure, or ``ax``.
    """
    ax, fig = _axes_or_new(ax, height=3.0)
    _trajectory_top(ax, {"run": result}, single=True, legend=True)
    return fig if fig is not None else ax


def _trajectory_pair(results: Mapping[str, SimulationResult], single: bool) -> Figure:
    fig = _new_figure(DOUBLE_COLUMN, 3.3)
    gs = fig.add_gridspec(1, 2, width_ratios=[1.5, 1.0])
    ax3 = fig.add_subplot(gs[0, 0], projection="3d")
    ax2 = fig.add_subplot(gs[0, 1])
    _trajectory_3d(ax3, results, single, legend=False)
    _trajectory_top(ax2, results, single, legend=False)
    stopped = any(r.status != "completed" for r in results.values())
    rows = _path_lines(results, single)
    handles = _style_legend_handles(single, rows, bool(_obstacles(list(results.values()))), stopped)
    fig.legend(handles=handles, loc="outside lower center", ncol=min(len(handles), 8))
    return fig


@_styled
def plot_trajectory(result: SimulationResult) -> Figure:
    """Fig 5: :func:`plot_trajectory_3d` and :func:`plot_trajectory_top` side by
    side (double column), with one legend."""
    return _trajectory_pair({"run": result}, single=True)


@_styled
def plot_trajectory_overlay(results: Mapping[str, SimulationResult]) -> Figure:
    """Fig 5 for a comparison: every controller's path in its own colour (solid),
    its desired path (dashed) and the attacker path of that run (dotted; the
    attacker reacts to the vehicle, so it differs between runs), in 3D and top-down.

    Args:
        results: controller name -> run, in legend order.

    Returns:
        A double-column Figure.
    """
    _check_results(results)
    return _trajectory_pair(dict(results), single=False)


# --- Fig 6: tracking --------------------------------------------------------------------------


@_styled
def plot_tracking(result: SimulationResult, ax: Axes | None = None) -> Figure | Axes:
    """Fig 6: the tracking error ``d_e(t)`` inside its bounds ``eps < d_e <
    Omega_H(s, d_a)`` (eq 11), with the target ``2 eps`` (dashed) to which the
    composite barrier steers ``d_e``.

    The y-axis is logarithmic (``d_e`` spans ``Omega_H ~ 8 m`` down to ``eps = 0.05
    m``) unless a plotted value is not positive.

    Args:
        result: a finished run.
        ax: Axes to draw on; a new single-column Figure when ``None``.

    Returns:
        The new Figure, or ``ax``.
    """
    ax, fig = _axes_or_new(ax, height=2.5)
    t = _times(result)
    d_e, Om, eps = _signal(result, "d_e"), _signal(result, "Omega_H"), _signal(result, "eps")
    ax.plot(t, Om, color=COLOURS["bound"], ls="-", lw=1.0, label=r"$\Omega_\mathrm{H}(s, d_\mathrm{a})$")
    ax.plot(t, 2 * eps, color=COLOURS["eps"], ls="--", lw=0.9, label=r"$2\varepsilon$ (target)")
    ax.plot(t, eps, color=COLOURS["eps"], ls=":", lw=1.1, label=r"$\varepsilon$")
    ax.plot(t, d_e, color=COLOURS["vehicle"], label=r"$d_\mathrm{e}$")
    stacked = np.concatenate([d_e, Om, eps])
    log = bool(np.all(np.isfinite(stacked)) and np.all(stacked > 0))
    # legend ordered d_e first, then the bounds
    handles, labels = ax.get_legend_handles_labels()
    _finish_time_axes(
        ax, result,
        [(t, d_e, COLOURS["vehicle"], r"$d_\mathrm{e}$", "m"), (t, Om, COLOURS["bound"], r"$\Omega_\mathrm{H}$", "m"),
         (t, eps, COLOURS["eps"], r"$\varepsilon$", "m")],
        r"tracking error $d_\mathrm{e}$ (m)" + (", log scale" if log else ""),
        log=log, legend=False,
    )
    handles, labels = ax.get_legend_handles_labels()
    order = sorted(range(len(labels)), key=lambda i: 0 if labels[i] == r"$d_\mathrm{e}$" else 1)
    ax.legend([handles[i] for i in order], [labels[i] for i in order], loc="best", ncol=2)
    return fig if fig is not None else ax


# --- Fig 7: attitude ---------------------------------------------------------------------------

_ANGLES = (r"\phi", r"\theta", r"\psi")


@_styled
def plot_attitude(result: SimulationResult) -> Figure:
    """Fig 7: roll, pitch and yaw ``phi, theta, psi`` (solid) with the commands
    ``phi_d, theta_d, psi_d`` extracted from ``u`` by eqs (57)-(59) (dashed) and,
    when the controller filters them (``ctrl_Theta_ref``), the filtered command the
    attitude loop actually tracks (thin dotted), in three stacked panels.

    Returns:
        A single-column Figure.
    """
    t = _times(result)
    Theta, Theta_d = _signal(result, "Theta"), _signal(result, "Theta_d")
    ref = _signal(result, "ctrl_Theta_ref") if "ctrl_Theta_ref" in result.signals else None
    if ref is not None and np.allclose(ref, Theta_d, rtol=0, atol=1e-12, equal_nan=True):
        ref = None  # no filter: the reference is the command itself
    fig = _new_figure(SINGLE_COLUMN, 4.2)
    axes = fig.subplots(3, 1, sharex=True)
    for k, (ax, a) in enumerate(zip(axes, _ANGLES)):
        ax.plot(t, Theta_d[:, k], color=COLOURS["desired"], ls="--", lw=0.8, label=rf"${a}_\mathrm{{d}}$", zorder=3)
        series = [(t, Theta_d[:, k], COLOURS["desired"], rf"${a}_\mathrm{{d}}$", "rad")]
        if ref is not None:
            ax.plot(t, ref[:, k], color=COLOURS["command"], ls=":", lw=0.9,
                    label=rf"${a}_\mathrm{{c}}$ (filtered)", zorder=4)
            series.append((t, ref[:, k], COLOURS["command"], rf"${a}_\mathrm{{c}}$", "rad"))
        ax.plot(t, Theta[:, k], color=COLOURS["vehicle"], lw=1.0, label=rf"${a}$", zorder=2)
        series.append((t, Theta[:, k], COLOURS["vehicle"], rf"${a}$", "rad"))
        _finish_time_axes(ax, result, series, rf"${a}$ (rad)", legend=False, xlabel=(k == 2), stop_label=(k == 0))
        handles, labels = ax.get_legend_handles_labels()
        order = sorted(range(len(labels)), key=lambda i: 0 if labels[i] == rf"${a}$" else 1)
        ax.legend([handles[i] for i in order], [labels[i] for i in order], loc="best", ncol=3 if ref is not None else 2,
                  columnspacing=1.0)
    fig.align_ylabels(axes)
    return fig


# --- Fig 8: thrust -------------------------------------------------------------------------------


@_styled
def plot_thrust(result: SimulationResult, ax: Axes | None = None) -> Figure | Axes:
    """Fig 8: the thrust ``F(t)`` (eq 57) with the hover thrust ``m g`` (dashed).

    Args:
        result: a finished run.
        ax: Axes to draw on; a new single-column Figure when ``None``.

    Returns:
        The new Figure, or ``ax``.
    """
    ax, fig = _axes_or_new(ax)
    t = _times(result)
    F = _signal(result, "F")
    plant = result.scenario.plant
    mg = float(plant.m) * float(plant.g)
    ax.plot(t, F, color=COLOURS["vehicle"], label=r"$F$ (demanded)")
    series = [(t, F, COLOURS["vehicle"], r"$F$", "N"), (t, np.full_like(t, mg), COLOURS["desired"], r"$mg$", "N")]
    if "F_delivered" in result.signals and np.any(_signal(result, "F_delivered") != F):
        F_del = _signal(result, "F_delivered")
        ax.plot(t, F_del, color=COLOURS["attacker"], lw=0.9, ls="-.", label=r"$F$ delivered")
        series.append((t, F_del, COLOURS["attacker"], r"$F$ delivered", "N"))
    ax.axhline(mg, color=COLOURS["desired"], ls="--", lw=0.9, label=rf"$mg$ = {mg:.2f} N (hover)")
    F_max = float(plant.F_max)
    if np.isfinite(F_max) and F.max() > 0.8 * F_max:  # the limit is in view
        ax.axhline(F_max, color="0.35", ls=":", lw=0.9, label=rf"$F_\mathrm{{max}}$ = {F_max:.3g} N")
    _finish_time_axes(ax, result, series, r"thrust $F$ (N)")
    return fig if fig is not None else ax


# --- Fig 9: torques ------------------------------------------------------------------------------


@_styled
def plot_torques(result: SimulationResult) -> Figure:
    """Fig 9: the torques ``tau_phi, tau_theta, tau_psi`` of the adaptive attitude
    law (40)-(43), in three stacked panels.

    Returns:
        A single-column Figure.
    """
    t = _times(result)
    tau = _signal(result, "tau")
    tau_del = _signal(result, "tau_delivered") if "tau_delivered" in result.signals else tau
    tau_max = np.broadcast_to(np.asarray(result.scenario.plant.tau_max, dtype=float), (3,))
    fig = _new_figure(SINGLE_COLUMN, 3.9)
    axes = fig.subplots(3, 1, sharex=True)
    for k, (ax, a) in enumerate(zip(axes, _ANGLES)):
        sym = rf"$\tau_{{{a}}}$"
        ax.plot(t, tau[:, k], color=COLOURS["vehicle"], lw=0.9, label=sym)
        ax.axhline(0.0, color="0.3", lw=0.5, zorder=1)
        if np.any(tau_del[:, k] != tau[:, k]):  # saturated: what the rotors gave, and the limit
            ax.plot(t, tau_del[:, k], color=COLOURS["attacker"], lw=0.8, ls="-.", label="delivered")
            for sign in (1.0, -1.0):
                ax.axhline(sign * tau_max[k], color="0.35", ls=":", lw=0.8)
        _finish_time_axes(ax, result, [(t, tau[:, k], COLOURS["vehicle"], sym, "N m")], sym + " (N m)",
                          xlabel=(k == 2), legend=False, stop_label=(k == 0))
        if ax.get_legend_handles_labels()[0][1:]:  # off-scale notes or violations: show them
            ax.legend(loc="best")
    fig.align_ylabels(axes)
    return fig


# --- Fig 10: path speed ------------------------------------------------------------------------------


@_styled
def plot_path_speed(result: SimulationResult, ax: Axes | None = None) -> Figure | Axes:
    """Fig 10: the path speed ``sdot(t)`` with the desired speed assignment
    ``v_d(s, d_a)`` that it tracks through the timing law (27).

    Args:
        result: a finished run.
        ax: Axes to draw on; a new single-column Figure when ``None``.

    Returns:
        The new Figure, or ``ax``.
    """
    ax, fig = _axes_or_new(ax)
    t = _times(result)
    sdot, v_d = _signal(result, "sdot"), _signal(result, "v_d")
    ax.plot(t, sdot, color=COLOURS["vehicle"], label=r"$\dot s$")
    ax.plot(t, v_d, color=COLOURS["desired"], ls="--", lw=0.9, label=r"$v_\mathrm{d}(s, d_\mathrm{a})$", zorder=3)
    _finish_time_axes(
        ax, result,
        [(t, sdot, COLOURS["vehicle"], r"$\dot s$", "1/s"), (t, v_d, COLOURS["desired"], r"$v_\mathrm{d}$", "1/s")],
        r"path speed $\dot s$ (1/s)",
    )
    return fig if fig is not None else ax


# --- all figures of a run -----------------------------------------------------------------------------


def save_figure(fig: Figure, path: str | os.PathLike, dpi: int = DPI) -> Path:
    """Write ``fig`` as a PNG atomically (a temporary file renamed into place)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # a plain open (not mkstemp, which makes the file 0600) so the PNG gets the umask's mode
    tmp = path.with_name(f".{path.stem}-{os.getpid()}-{secrets.token_hex(4)}.png")
    try:
        with open(tmp, "xb") as fh:
            with matplotlib.rc_context(dict(STYLE)):
                fig.savefig(fh, format="png", dpi=dpi, facecolor="white")
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def plot_run(result: SimulationResult, out_dir: str | os.PathLike) -> list[Path]:
    """Write Figs 4-10 of one run into ``out_dir`` as PNGs (:data:`FIGURE_NAMES`).

    Works for runs that ended early (down to two saved samples) and for runs whose
    signals blow up (views clipped to the bulk, see the module docstring).

    Returns:
        The paths written, in the order of :data:`FIGURE_NAMES`.
    """
    out = Path(out_dir)
    makers = (
        plot_safety,
        plot_trajectory,
        plot_tracking,
        plot_attitude,
        plot_thrust,
        plot_torques,
        plot_path_speed,
    )
    paths = []
    for name, make in zip(FIGURE_NAMES, makers):
        fig = make(result)
        paths.append(save_figure(fig, out / name))
        fig.clear()
    return paths


__all__ = [
    "COLOURS",
    "DOUBLE_COLUMN",
    "DPI",
    "FIGURE_NAMES",
    "SINGLE_COLUMN",
    "STYLE",
    "plot_attitude",
    "plot_path_speed",
    "plot_run",
    "plot_safety",
    "plot_safety_comparison",
    "plot_thrust",
    "plot_torques",
    "plot_tracking",
    "plot_trajectory",
    "plot_trajectory_3d",
    "plot_trajectory_overlay",
    "plot_trajectory_top",
    "save_figure",
    "stop_reason",
]
