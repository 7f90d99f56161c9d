"""``quadguard compare``: the comparison files, the table, the figures, the CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest

import quadguard  # noqa: F401  (x64)
from quadguard import cli, scenarios
from quadguard.study import compare
from quadguard.study.compare import ControllerSpec, parse_controllers
from quadguard.errors import QuadguardError
from quadguard.scenario.spec import SolverSettings

DURATION = 1.0


def test_parse_controllers():
    specs = parse_controllers(["composite_barrier:printed", "cbf_qp,potential_field"])
    assert specs == [
        ControllerSpec("composite_barrier", "printed"),
        ControllerSpec("cbf_qp"),
        ControllerSpec("potential_field"),
    ]
    assert specs[0].label == "composite_barrier:printed" and specs[0].folder == "composite_barrier-printed"
    assert [s.label for s in parse_controllers(list(compare.DEFAULT_CONTROLLERS))] == list(
        compare.DEFAULT_CONTROLLERS
    )
    with pytest.raises(QuadguardError, match="unknown controller 'pid'"):
        parse_controllers(["pid"])
    with pytest.raises(QuadguardError, match="unknown variant 'printed' of controller 'cbf_qp'"):
        parse_controllers(["cbf_qp:printed"])
    with pytest.raises(QuadguardError, match="listed twice"):
        parse_controllers(["cbf_qp", "cbf_qp"])
    # cbf_qp's variants: its robust rows (default) and the nominal ones
    assert parse_controllers(["cbf_qp:nominal"]) == [ControllerSpec("cbf_qp", "nominal")]
    with pytest.raises(QuadguardError, match="unknown variant 'nominal' of controller 'potential_field'; choose one of: default"):
        parse_controllers(["potential_field:nominal"])


def test_make_controller_builds_each_variant_and_refuses_a_foreign_one():
    from quadguard.control import CBFQP, make_controller

    assert make_controller("cbf_qp", "nominal") == CBFQP(disturbance_bound=0.0)
    assert make_controller("cbf_qp") == CBFQP() and CBFQP().disturbance_bound == 0.1
    ctrl = make_controller("cbf_qp", "nominal", observer_bandwidth=3.0)
    assert ctrl.disturbance_bound == 0.0 and ctrl.observer_bandwidth == 3.0
    with pytest.raises(QuadguardError, match="controller 'potential_field' has no variant 'printed'; choose one of: default"):
        make_controller("potential_field", "printed")
    with pytest.raises(QuadguardError, match="controller 'cbf_qp' has no variant 'printed'; choose one of: default, nominal"):
        make_controller("cbf_qp", "printed")


@pytest.fixture(scope="module")
def comparison(tmp_path_factory):
    out = tmp_path_factory.mktemp("compare")
    sc = scenarios.paper(duration=DURATION)
    specs = parse_controllers(list(compare.DEFAULT_CONTROLLERS))
    # each run's own figures are plots.plot_run's (tested there); here the comparison's
    results, comp = compare.run_comparison(sc, specs, out, figures=True, run_figures=False)
    return out, results, comp


@pytest.mark.study
def test_comparison_json_has_every_key_per_controller(comparison):
    out, results, comp = comparison
    on_disk = json.loads((out / "comparison.json").read_text())
    assert on_disk["controllers"] == list(compare.DEFAULT_CONTROLLERS)
    run_keys = set(json.loads((out / "composite_barrier" / "summary.json").read_text()))
    for label in compare.DEFAULT_CONTROLLERS:
        entry = on_disk["results"][label]
        for key in (
            "status", "min_safety_margin", "violation_intervals", "peak_thrust", "path_progress",
            "effort_u", "effort_tau", "time_in_violation_s", "deepest_violation",
        ):
            assert key in entry, (label, key)
        assert set(entry["time_in_violation_s"]) == {"safety", "upper", "lower", "bound", "any"}
        # every key of the per-run summary.json is in the comparison entry
        assert run_keys - {"figures"} <= set(entry)
        assert entry["controller"] == label
        assert (out / label / "trajectory.csv").is_file()
    assert "qp" in on_disk["results"]["cbf_qp"] and "qp" not in on_disk["results"]["potential_field"]
    qp = on_disk["results"]["cbf_qp"]["qp"]
    assert qp["samples"] == len(results["cbf_qp"].t)
    assert qp["infeasible_samples"] == int(np.sum(results["cbf_qp"].signals["ctrl_qp_infeasible"]))


@pytest.mark.study
def test_effort_and_progress_agree_with_the_trajectory_files(comparison):
    out, _, comp = comparison
    for label in compare.DEFAULT_CONTROLLERS:
        data = np.genfromtxt(out / label / "trajectory.csv", delimiter=",", names=True)
        u_sq = data["u_x"] ** 2 + data["u_y"] ** 2 + data["u_z"] ** 2
        tau_sq = data["tau_phi"] ** 2 + data["tau_theta"] ** 2 + data["tau_psi"] ** 2
        entry = comp["results"][label]
        assert entry["effort_u"] == pytest.approx(np.trapezoid(u_sq, data["t"]), rel=1e-6)
        assert entry["effort_tau"] == pytest.approx(np.trapezoid(tau_sq, data["t"]), rel=1e-6)
        assert entry["path_progress"] == pytest.approx(data["s"][-1], rel=1e-8)
        assert entry["peak_thrust"] == pytest.approx(data["F"].max(), rel=1e-8)


@pytest.mark.study
def test_markdown_table_and_figures(comparison):
    out, _, comp = comparison
    md = (out / "comparison.md").read_text()
    header = next(line for line in md.splitlines() if line.startswith("| metric"))
    assert header.count("|") == len(compare.DEFAULT_CONTROLLERS) + 2
    for row in ("min safety margin", "effort int \\|u\\|^2", "peak thrust", "path progress s(T)", "QP infeasible"):
        assert row in md
    for name in compare.COMPARISON_FIGURES:
        png = out / name
        assert png.is_file() and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert comp["figures"] == list(compare.COMPARISON_FIGURES)


def test_time_in_violation_sums_the_intervals():
    """A synthetic margin history: the table's numbers are the interval sums."""
    t = np.arange(0.0, 1.0001, 0.01)
    margin = np.where((t > 0.195) & (t < 0.405), -0.3, 0.5)
    margin[30] = -0.7
    from quadguard.metrics import violation_intervals

    (iv,) = violation_intervals(t, margin)
    assert iv["duration_s"] == pytest.approx(0.21) and iv["depth"] == pytest.approx(-0.7)
    md = compare._violation_cell({"violation_intervals": {"safety": [iv]}}, "safety")
    assert md == "0.21 s in 1 interval, deepest -0.7 m"


