"""Figures and files of a run with several attackers (issue 11): every figure is written,
each attacker gets its own curves, path and closest-approach ball, trajectory.csv has
numbered attacker columns and reads back with the attacker axis, and the reports list
each attacker. One short run of examples/multi/pincer.toml (two attackers) serves all."""

from __future__ import annotations

import dataclasses
import io as stdio
from pathlib import Path

import matplotlib.image as mpimg
import numpy as np
import pytest

import quadguard  # noqa: F401  (x64)
from quadguard import io, metrics
from quadguard.control import make_controller
from quadguard.plots import figures as plots
from quadguard.scenario.file import load
from quadguard.simulate import simulate

PINCER = Path(__file__).resolve().parents[1] / "examples" / "multi" / "pincer.toml"


@pytest.fixture(scope="module")
def pincer():
    scenario = dataclasses.replace(load(PINCER), duration=2.0)
    assert scenario.n_attackers == 2
    return simulate(scenario, make_controller("composite_barrier"))


def _attacker_paths(ax) -> list:
    return [ln for ln in ax.get_lines() if (ln.get_gid() or "").startswith("attacker_path_")]


def _balls(ax) -> list:
    return [a for a in (*ax.collections, *ax.patches) if (a.get_gid() or "").startswith("attacker_ball_")]


