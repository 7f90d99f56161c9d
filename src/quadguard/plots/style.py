"""House style of every quadguard figure: sizes, colours, robust view limits,
violation spans and the early-stop marker (shared by :mod:`.figures`, the comparison
and the sweep report)."""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Mapping, Sequence

from types import MappingProxyType
from typing import Any

import matplotlib
import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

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

#: Colours of the attackers of one run when it has several (the first is
#: ``COLOURS["attacker"]``, which a single attacker keeps); none is the vehicle's blue.
ATTACKER_COLOURS: tuple[str, ...] = ("#E69F00", "#CC79A7", "#009E73", "#56B4E9", "#7F7F7F", "#8C564B")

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


def to_figure_frame(p: np.ndarray) -> np.ndarray:
    """Positions in the figures' frame: x, y, altitude = -z (the paper's z points down)."""
    q = np.array(p, dtype=float, copy=True)
    q[..., 2] = -q[..., 2]
    return q


def attacker_colour(i: int, n: int) -> str:
    """The colour of attacker ``i`` (0-based) of ``n``: ``COLOURS["attacker"]`` when alone."""
    return COLOURS["attacker"] if n == 1 else ATTACKER_COLOURS[i % len(ATTACKER_COLOURS)]


def per_attacker(x, vector: bool = False) -> np.ndarray:
    """A per-attacker signal with its attacker axis: ``(T, N)`` (``vector``: ``(T, N, 3)``).
    A signal saved before attackers had an axis (``(T,)``, ``(T, 3)``) is one attacker."""
    x = np.asarray(x, dtype=float)
    if x.ndim == (2 if vector else 1):
        x = x[:, None]
    return x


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


def _attacker_signal(result: SimulationResult, name: str) -> np.ndarray:
    """``p_a`` as ``(T, N, 3)``, or ``d_a``, ``Omega_a``, ``margin_safety_i`` as ``(T, N)``."""
    return per_attacker(_signal(result, name), vector=(name == "p_a"))


def _n_attackers(result: SimulationResult) -> int:
    return int(_attacker_signal(result, "d_a").shape[1])


def _safety_margins(result: SimulationResult) -> np.ndarray:
    """``d_a,i - Omega_a,i(s)``, ``(T, N)`` (computed where a result lacks ``margin_safety_i``)."""
    if "margin_safety_i" in result.signals:
        return _attacker_signal(result, "margin_safety_i")
    return _attacker_signal(result, "d_a") - _attacker_signal(result, "Omega_a")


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

__all__ = [
    "ATTACKER_COLOURS",
    "COLOURS",
    "DOUBLE_COLUMN",
    "DPI",
    "FIGURE_NAMES",
    "RUN_COLOURS",
    "SINGLE_COLUMN",
    "STYLE",
    "attacker_colour",
    "per_attacker",
    "stop_reason",
    "to_figure_frame",
]