def test_outputs_are_written_when_a_run_ends_early(tmp_path):
    sc = scenarios.paper(duration=DURATION, solver=SolverSettings(max_steps=40))
    results, comp = compare.run_comparison(sc, parse_controllers(["potential_field"]), tmp_path, figures=True)
    assert (tmp_path / "potential_field" / "fig4_safety.png").is_file()
    assert comp["results"]["potential_field"]["status"] == "max_steps_reached"
    assert (tmp_path / "comparison.json").is_file() and (tmp_path / "comparison.md").is_file()
    assert "ended early" in (tmp_path / "comparison.md").read_text()
    for name in compare.COMPARISON_FIGURES:
        assert (tmp_path / name).is_file()


def test_cli_compare(tmp_path, capsys):
    rc = cli.main(
        ["compare", "--controllers", "potential_field", "--duration", str(DURATION), "--out", str(tmp_path),
         "--no-figures"]
    )
    assert rc == 0
    comp = json.loads((tmp_path / "comparison.json").read_text())
    assert comp["controllers"] == ["potential_field"]
    assert (tmp_path / "potential_field" / "summary.json").is_file()
    assert "| metric |" in capsys.readouterr().out
    assert cli.main(["compare", "--controllers", "nope", "--out", str(tmp_path)]) == 2
    # every simulating command takes --rate-hz, and refuses a bad one on one line
    assert cli.main(["compare", "--rate-hz", "30", "--out", str(tmp_path)]) == 2
    assert "whole multiple" in capsys.readouterr().err
