"""Every scenario file in examples/ is valid, feasible at t = 0, and runs with the
default composite-barrier controller through ``quadguard run --scenario FILE``.

The test horizon is short (a few seconds, to keep the suite fast); the full-horizon
runs and their numbers are in the README ("Scenario files") and
docs/scenario-files.md.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import quadguard  # noqa: F401
from quadguard import cli
from quadguard.control import CompositeBarrier
from quadguard.scenario.spec import feasibility
from quadguard.scenario.file import dump_scenario, load_scenario

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
FILES = sorted(EXAMPLES.glob("*.toml"))
HORIZON = 3.0  # s


def test_examples_present():
    names = {p.stem for p in FILES}
    assert {"paper", "helix", "corridor"} <= names


@pytest.mark.parametrize("path", FILES, ids=[p.stem for p in FILES])
def test_example_is_valid_and_feasible(path, capsys):
    assert cli.main(["scenario", "check", str(path)]) == 0
    out = capsys.readouterr().out
    assert "VIOLATED" not in out and "FAILS" not in out
    sc = load_scenario(path)
    feas = feasibility(sc)
    assert not feas.problems and not feas.warnings
    # the barrier domain holds at t = 0 with room to spare
    assert feas.Omega_H > 2 * feas.eps and feas.d_a > feas.Omega_a
    # what `scenario show` writes for it reads back to the same text
    text = dump_scenario(sc)
    assert "[mission]" in text and f'name = "{path.stem}"' in text


@pytest.fixture(scope="module")
def cli_runs(tmp_path_factory):
    """``quadguard run --scenario FILE`` once per example (on demand), by file stem."""
    out_root = tmp_path_factory.mktemp("runs")
    done: dict[str, tuple[int, Path]] = {}

    def run(path: Path) -> tuple[int, Path]:
        if path.stem not in done:
            out = out_root / path.stem
            rc = cli.main(
                ["run", "--scenario", str(path), "--duration", str(HORIZON), "--out", str(out), "--no-figures"]
            )
            done[path.stem] = (rc, out)
        return done[path.stem]

    return run


# the paper file runs in the default suite; the other examples are studies
RUN_FILES = [p if p.stem == "paper" else pytest.param(p, marks=pytest.mark.study) for p in FILES]


@pytest.mark.slow
@pytest.mark.parametrize("path", RUN_FILES, ids=[p.stem for p in FILES])
def test_example_runs(path, cli_runs, capsys):
    rc, out = cli_runs(path)
    capsys.readouterr()
    summary = json.loads((out / "summary.json").read_text())
    assert rc == 0, summary["message"]
    assert summary["status"] == "completed"
    assert summary["duration_s"] == pytest.approx(HORIZON)
    assert summary["finite"] is True
    for key in ("min_safety_margin", "min_upper_margin", "min_lower_margin"):
        assert summary[key] is not None and summary[key] > 0, key
    traj = np.genfromtxt(out / "trajectory.csv", delimiter=",", names=True)
    assert traj.shape[0] == int(round(HORIZON / 0.01)) + 1
    assert all(np.all(np.isfinite(traj[name])) for name in traj.dtype.names)


@pytest.mark.slow
@pytest.mark.study  # moved out of the default suite to keep it under 15 min (README, make test-studies)
def test_paper_file_run_equals_builtin_run(cli_runs, capsys):
    """The closed loop from examples/paper.toml is the built-in paper run (to the
    10 significant digits of trajectory.csv) over the test horizon."""
    from quadguard import io, scenarios
    from quadguard.simulate import simulate

    rc, out = cli_runs(EXAMPLES / "paper.toml")
    capsys.readouterr()
    assert rc == 0
    from_file = np.genfromtxt(out / "trajectory.csv", delimiter=",", names=True)
    builtin = simulate(scenarios.paper(duration=HORIZON), CompositeBarrier())
    names, rows = io.trajectory_table(builtin)
    assert list(from_file.dtype.names) == names
    for k, name in enumerate(names):
        np.testing.assert_allclose(from_file[name], rows[:, k], rtol=1e-9, atol=1e-9, err_msg=name)


ZOO = sorted((EXAMPLES / "zoo").glob("*.toml"))


def test_the_zoo_has_eight_scenarios_of_several_vehicles():
    assert len(ZOO) >= 8
    masses = {float(load_scenario(p).plant.m) for p in ZOO}
    assert min(masses) >= 1.5 and max(masses) <= 6.0 and len(masses) >= 5
    assert all(float(load_scenario(p).mission.eps) == 0.05 for p in ZOO)
    # every zoo vehicle has actuator limits, F_max = 2 m g
    for p in ZOO:
        plant = load_scenario(p).plant
        assert float(plant.F_max) == pytest.approx(2 * float(plant.m) * float(plant.g), rel=1e-3)
        assert np.all(np.isfinite(np.asarray(plant.tau_max)))


@pytest.mark.parametrize("path", ZOO, ids=[p.stem for p in ZOO])
def test_zoo_scenario_is_valid_and_feasible(path, capsys):
    assert cli.main(["scenario", "check", str(path)]) == 0
    capsys.readouterr()
    feas = feasibility(load_scenario(path))
    assert not feas.problems and not feas.warnings


@pytest.mark.slow
@pytest.mark.study
def test_lead_figure8_ends_at_a_spurious_minimum_of_the_composite_barrier():
    """docs/zoo.md: the interceptor parks 2 m ahead of the vehicle, beyond p_d, and the
    composite Step 1 of quadguard 0.2's default (D1-D5) stops where the tube's pull and
    the attacker's push cancel; the diagnosis of summary.json names it a local minimum
    of V_p with V_p > 0 (p_d between the vehicle and the attacker), where no velocity
    gives Step 1's decrease."""
    import quadguard as qg
    from quadguard import metrics

    r = qg.simulate(load_scenario(EXAMPLES / "zoo" / "lead-figure8.toml"), CompositeBarrier.weighted())
    assert not r.ok
    cp = metrics.summary(r)["diagnosis"]["critical_point"]
    assert cp["kind"] == "local minimum", cp
    assert cp["balance"] < 0.1 and cp["alignment"] > 0.99 and cp["V_p"] > 1.0


@pytest.mark.slow
@pytest.mark.study
def test_headon_under_d7_keeps_safety_and_reports_the_tube_given_up():
    """docs/zoo.md: with D7 the head-on file still stops, but at the tube's upper wall
    with the safety margin intact, and summary.json's diagnosis says from when the
    tracking row yielded to the safety row."""
    import quadguard as qg
    from quadguard import metrics

    r = qg.simulate(load_scenario(EXAMPLES / "zoo" / "headon-accelerating.toml"), CompositeBarrier())
    assert not r.ok
    S = r.signals
    assert S["margin_safety"].min() > 0.5
    assert S["margin_upper"][-1] < 0.1
    given_up = metrics.summary(r)["diagnosis"]["tube_given_up"]
    assert given_up is not None and given_up["from_t"] < r.t[-1] and given_up["max_slack"] > 0