def test_every_figure_and_the_csv_are_written(pincer, tmp_path):
    assert pincer.signals["p_a"].shape == (pincer.t.size, 2, 3)
    paths = plots.plot_run(pincer, tmp_path)
    assert [p.name for p in paths] == list(plots.FIGURE_NAMES)
    for p in paths:
        img = mpimg.imread(p)
        assert img[..., :3].std() > 0.05, f"{p.name} looks blank"
    io.write_trajectory_csv(tmp_path / "trajectory.csv", pincer)
    data = np.genfromtxt(tmp_path / "trajectory.csv", delimiter=",", names=True)
    names = list(data.dtype.names)
    block = [f"{c}{i}" for i in (1, 2) for c in ("x_a", "y_a", "z_a", "d_a", "Omega_a")]
    # the attackers' block sits where x_a, y_a, z_a were; no unnumbered attacker column
    assert names[names.index("z_d") + 1 : names.index("s")] == block
    assert not {"x_a", "y_a", "z_a", "d_a", "Omega_a"} & set(names)
    assert names == io.trajectory_table(pincer)[0]
    S = pincer.signals
    for i in (0, 1):
        k = i + 1
        for j, c in enumerate("xyz"):
            np.testing.assert_allclose(data[f"{c}_a{k}"], S["p_a"][:, i, j], rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(data[f"d_a{k}"], S["d_a"][:, i], rtol=1e-9)
        np.testing.assert_allclose(data[f"Omega_a{k}"], S["Omega_a"][:, i], rtol=1e-9)

    # read back with the attacker axis of a SimulationResult
    io.write_json(tmp_path / "summary.json", {"scenario": "pincer"})
    name, t, back = io.read_trajectory_csv(tmp_path)
    assert name == "pincer" and t.size == pincer.t.size
    assert back["p_a"].shape == (t.size, 2, 3) and back["d_a"].shape == back["Omega_a"].shape == (t.size, 2)
    np.testing.assert_allclose(back["p_a"], S["p_a"], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(back["p"], S["p"], rtol=1e-9, atol=1e-12)


def test_the_3d_figure_draws_each_attacker_and_its_ball(pincer):
    fig = plots.plot_trajectory(pincer)
    ax3, ax2 = fig.axes
    assert ax3.name == "3d"
    for ax in (ax3, ax2):
        paths = _attacker_paths(ax)
        assert sorted(ln.get_gid() for ln in paths) == ["attacker_path_1", "attacker_path_2"]
        # each in its own colour, none in the vehicle's
        colours = {ln.get_color() for ln in paths}
        assert len(colours) == 2 and plots.COLOURS["vehicle"] not in colours
        assert sorted(b.get_gid() for b in _balls(ax)) == ["attacker_ball_1", "attacker_ball_2"]
    # the full trajectory of each attacker, in the figures' frame (altitude = -z)
    for ln in _attacker_paths(ax3):
        i = int(ln.get_gid().rsplit("_", 1)[1]) - 1
        x, y, alt = ln.get_data_3d()
        np.testing.assert_allclose(x, pincer.signals["p_a"][:, i, 0])
        np.testing.assert_allclose(alt, -pincer.signals["p_a"][:, i, 2])
    # the top-down ball is Omega_a,i at that attacker's closest approach
    for ball in _balls(ax2):
        i = int(ball.get_gid().rsplit("_", 1)[1]) - 1
        k = int(np.argmin(pincer.signals["d_a"][:, i]))
        assert ball.get_radius() == pytest.approx(float(pincer.signals["Omega_a"][k, i]))
        assert ball.center == pytest.approx(tuple(pincer.signals["p_a"][k, i, :2]))
    labels = [t.get_text() for t in fig.legends[0].get_texts()]
    assert any(s.startswith("attacker 1") for s in labels) and any(s.startswith("attacker 2") for s in labels)
    assert any("ball at closest approach" in s for s in labels)
    # asked off, the balls go; the paths stay
    ax = plots.plot_trajectory_3d(pincer, balls=False).axes[0]
    assert not _balls(ax) and len(_attacker_paths(ax)) == 2
    # the overlay of two runs: every attacker of each run
    overlay = plots.plot_trajectory_overlay({"a": pincer, "b": pincer})
    assert len(_attacker_paths(overlay.axes[0])) == 4 and not _balls(overlay.axes[0])


def test_one_attacker_figure_is_the_papers(pincer):
    """A run with one attacker: one attacker path, no ball, the paper's labels."""
    one = _first_attacker(pincer)
    fig = plots.plot_trajectory(one)
    for ax in fig.axes:
        assert [ln.get_gid() for ln in _attacker_paths(ax)] == ["attacker_path_1"]
        assert not _balls(ax)
    labels = [t.get_text() for t in fig.legends[0].get_texts()]
    assert r"attacker $p_\mathrm{a}$" in labels
    ax = plots.plot_safety(one).axes[0]
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert labels[:2] == [r"$d_\mathrm{a}$", r"$\Omega_\mathrm{a}(s)$"]
    assert plots.plot_trajectory(one, balls=True).axes[1].patches


def _first_attacker(res):
    """``res`` posing as a run against its first attacker alone."""
    S = dict(res.signals)
    for k in ("p_a", "d_a", "Omega_a", "margin_safety_i"):
        S[k] = np.asarray(S[k])[:, :1]
    S["margin_safety"] = S["margin_safety_i"][:, 0]
    return dataclasses.replace(res, signals=S)


def test_safety_figure_has_each_attacker_and_the_nearest_threat(pincer):
    fig = plots.plot_safety(pincer)
    ax = fig.axes[0]
    labels = [t.get_text() for t in fig.legends[0].get_texts()]
    assert [s for s in labels if "(attacker" in s] == [r"$d_{\mathrm{a},1}$ (attacker 1)", r"$d_{\mathrm{a},2}$ (attacker 2)"]
    assert any(s.startswith("nearest threat") for s in labels)
    lines = {ln.get_label(): ln for ln in ax.get_lines()}
    np.testing.assert_allclose(lines[r"$d_{\mathrm{a},2}$ (attacker 2)"].get_ydata(), pincer.signals["d_a"][:, 1])
    nearest = next(ln for lab, ln in lines.items() if lab.startswith("nearest threat"))
    np.testing.assert_allclose(nearest.get_ydata(), np.min(pincer.signals["margin_safety_i"], axis=1))
    # pincer's attackers share Omega_a(s): one dashed bound
    assert sum(ln.get_linestyle() == "--" for ln in ax.get_lines()) == 1


def test_comparison_figures_and_table(pincer, tmp_path):
    from quadguard.plots.compare import plot_margin_comparison, write_comparison_figures
    from quadguard.study import compare

    early = dataclasses.replace(
        pincer, t=pincer.t[:80], signals={k: np.asarray(v)[:80] for k, v in pincer.signals.items()},
        status="max_steps_reached",
    )
    runs = {"M1": pincer, "M1 (stopped)": early}
    fig = plots.plot_safety_comparison(runs)
    axes = fig.axes
    assert len(axes) == 3  # attacker 1, attacker 2, the nearest threat's margin
    assert "attacker 1" in axes[0].get_ylabel() and "attacker 2" in axes[1].get_ylabel()
    assert "nearest threat" in axes[2].get_ylabel()
    for k in (0, 1):  # d_a,k and Omega_a,k of each run
        drawn = [ln for ln in axes[k].get_lines() if len(ln.get_xdata()) > 1 and ln.get_linestyle() != "-."]
        assert len(drawn) == 4
        np.testing.assert_allclose(drawn[0].get_ydata(), pincer.signals["d_a"][:, k])
    margins = [ln for ln in axes[2].get_lines() if len(ln.get_xdata()) > 2]
    np.testing.assert_allclose(margins[0].get_ydata(), pincer.signals["margin_safety"])
    assert sum(len(a.texts) for a in axes) == 1 and axes[0].texts[0].get_text().startswith("M1 (stopped) stopped")
    assert "min_i" in plot_margin_comparison(runs).axes[0].get_ylabel()
    assert [p.name for p in write_comparison_figures(runs, tmp_path)] == list(compare.COMPARISON_FIGURES)

    entry = compare.comparison_entry(pincer)
    assert len(entry["attackers"]) == 2
    md = compare.comparison_markdown(
        {"scenario": "pincer", "requested_duration_s": 2.0, "controllers": ["M1"], "results": {"M1": entry}}
    )
    assert "nearest threat" in md
    for k in (1, 2):
        row = next(line for line in md.splitlines() if line.startswith(f"| attacker {k}: min d_a,{k} - Omega_a,{k}"))
        assert f"{entry['attackers'][k - 1]['min_safety_margin']:.4g}" in row
        assert f"| attacker {k}: closest approach d_a,{k} (m) at t (s)" in md


def test_printed_report_lists_each_attacker(pincer):
    from rich.console import Console

    from quadguard.study.run import print_summary_table

    summ = metrics.summary(pincer)
    buf = stdio.StringIO()
    print_summary_table(summ, console=Console(file=buf, width=200))
    text = buf.getvalue()
    assert "nearest threat" in text
    for k in (1, 2):
        assert f"attacker {k}: min d_a,{k} - Omega_a,{k} (m)" in text
        assert f"attacker {k}: closest approach d_a,{k} (m) at t (s)" in text
    # one attacker: the report as before, no attacker lines
    buf = stdio.StringIO()
    one = dict(summ, attackers=summ["attackers"][:1])
    print_summary_table(one, console=Console(file=buf, width=200))
    assert "attacker 1:" not in buf.getvalue() and "min safety margin d_a - Omega_a (m)" in buf.getvalue()


def test_animation_html_and_sweep_figure(pincer, tmp_path):
    from PIL import Image

    from quadguard.plots.animation import animate, animate_run_dir
    from quadguard.plots.sweep import plot_worst_runs

    out = animate(pincer, tmp_path / "flight.gif", fps=2)
    with Image.open(out) as im:
        assert im.n_frames == int(np.ceil(2.0 * 2)) + 1
    io.write_trajectory_csv(tmp_path / "trajectory.csv", pincer)
    assert animate_run_dir(tmp_path, tmp_path / "again.gif", fps=1).exists()  # from the CSV
    assert plot_worst_runs([(0, pincer), (1, pincer)], tmp_path / "worst.png").is_file()
    pytest.importorskip("plotly")
    from quadguard.plots.html import write_html

    text = write_html("pincer", pincer.t, pincer.signals, tmp_path / "flight.html", frames=5).read_text()
    assert "attacker 1 path" in text and "attacker 2 path" in text and "Omega_a ball, attacker 2" in text
