"""Figures (quadguard.plots.figures): every PNG of a run is written and valid, early stops
and violations are marked, exploding signals get a clipped view, and no global
matplotlib state changes."""

from __future__ import annotations

import dataclasses
import struct
import sys

import matplotlib
import matplotlib.colors as mcolors
import matplotlib.image as mpimg
import numpy as np
import pytest
from matplotlib.figure import Figure

from quadguard import QuadguardError

from quadguard.plots import figures as plots
from quadguard.simulate import Violation


@pytest.fixture(scope="module")
def result(paper_short_run):
    return paper_short_run


def _truncate(result, n: int, status: str = "constraint_violated", constraint: str | None = "upper"):
    """The first n samples of a run, posing as a run that stopped there."""
    t = result.t[:n]
    signals = {k: np.asarray(v)[:n] for k, v in result.signals.items()}
    violation = None
    if constraint is not None:
        violation = Violation(constraint, float(t[-1]), "performance constraint d_e < Omega_H(s, d_a) (eq 10)")
    return dataclasses.replace(result, t=t, signals=signals, status=status, violation=violation)


def _with_signal(result, name: str, values):
    signals = dict(result.signals)
    signals[name] = np.asarray(values)
    return dataclasses.replace(result, signals=signals)


def _png_size(path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n", f"{path.name} is not a PNG"
    assert data[12:16] == b"IHDR"
    return struct.unpack(">II", data[16:24])


def _check_pngs(paths, out_dir):
    assert [p.name for p in paths] == list(plots.FIGURE_NAMES)
    for p in paths:
        assert p.exists() and p.parent == out_dir
        assert p.stat().st_size > 15_000, f"{p.name} is suspiciously small"
        w, h = _png_size(p)
        wide = p.name == "fig5_trajectory.png"
        # single column 3.5 in or double column 7.16 in at 200 dpi
        assert (w == round(plots.DOUBLE_COLUMN * plots.DPI)) if wide else (w == round(plots.SINGLE_COLUMN * plots.DPI))
        assert 300 <= h <= 1000
        img = mpimg.imread(p)
        assert img.shape[:2] == (h, w)
        assert img[..., :3].std() > 0.05, f"{p.name} looks blank"


def _spans(ax):
    return [patch for patch in ax.patches if patch.get_gid() == "violation"]


def test_plot_run_writes_every_figure(result, tmp_path):
    assert result.status == "completed" and result.t.size > 50
    rc_before = dict(matplotlib.rcParams)
    paths = plots.plot_run(result, tmp_path)
    _check_pngs(paths, tmp_path)
    # no leftover temporary files, no global state changed, no pyplot figures kept
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(plots.FIGURE_NAMES)
    assert dict(matplotlib.rcParams) == rc_before
    if "matplotlib.pyplot" in sys.modules:
        assert sys.modules["matplotlib.pyplot"].get_fignums() == []


def test_figures_use_the_papers_notation(result):
    fig = plots.plot_tracking(result)
    ax = fig.axes[0]
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert r"$d_\mathrm{e}$" in labels and r"$\Omega_\mathrm{H}(s, d_\mathrm{a})$" in labels
    assert any("2\\varepsilon" in s for s in labels)
    assert ax.get_yscale() == "log"  # eps = 0.05 and Omega_H ~ 7 m on one axis
    assert "(m)" in ax.get_ylabel() and "(s)" in ax.get_xlabel()
    fig3d = plots.plot_trajectory_3d(result)
    assert "altitude $-z$" in fig3d.axes[0].get_zlabel()
    thrust = plots.plot_thrust(result).axes[0]
    mg = float(result.scenario.plant.m * result.scenario.plant.g)
    dashed = [ln for ln in thrust.get_lines() if ln.get_linestyle() == "--"]
    assert any(np.allclose(ln.get_ydata(), mg) for ln in dashed)


def test_early_stop_is_marked(result, tmp_path):
    short = _truncate(result, 3)  # stopped after three samples
    t_end = float(short.t[-1])
    assert plots.stop_reason(short) == "stopped: upper bound violated"
    paths = plots.plot_run(short, tmp_path)
    _check_pngs(paths, tmp_path)

    for make in (plots.plot_safety, plots.plot_tracking, plots.plot_thrust, plots.plot_path_speed):
        ax = make(short).axes[0]
        stops = [ln for ln in ax.get_lines() if ln.get_linestyle() == "-." and np.allclose(ln.get_xdata(), t_end)]
        assert len(stops) == 1, make.__name__
        texts = [t.get_text() for t in ax.texts]
        assert any(s.startswith("stopped: upper bound violated") for s in texts), texts
        assert ax.get_xlim()[1] > t_end  # the line is not hidden under the right spine
    # stacked panels: a line in each, the reason once
    fig = plots.plot_attitude(short)
    assert len(fig.axes) == 3
    assert sum(len(ax.texts) for ax in fig.axes) == 1
    for ax in fig.axes:
        assert any(ln.get_linestyle() == "-." for ln in ax.get_lines())

    # a solver stop without a violated constraint is labelled by its status
    stalled = _truncate(result, 2, status="step_size_collapsed", constraint=None)
    margins = {k: float(stalled.signals[f"margin_{k}"][-1]) for k in ("safety", "upper", "lower", "bound")}
    closest = {"safety": "safety", "upper": "upper bound", "lower": "lower bound"}.get(min(margins, key=margins.get))
    assert plots.stop_reason(stalled).startswith("stopped: step size collapsed near ")
    if closest is not None:
        assert plots.stop_reason(stalled) == f"stopped: step size collapsed near {closest}"
    plots.plot_run(stalled, tmp_path / "stalled")
    assert plots.stop_reason(result) == ""
    assert not plots.plot_safety(result).axes[0].texts


def test_violation_interval_gives_a_red_span(result):
    t = result.t
    margin = np.asarray(result.signals["margin_safety"]).copy()
    bad = (t >= 0.30) & (t <= 0.42)
    margin[bad] = -0.2
    violating = _with_signal(result, "margin_safety", margin)
    red = mcolors.to_rgba(plots.COLOURS["violation"])

    ax = plots.plot_safety(violating).axes[0]
    spans = _spans(ax)
    assert len(spans) == 1
    x0, x1 = spans[0].get_x(), spans[0].get_x() + spans[0].get_width()
    assert x0 <= t[bad][0] and x1 >= t[bad][-1]
    assert x1 - x0 < 0.2
    assert np.allclose(spans[0].get_facecolor()[:3], red[:3]) and spans[0].get_alpha() < 0.5
    assert "violated: safety" in spans[0].get_label()
    # every time-series figure marks it; the clean run has no span at all
    for fig in (plots.plot_tracking(violating), plots.plot_torques(violating), plots.plot_attitude(violating)):
        assert all(len(_spans(ax)) == 1 for ax in fig.axes)
    assert not _spans(plots.plot_safety(result).axes[0])
    # a one-sample violation at the very end still gets a visible span inside the run
    last = np.asarray(result.signals["margin_upper"]).copy()
    last[-1] = -1e-3
    ax = plots.plot_tracking(_with_signal(result, "margin_upper", last)).axes[0]
    (span,) = _spans(ax)
    assert span.get_width() > 0 and span.get_x() + span.get_width() <= t[-1] + 1e-12


def test_exploding_signal_gets_a_clipped_view(result):
    F = np.asarray(result.signals["F"]).copy()
    F[-1] = 6.7e12  # the printed law's last step
    ax = plots.plot_thrust(_with_signal(result, "F", F)).axes[0]
    lo, hi = ax.get_ylim()
    assert hi < 1e3 and lo < float(result.scenario.plant.m * result.scenario.plant.g) < hi
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert any("off scale" in s and "10^{12}" in s for s in labels), labels
    # a moderate spike is left alone
    ax = plots.plot_thrust(result).axes[0]
    assert ax.get_ylim()[1] >= float(np.max(result.signals["F"]))


def test_comparison_figures(result):
    early = _truncate(result, 40)
    runs = {"M1": result, "M1 (stopped)": early}
    fig = plots.plot_safety_comparison(runs)
    assert isinstance(fig, Figure)
    ax = fig.axes[0]
    # d_a and Omega_a(s) for each run, in the run's colour
    assert len([ln for ln in ax.get_lines() if len(ln.get_xdata()) > 1 and ln.get_linestyle() != "-."]) == 4
    labels = [t.get_text() for t in fig.legends[0].get_texts()]
    assert labels[:2] == ["M1", "M1 (stopped)"]
    assert [t.get_text() for t in ax.texts] == [f"M1 (stopped) stopped: upper bound violated at {early.t[-1]:.2f} s"]

    overlay = plots.plot_trajectory_overlay(runs)
    ax3, ax2 = overlay.axes
    assert ax3.name == "3d"
    # obstacles drawn once (both runs share the scenario's two cylinders)
    assert len([p for p in ax2.patches if p.__class__.__name__ == "Circle"]) == 2
    colours = {mcolors.to_hex(ln.get_color()) for ln in ax2.get_lines() if len(ln.get_xdata()) > 1}
    assert {plots.RUN_COLOURS[0].lower(), plots.RUN_COLOURS[1].lower()} <= colours

    with pytest.raises(QuadguardError, match="non-empty dict"):
        plots.plot_safety_comparison({})


def test_one_attacker_is_drawn_as_in_the_paper(result):
    """The signals carry an attacker axis ((T, 1, 3), (T, 1)); a single attacker still
    gets one path in the attacker colour, no closest-approach ball, the paper's labels."""
    assert np.shape(result.signals["p_a"]) == (result.t.size, 1, 3)
    fig = plots.plot_trajectory(result)
    for ax in fig.axes:
        paths = [ln for ln in ax.get_lines() if (ln.get_gid() or "").startswith("attacker_path_")]
        assert len(paths) == 1 and paths[0].get_color() == plots.COLOURS["attacker"]
        assert not [a for a in (*ax.collections, *ax.patches) if (a.get_gid() or "").startswith("attacker_ball")]
        np.testing.assert_allclose(paths[0].get_xydata()[:, 1] if ax.name != "3d" else paths[0].get_data_3d()[1],
                                   np.asarray(result.signals["p_a"])[:, 0, 1])
    labels = [t.get_text() for t in fig.legends[0].get_texts()]
    assert r"attacker $p_\mathrm{a}$" in labels and not any("ball" in s for s in labels)
    ax = plots.plot_safety(result).axes[0]
    assert [t.get_text() for t in ax.get_legend().get_texts()] == [r"$d_\mathrm{a}$", r"$\Omega_\mathrm{a}(s)$"]
    np.testing.assert_allclose(ax.get_lines()[0].get_ydata(), np.asarray(result.signals["d_a"])[:, 0])


def test_drawing_on_given_axes(result):
    fig = Figure(figsize=(7, 2.5))
    ax_a, ax_b = fig.subplots(1, 2)
    assert plots.plot_safety(result, ax=ax_a) is ax_a
    assert plots.plot_path_speed(result, ax=ax_b) is ax_b
    with pytest.raises(QuadguardError, match="projection='3d'"):
        plots.plot_trajectory_3d(result, ax=ax_a)
    ax3 = Figure().add_subplot(projection="3d")
    assert plots.plot_trajectory_3d(result, ax=ax3) is ax3


def test_bad_input_is_a_clear_error(result):
    broken = dataclasses.replace(result, signals={k: v for k, v in result.signals.items() if k != "d_a"})
    with pytest.raises(QuadguardError, match="no signal 'd_a'"):
        plots.plot_safety(broken)
    mismatched = _with_signal(result, "F", np.asarray(result.signals["F"])[:-1])
    with pytest.raises(QuadguardError, match="saved times"):
        plots.plot_thrust(mismatched)
