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
  against the altitude ``-z``;
* with several attackers (``p_a`` ``(T, N, 3)``, ``d_a`` and ``Omega_a`` ``(T, N)``) each
  attacker has its own colour (:data:`~quadguard.plots.style.ATTACKER_COLOURS`) and is
  labelled "attacker i"; the safety margin that is shaded is the nearest threat's
  (``margin_safety``, ``min_i d_a,i - Omega_a,i``). A run with one attacker draws
  exactly the paper's figures.

:func:`plot_run` writes them all as PNGs with stable names.
"""

from __future__ import annotations

import os
import secrets
from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib
import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Circle, Patch

from quadguard.errors import QuadguardError

from quadguard.simulate import SimulationResult

from quadguard.plots.style import (  # noqa: F401
    ATTACKER_COLOURS,
    attacker_colour,
    _attacker_signal,
    _n_attackers,
    _safety_margins,
    SINGLE_COLUMN,
    DOUBLE_COLUMN,
    DPI,
    STYLE,
    COLOURS,
    RUN_COLOURS,
    FIGURE_NAMES,
    _TIME_LABEL,
    _ALTITUDE_LABEL,
    _styled,
    _new_figure,
    _axes_or_new,
    _signal,
    _times,
    _check_results,
    _robust_view,
    _apply_view,
    _mark_violations,
    stop_reason,
    _mark_stop,
    _time_limits,
    _finish_time_axes,
)


# --- Fig 4: safety --------------------------------------------------------------------------


def _d_label(i: int, n: int) -> str:
    """``d_a`` of attacker ``i`` (0-based) of ``n``, in mathtext."""
    return r"$d_\mathrm{a}$" if n == 1 else rf"$d_{{\mathrm{{a}},{i + 1}}}$"


def _Omega_label(i: int, n: int) -> str:
    return r"$\Omega_\mathrm{a}$" if n == 1 else rf"$\Omega_{{\mathrm{{a}},{i + 1}}}$"


_NEAREST_LABEL = r"$\min_i\,(d_{\mathrm{a},i} - \Omega_{\mathrm{a},i})$"


def _common_bound(Om: np.ndarray) -> bool:
    """Whether every attacker has the same ``Omega_a,i(s(t))`` (one curve serves all)."""
    return bool(np.allclose(Om, Om[:, :1], rtol=0.0, atol=1e-12, equal_nan=True))


def _shade_margin(ax: Axes, t: np.ndarray, margin: np.ndarray, label: str | None = None) -> list:
    """Red spans where ``margin < 0`` (as :func:`~quadguard.plots.style._mark_violations`,
    for a margin that is not one of the result's ``margin_*`` signals)."""
    from quadguard.metrics import violation_intervals
    from quadguard.plots.style import _span_extent

    patches = []
    for iv in violation_intervals(t, margin):
        a, b = _span_extent(t, iv)
        patch = ax.axvspan(a, b, color=COLOURS["violation"], alpha=0.18, lw=0, zorder=0)
        patch.set_gid("violation")
        patches.append(patch)
    if patches and label:
        patches[0].set_label(label)
    return patches


@_styled
def plot_safety(result: SimulationResult, ax: Axes | None = None) -> Figure | Axes:
    """Fig 4: the attacker distance ``d_a(t)`` against the safety bound
    ``Omega_a(s(t))`` of eq (8).

    With several attackers: each attacker's ``d_a,i`` in its colour against its bound
    ``Omega_a,i`` (one dashed curve when every attacker has the same bound), and the
    nearest threat's margin ``min_i (d_a,i - Omega_a,i)`` (dotted), whose negative
    stretches are the shaded safety violations.

    Args:
        result: a finished run.
        ax: Axes to draw on; a new single-column Figure when ``None``.

    Returns:
        The new Figure, or ``ax``.
    """
    t = _times(result)
    d_a, Om = _attacker_signal(result, "d_a"), _attacker_signal(result, "Omega_a")
    n = d_a.shape[1]
    if n == 1:
        ax, fig = _axes_or_new(ax)
        d_a, Om = d_a[:, 0], Om[:, 0]
        ax.plot(t, d_a, color=COLOURS["vehicle"], label=r"$d_\mathrm{a}$")
        ax.plot(t, Om, color=COLOURS["bound"], ls="--", label=r"$\Omega_\mathrm{a}(s)$")
        _finish_time_axes(
            ax, result,
            [(t, d_a, COLOURS["vehicle"], r"$d_\mathrm{a}$", "m"), (t, Om, COLOURS["bound"], r"$\Omega_\mathrm{a}$", "m")],
            r"distance $d_\mathrm{a}$ (m)",
        )
        return fig if fig is not None else ax
    ax, fig = _axes_or_new(ax, height=3.0)
    common = _common_bound(Om)
    series = []
    for i in range(n):
        colour = attacker_colour(i, n)
        ax.plot(t, d_a[:, i], color=colour, label=f"{_d_label(i, n)} (attacker {i + 1})")
        series.append((t, d_a[:, i], colour, _d_label(i, n), "m"))
        if not common:
            ax.plot(t, Om[:, i], color=colour, ls="--", lw=0.9, label=_Omega_label(i, n) + "$(s)$")
            series.append((t, Om[:, i], colour, _Omega_label(i, n), "m"))
    if common:
        ax.plot(t, Om[:, 0], color=COLOURS["bound"], ls="--", label=r"$\Omega_{\mathrm{a},i}(s)$, every attacker")
        series.append((t, Om[:, 0], COLOURS["bound"], r"$\Omega_\mathrm{a}$", "m"))
    margin = _signal(result, "margin_safety")
    ax.plot(t, margin, color=COLOURS["vehicle"], ls=":", lw=1.1, label="nearest threat " + _NEAREST_LABEL)
    series.append((t, margin, COLOURS["vehicle"], "nearest-threat margin", "m"))
    ax.axhline(0.0, color="0.3", lw=0.5, zorder=1)
    _finish_time_axes(ax, result, series, r"distance $d_{\mathrm{a},i}$, margin (m)", legend=False)
    if fig is not None:  # below the axes: N + 2 curves leave no room inside
        fig.legend(handles=ax.get_legend_handles_labels()[0], loc="outside lower center", ncol=2, columnspacing=1.0)
    else:
        ax.legend(loc="best", ncol=2, columnspacing=1.0)
    return fig if fig is not None else ax


def _stop_marks(ax: Axes, results: Mapping[str, SimulationResult], label: bool) -> None:
    """Each early stop as a vertical line in its run's colour; with ``label``, its reason
    above the axes (stacked when several runs stop)."""
    t_first = min(float(_times(r)[0]) for r in results.values())
    t_last = max(float(_times(r)[-1]) for r in results.values())
    n_stops = 0
    for i, (name, res) in enumerate(results.items()):
        if res.status == "completed":
            continue
        colour = RUN_COLOURS[i % len(RUN_COLOURS)]
        t_end = float(_times(res)[-1])
        _mark_stop(ax, res, colour=colour, text=f"{name} {stop_reason(res, detail=False)}", level=n_stops,
                   label=label, ha="left" if t_end - t_first < 0.5 * (t_last - t_first) else "right")
        n_stops += 1


@_styled
def plot_safety_comparison(results: Mapping[str, SimulationResult], ax: Axes | None = None) -> Figure | Axes:
    """Fig 4 of the paper: ``d_a(t)`` of each controller, each with its own
    ``Omega_a(s(t))`` (the path parameter ``s`` differs between runs).

    Safety violations (``margin_safety < 0``) are shaded red; a run that ended early
    gets a vertical line in its colour.

    With several attackers the figure has one panel per attacker (``d_a,i`` against
    ``Omega_a,i`` of every controller, that attacker's violations shaded) and a last
    panel with the nearest threat's margin ``min_i (d_a,i - Omega_a,i)`` of every
    controller; ``ax`` is then a sequence of ``N + 1`` Axes.

    Args:
        results: controller name -> run, in legend order.
        ax: Axes to draw on; a new single-column Figure when ``None``.

    Returns:
        The new Figure, or ``ax``.
    """
    _check_results(results)
    n = max(_n_attackers(r) for r in results.values())
    if n > 1:
        return _safety_comparison_panels(results, n, ax)
    ax, fig = _axes_or_new(ax, height=2.9)
    series, handles, n_stops = [], [], 0
    t_first = min(float(_times(r)[0]) for r in results.values())
    t_last = max(float(_times(r)[-1]) for r in results.values())
    for i, (name, res) in enumerate(results.items()):
        colour = RUN_COLOURS[i % len(RUN_COLOURS)]
        t = _times(res)
        d_a, Om = _attacker_signal(res, "d_a")[:, 0], _attacker_signal(res, "Omega_a")[:, 0]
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


def _safety_comparison_panels(results: Mapping[str, SimulationResult], n: int, ax) -> Figure | Sequence[Axes]:
    """:func:`plot_safety_comparison` with ``n > 1`` attackers: a panel per attacker and
    one of the nearest threat's margin."""
    fig = None
    if ax is None:
        fig = _new_figure(SINGLE_COLUMN, 1.55 * (n + 1) + 0.8)
        axes = list(fig.subplots(n + 1, 1, sharex=True))
    else:
        axes = [ax] if isinstance(ax, Axes) else list(ax)
        if len(axes) != n + 1:
            raise QuadguardError(
                f"with {n} attackers the safety comparison draws {n + 1} panels (one per attacker and the "
                f"nearest threat's margin); pass {n + 1} Axes, or none"
            )
    runs = list(results.values())
    handles = []
    for i, (name, res) in enumerate(results.items()):
        handles.append(Line2D([], [], color=RUN_COLOURS[i % len(RUN_COLOURS)], label=name))
    for k, a in enumerate(axes[:n]):  # attacker k: d_a,k against Omega_a,k of each run
        series = []
        for i, (name, res) in enumerate(results.items()):
            if _n_attackers(res) <= k:
                continue
            colour = RUN_COLOURS[i % len(RUN_COLOURS)]
            t = _times(res)
            d_a, Om = _attacker_signal(res, "d_a")[:, k], _attacker_signal(res, "Omega_a")[:, k]
            a.plot(t, d_a, color=colour)
            a.plot(t, Om, color=colour, ls="--", lw=0.9)
            series += [(t, d_a, colour, rf"{_d_label(k, n)} ({name})", "m"), (t, Om, colour, _Omega_label(k, n), "m")]
            handles += _shade_margin(a, t, _safety_margins(res)[:, k], f"{name} violated: safety (attacker {k + 1})")
        _apply_view(a, series)
        a.set_ylabel(f"attacker {k + 1}: {_d_label(k, n)} (m)")
    a = axes[n]  # the nearest threat's margin
    series = []
    a.axhline(0.0, color="0.3", lw=0.6, zorder=1)
    for i, (name, res) in enumerate(results.items()):
        colour = RUN_COLOURS[i % len(RUN_COLOURS)]
        t = _times(res)
        margin = _signal(res, "margin_safety")
        a.plot(t, margin, color=colour)
        series.append((t, margin, colour, f"margin ({name})", "m"))
        _mark_violations(a, res, names=("safety",), label=False)
    _apply_view(a, series)
    a.set_ylabel("nearest threat\n" + _NEAREST_LABEL + " (m)")
    for k, a in enumerate(axes):
        _stop_marks(a, results, label=(k == 0))
        _time_limits(a, runs)
        a.grid(True, which="major")
        handles += [h for h in a.get_legend_handles_labels()[0] if "off scale" in h.get_label()]
    axes[-1].set_xlabel(_TIME_LABEL)
    handles += [
        Line2D([], [], color="0.2", label=r"$d_{\mathrm{a},i}$ (solid)"),
        Line2D([], [], color="0.2", ls="--", lw=0.9, label=r"$\Omega_{\mathrm{a},i}(s)$ of that run (dashed)"),
    ]
    if fig is not None:
        fig.align_ylabels(axes)
        fig.legend(handles=handles, loc="outside lower center", ncol=2)
        return fig
    axes[0].legend(handles=handles, loc="best")
    return axes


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
    """``(name, colour, p, p_d, p_a, result)`` for each run; ``p_a`` is ``(T, N, 3)``."""
    rows = []
    for i, (name, res) in enumerate(results.items()):
        colour = COLOURS["vehicle"] if single else RUN_COLOURS[i % len(RUN_COLOURS)]
        rows.append((name, colour, _signal(res, "p"), _signal(res, "p_d"), _attacker_signal(res, "p_a"), res))
    return rows


def _closest_approaches(res: SimulationResult) -> list[tuple[np.ndarray, float, np.ndarray, int]]:
    """For each attacker of ``res``: its position at its closest approach (figure frame:
    x, y, altitude), ``Omega_a,i`` there, the vehicle's position then, and the attacker's
    index; attackers whose distance is never finite are left out."""
    p, p_a = _signal(res, "p"), _attacker_signal(res, "p_a")
    d_a, Om = _attacker_signal(res, "d_a"), _attacker_signal(res, "Omega_a")
    out = []
    for i in range(d_a.shape[1]):
        ok = np.isfinite(d_a[:, i]) & np.isfinite(Om[:, i]) & np.all(np.isfinite(p_a[:, i]), axis=1)
        if not ok.any():
            continue
        k = int(np.argmin(np.where(ok, d_a[:, i], np.inf)))
        fig_frame = np.array([1.0, 1.0, -1.0])
        out.append((p_a[k, i] * fig_frame, float(Om[k, i]), p[k] * fig_frame, i))
    return out


def _space_view(rows, obstacles, balls=()) -> tuple[list[tuple[float, float]], bool]:
    """Per-axis (x, y, altitude) view limits over every drawn path, the obstacles'
    footprints and the ``balls`` (``(centre, radius, ...)``); clipped when a path runs
    away by orders of magnitude."""
    limits, clipped = [], False
    for k in range(3):
        vals = []
        for _, _, p, p_d, p_a, _ in rows:
            for q in (p, p_d, *(p_a[:, i] for i in range(p_a.shape[1]))):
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
        for centre, r, *_ in balls:
            lo, hi = min(lo, centre[k] - r), max(hi, centre[k] + r)
        if hi - lo < 1e-6:
            lo, hi = lo - 0.5, hi + 0.5
        limits.append((lo, hi))
    return limits, clipped


def _rows_attackers(rows) -> int:
    return max(r[4].shape[1] for r in rows)


def _style_legend_handles(single: bool, rows, any_obstacle: bool, stopped: bool, balls: bool = False) -> list:
    h = []
    n = _rows_attackers(rows)
    if single:
        h.append(Line2D([], [], color=COLOURS["vehicle"], label=r"quadrotor $p$"))
        h.append(Line2D([], [], color=COLOURS["desired"], ls="--", lw=0.9, label=r"desired $p_\mathrm{d}$"))
        if n == 1:
            h.append(Line2D([], [], color=COLOURS["attacker"], ls="-", label=r"attacker $p_\mathrm{a}$"))
        else:
            h += [Line2D([], [], color=attacker_colour(i, n), ls="-", label=rf"attacker {i + 1} $p_{{\mathrm{{a}},{i + 1}}}$")
                  for i in range(n)]
    else:
        for name, colour, *_ in rows:
            h.append(Line2D([], [], color=colour, label=name))
        h.append(Line2D([], [], color="0.2", label=r"quadrotor $p$"))
        h.append(Line2D([], [], color="0.2", ls="--", lw=0.8, label=r"desired $p_\mathrm{d}$"))
        h.append(Line2D([], [], color="0.2", ls=":", lw=1.1,
                        label=r"attacker $p_\mathrm{a}$" if n == 1 else rf"attackers $p_{{\mathrm{{a}},i}}$ ({n})"))
    h.append(Line2D([], [], ls="", marker="o", mfc="white", mec="0.2", ms=4, label="start"))
    h.append(Line2D([], [], ls="", marker="s", mfc="0.2", mec="0.2", ms=3.5, label="end"))
    if stopped:
        h.append(Line2D([], [], ls="", marker="X", mfc="0.2", mec="0.2", ms=5, label="end (stopped early)"))
    if balls:
        h.append(Patch(fc="0.55", ec="0.35", alpha=0.35,
                       label=r"$\Omega_{\mathrm{a},i}$ ball at closest approach" if n > 1
                       else r"$\Omega_\mathrm{a}$ ball at closest approach"))
    if any_obstacle:
        h.append(Patch(fc=COLOURS["obstacle"], ec="0.35", alpha=0.45, label="obstacle"))
    return h


def _draw_paths(ax, rows, single: bool, three_d: bool) -> None:
    for _name, colour, p, p_d, p_a, res in rows:
        n = p_a.shape[1]
        att_colours = [attacker_colour(i, n) if single else colour for i in range(n)]
        att_ls = "-" if single else ":"
        des_colour = COLOURS["desired"] if single else colour

        def coords(q):
            return (q[:, 0], q[:, 1], _altitude(q)) if three_d else (q[:, 0], q[:, 1])

        ax.plot(*coords(p_d), color=des_colour, ls="--", lw=0.8, alpha=0.9 if single else 0.6, zorder=2)
        for i in range(n):  # gid: which artist is whose path (no effect on the drawing)
            ax.plot(*coords(p_a[:, i]), color=att_colours[i], ls=att_ls, lw=1.0 if single else 1.1, zorder=2,
                    gid=f"attacker_path_{i + 1}")
        ax.plot(*coords(p), color=colour, lw=1.2, zorder=3, gid="vehicle_path")
        end_marker = "s" if res.status == "completed" else "X"
        for q, c in ((p, colour), *((p_a[:, i], att_colours[i]) for i in range(n))):
            start, end = [x[0] for x in coords(q)], [x[-1] for x in coords(q)]
            ax.plot(*[[v] for v in start], ls="", marker="o", mfc="white", mec=c, mew=1.0, ms=4, zorder=4)
            ax.plot(*[[v] for v in end], ls="", marker=end_marker, mfc=c, mec=c, ms=3.5 if end_marker == "s" else 5,
                    zorder=4)


def _draw_balls_3d(ax, balls, n: int) -> None:
    """Each attacker's ball ``|x - p_a,i| = Omega_a,i`` at its closest approach, with the
    segment to where the vehicle was then (its length is the closest distance)."""
    u, v = np.meshgrid(np.linspace(0.0, 2.0 * np.pi, 25), np.linspace(0.0, np.pi, 13))
    unit = np.stack([np.cos(u) * np.sin(v), np.sin(u) * np.sin(v), np.cos(v)])
    for centre, r, p_then, i in balls:
        colour = attacker_colour(i, n)
        X, Y, Z = (centre[:, None, None] + r * unit)
        ax.plot_surface(X, Y, Z, color=colour, alpha=0.2, linewidth=0, shade=False, antialiased=True,
                        zorder=1, gid=f"attacker_ball_{i + 1}")
        th = np.linspace(0.0, 2.0 * np.pi, 49)
        ax.plot(centre[0] + r * np.cos(th), centre[1] + r * np.sin(th), np.full_like(th, centre[2]),
                color=colour, lw=0.6, alpha=0.8, zorder=2)
        ax.plot(*[[a, b] for a, b in zip(p_then, centre)], color=colour, ls=(0, (1.5, 1.0)), lw=0.8, zorder=4)
        ax.plot([p_then[0]], [p_then[1]], [p_then[2]], ls="", marker="o", ms=2.2, color=COLOURS["vehicle"], zorder=4)


def _draw_balls_top(ax: Axes, balls, n: int) -> None:
    for centre, r, p_then, i in balls:
        colour = attacker_colour(i, n)
        circle = Circle((centre[0], centre[1]), r, fc=colour, ec=colour, lw=0.7, alpha=0.18, zorder=1)
        circle.set_gid(f"attacker_ball_{i + 1}")
        ax.add_patch(circle)
        ax.plot([p_then[0], centre[0]], [p_then[1], centre[1]], color=colour, ls=(0, (1.5, 1.0)), lw=0.8, zorder=4)
        ax.plot([p_then[0]], [p_then[1]], ls="", marker="o", ms=2.2, color=COLOURS["vehicle"], zorder=4)


def _balls_of(rows, balls: bool) -> list:
    """The closest-approach balls to draw (a single run's only)."""
    if not balls or len(rows) != 1:
        return []
    return _closest_approaches(rows[0][-1])


def _trajectory_3d(ax, results: Mapping[str, SimulationResult], single: bool, legend: bool,
                   balls: bool = False) -> None:
    if getattr(ax, "name", "") != "3d":
        raise QuadguardError(
            "plot_trajectory_3d needs a 3D Axes: create it with fig.add_subplot(projection='3d')"
        )
    rows = _path_lines(results, single)
    obstacles = _obstacles([r[-1] for r in rows])
    drawn_balls = _balls_of(rows, balls)
    limits, clipped = _space_view(rows, obstacles, drawn_balls)
    for ob in obstacles:
        _draw_cylinder_3d(ax, ob, limits[2])
    _draw_paths(ax, rows, single, three_d=True)
    n = _rows_attackers(rows)
    _draw_balls_3d(ax, drawn_balls, n)
    pads = [0.03 * (hi - lo) for lo, hi in limits]
    floor = limits[2][0] - pads[2]
    for _, colour, p, _, p_a, _ in rows:  # shadows on the floor make the 3D shape readable
        att = [(p_a[:, i], attacker_colour(i, p_a.shape[1]) if single else colour) for i in range(p_a.shape[1])]
        for q, c in ((p, colour), *att):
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
        ax.legend(handles=_style_legend_handles(single, rows, bool(obstacles), stopped, bool(drawn_balls)),
                  loc="upper left", bbox_to_anchor=(0.0, 1.0))


def _trajectory_top(ax: Axes, results: Mapping[str, SimulationResult], single: bool, legend: bool,
                    balls: bool = False) -> None:
    rows = _path_lines(results, single)
    obstacles = _obstacles([r[-1] for r in rows])
    drawn_balls = _balls_of(rows, balls)
    limits, clipped = _space_view(rows, obstacles, drawn_balls)
    for ob in obstacles:
        _draw_circle_top(ax, ob)
    _draw_balls_top(ax, drawn_balls, _rows_attackers(rows))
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
        ax.legend(handles=_style_legend_handles(single, rows, bool(obstacles), stopped, bool(drawn_balls)), loc="best")


def _default_balls(result: SimulationResult, balls: bool | None) -> bool:
    """The closest-approach balls are drawn by default with several attackers (a single
    attacker's figure stays the paper's)."""
    return _n_attackers(result) > 1 if balls is None else bool(balls)


@_styled
def plot_trajectory_3d(result: SimulationResult, ax=None, *, balls: bool | None = None) -> Figure | Axes:
    """Fig 5 (left): the quadrotor path ``p``, the desired path ``p_d`` (which moves
    away from the attacker, eq 7) and the attacker path ``p_a`` in 3D, with start
    and end markers and the scenario's obstacles as cylinders. The vertical axis is
    the altitude ``-z`` (the frame is z-down).

    With several attackers every attacker's path is drawn in its own colour, and
    its ball ``|x - p_a,i| <= Omega_a,i`` at its closest approach, with a dotted
    segment to where the vehicle was at that time.

    Args:
        result: a finished run.
        ax: a 3D Axes (``projection='3d'``) to draw on; a new Figure when ``None``.
        balls: draw the closest-approach balls (default: with several attackers).

    Returns:
        The new Figure, or ``ax``.
    """
    fig = None
    if ax is None:
        fig = _new_figure(SINGLE_COLUMN, 3.3)
        ax = fig.add_subplot(projection="3d")
    _trajectory_3d(ax, {"run": result}, single=True, legend=True, balls=_default_balls(result, balls))
    return fig if fig is not None else ax


@_styled
def plot_trajectory_top(result: SimulationResult, ax: Axes | None = None, *, balls: bool | None = None) -> Figure | Axes:
    """Fig 5 (right): the paths of :func:`plot_trajectory_3d` seen from above (x-y
    plane), with the obstacles as circles (and, with several attackers, each
    attacker's ``Omega_a,i`` ball at its closest approach as a circle).

    Args:
        result: a finished run.
        ax: Axes to draw on; a new Figure when ``None``.
        balls: draw the closest-approach balls (default: with several attackers).

    Returns:
        The new Figure, or ``ax``.
    """
    ax, fig = _axes_or_new(ax, height=3.0)
    _trajectory_top(ax, {"run": result}, single=True, legend=True, balls=_default_balls(result, balls))
    return fig if fig is not None else ax


def _trajectory_pair(results: Mapping[str, SimulationResult], single: bool, balls: bool = False) -> Figure:
    fig = _new_figure(DOUBLE_COLUMN, 3.3)
    gs = fig.add_gridspec(1, 2, width_ratios=[1.5, 1.0])
    ax3 = fig.add_subplot(gs[0, 0], projection="3d")
    ax2 = fig.add_subplot(gs[0, 1])
    _trajectory_3d(ax3, results, single, legend=False, balls=balls)
    _trajectory_top(ax2, results, single, legend=False, balls=balls)
    stopped = any(r.status != "completed" for r in results.values())
    rows = _path_lines(results, single)
    handles = _style_legend_handles(single, rows, bool(_obstacles(list(results.values()))), stopped,
                                    bool(_balls_of(rows, balls)))
    # a run's several attackers, each with a label, make one row too wide: two rows then
    ncol = -(-len(handles) // 2) if single and _rows_attackers(rows) > 1 else min(len(handles), 8)
    fig.legend(handles=handles, loc="outside lower center", ncol=ncol)
    return fig


@_styled
def plot_trajectory(result: SimulationResult, *, balls: bool | None = None) -> Figure:
    """Fig 5: :func:`plot_trajectory_3d` and :func:`plot_trajectory_top` side by
    side (double column), with one legend; ``balls`` as there (default: the
    closest-approach balls with several attackers)."""
    return _trajectory_pair({"run": result}, single=True, balls=_default_balls(result, balls))


@_styled
def plot_trajectory_overlay(results: Mapping[str, SimulationResult]) -> Figure:
    """Fig 5 for a comparison: every controller's path in its own colour (solid),
    its desired path (dashed) and the attacker path of that run (dotted; the
    attacker reacts to the vehicle, so it differs between runs; with several
    attackers, every attacker's path, dotted in the run's colour), in 3D and top-down.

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
