"""Sampled-data control (``[control] rate_hz``): the law evaluated every T = 1/rate s,
its output held, its state advanced by one Euler step per sample; the plant and the
attacker integrated in between. Checks: the first sample is exactly that update, the
plant integration between samples is converged, the run converges to the
continuous-time run at first order as the rate rises, it batches under vmap, a run
that fails stops at a sample instant and says why, and bad settings are refused on
one line."""

from __future__ import annotations

import dataclasses

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import quadguard  # noqa: F401  (x64)
from quadguard import cli, scenarios
from quadguard.control import CompositeBarrier
from quadguard.errors import ScenarioError
from quadguard.model.rigid_body import plant_vector_field
from quadguard.scenario.file import dump_scenario, load_scenario
from quadguard.scenario.spec import ControlSettings
from quadguard.simulate import initial_state, simulate, solve

HORIZON = 1.0  # s


def sampled(sc, rate, substeps=1):
    return dataclasses.replace(sc, control=ControlSettings(rate_hz=rate, substeps=substeps))


@pytest.fixture(scope="module")
def paper():
    return scenarios.paper(duration=HORIZON)


def test_first_sample_is_a_held_output_and_an_euler_step(paper):
    """At 100 Hz (one sample per saved interval) the state at t = T is: the controller
    state plus T times its derivative at t = 0, and the plant integrated over [0, T]
    under the output computed at t = 0, held."""
    sc = dataclasses.replace(sampled(paper, 100.0), duration=0.01)
    ctrl = CompositeBarrier()
    raw = eqx.filter_jit(solve)(sc, ctrl)
    y0 = initial_state(sc, ctrl)
    out = eqx.filter_jit(lambda c, y: c(0.0, y.plant, y.p_a, y.controller, sc.knowledge))(ctrl, y0)
    T = 0.01
    y1 = jax.tree_util.tree_map(lambda x: x[1], raw.ys)
    expected_ctrl = jax.tree_util.tree_map(lambda x, dx: x + T * dx, y0.controller, out.state_dot)
    for a, b in zip(jax.tree_util.tree_leaves(y1.controller), jax.tree_util.tree_leaves(expected_ctrl)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=1e-14)

    plant = sc.plant
    F, tau = plant.actuate(out.F, out.tau)

    def held(t, z, args):
        ps, p_a = z
        return (
            plant_vector_field(ps, F, tau, plant.m, plant.g, plant.J, plant.N1(t), plant.N2(t)),
            sc.attacker.velocity(ps.p - p_a),
        )

    ref = diffrax.diffeqsolve(
        diffrax.ODETerm(held), diffrax.Dopri8(), 0.0, T, 1e-4, (y0.plant, y0.p_a),
        stepsize_controller=diffrax.PIDController(rtol=1e-13, atol=1e-13),
    )
    ps_ref, pa_ref = jax.tree_util.tree_map(lambda x: x[-1], ref.ys)
    for a, b in zip(jax.tree_util.tree_leaves((y1.plant, y1.p_a)), jax.tree_util.tree_leaves((ps_ref, pa_ref))):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=1e-11)


@pytest.mark.slow
@pytest.mark.study
def test_plant_integration_between_samples_is_converged(paper):
    """One Tsit5 step per 5-ms period already gives the plant to 1e-8 m: 4 steps
    change nothing that matters (the input is held, the right-hand side smooth)."""
    ctrl = CompositeBarrier()
    a = simulate(sampled(paper, 200.0, 1), ctrl)
    b = simulate(sampled(paper, 200.0, 4), ctrl)
    assert a.ok and b.ok
    dp = np.max(np.abs(a.signals["p"] - b.signals["p"]))
    assert dp < 1e-8, dp


@pytest.mark.slow
@pytest.mark.study  # moved out of the default suite to keep it under 15 min (README, make test-studies)
def test_converges_to_the_continuous_run_at_first_order(paper):
    """Zero-order hold plus an Euler step of the controller state: an O(T) method, so
    the distance to the continuous-time run falls by 4 as the rate rises by 4 (two
    rates: each rate is a compiled loop of its own)."""
    ctrl = CompositeBarrier()
    cont = simulate(paper, ctrl)
    rates = np.array([100.0, 400.0])
    errs = []
    for rate in rates:
        r = simulate(sampled(paper, rate), ctrl)
        assert r.ok and np.allclose(r.t, cont.t)
        errs.append(np.max(np.linalg.norm(r.signals["p"] - cont.signals["p"], axis=-1)))
    errs = np.array(errs)
    order = -np.polyfit(np.log(rates), np.log(errs), 1)[0]
    assert 0.9 < order < 1.1, (order, errs)
    assert np.all(np.diff(errs) < 0) and errs[-1] < 5e-4, errs


@pytest.mark.slow
@pytest.mark.study  # moved out of the default suite to keep it under 15 min; test_envelope batches a sampled loop
def test_batches_under_vmap(paper):
    sc = sampled(paper, 200.0)
    sc2 = eqx.tree_at(lambda s: s.attacker.p_a0, sc, jnp.array([1.5, -0.5, 8.0]))
    arrays1, static = eqx.partition(sc, eqx.is_array)
    arrays2, _ = eqx.partition(sc2, eqx.is_array)
    batch = eqx.combine(jax.tree_util.tree_map(lambda x, y: jnp.stack([x, y]), arrays1, arrays2), static)
    ctrl = CompositeBarrier()
    raw = eqx.filter_jit(eqx.filter_vmap(solve, in_axes=(eqx.if_array(0), None)))(batch, ctrl)
    one = eqx.filter_jit(solve)(sc, ctrl)
    np.testing.assert_allclose(np.asarray(raw.ys.plant.p[0]), np.asarray(one.ys.plant.p), rtol=0, atol=1e-12)
    assert not np.allclose(np.asarray(raw.ys.p_a[0]), np.asarray(raw.ys.p_a[1]))
    assert np.all(np.asarray(raw.t_final) == HORIZON)


@pytest.mark.slow
def test_a_failing_run_stops_at_a_sample_and_says_why():
    """The law as printed turns its thrust over near 2.4 s (test_closed_loop); sampled
    at 200 Hz it stops at the first sample instant that sees it, keeping the run."""
    sc = sampled(scenarios.paper(duration=4.0), 200.0)
    r = simulate(sc, CompositeBarrier.printed())
    assert r.status == "thrust_reversed", r.message
    k = r.violation.t * 200.0
    assert abs(k - round(k)) < 1e-9 and 1.0 < r.violation.t < 4.0
    assert r.t[-1] == pytest.approx(r.violation.t)
    assert r.signals["u"][-1, 2] <= 0.0 and np.all(r.signals["u"][:-1, 2] > 0.0)
    assert "turned over" in r.message
    # a horizon that ends at that very sample: the end state's own check sees the stop,
    # and a horizon one sample shorter completes
    for n_less, status in ((0, "thrust_reversed"), (1, "completed")):
        t_end = round(r.violation.t - n_less / 200.0, 9)
        short = dataclasses.replace(scenarios.paper(duration=t_end), solver=dataclasses.replace(sc.solver, save_dt=0.005))
        e = simulate(sampled(short, 200.0), CompositeBarrier.printed())
        assert e.status == status, e.message
        assert e.t[-1] == pytest.approx(t_end) and len(e.t) == round(t_end / 0.005) + 1
        te, tr = np.round(e.t, 9), np.round(r.t, 9)  # the same flight where both saved
        np.testing.assert_allclose(e.signals["u"][np.isin(te, tr), 2], r.signals["u"][np.isin(tr, te), 2], rtol=1e-12)


def test_bad_rates_are_refused_on_one_line(paper, tmp_path, capsys):
    with pytest.raises(ScenarioError, match="whole multiple of 1/save_dt = 100 Hz"):
        scenarios.load("paper", rate_hz=30.0)
    with pytest.raises(ScenarioError, match="not a positive rate"):
        scenarios.load("paper", rate_hz=-5.0)
    with pytest.raises(ScenarioError, match="at most"):
        scenarios.load("paper", rate_hz=1e5, duration=1e3)
    # the Python API refuses it too, before anything runs
    with pytest.raises(ScenarioError, match="samples in each saved interval"):
        eqx.filter_jit(solve)(sampled(paper, 150.0), CompositeBarrier())
    # a scenario file: the [control] table is checked like the rest
    text = dump_scenario(paper).replace("[solver]", "[control]\nrate_hz = 250.0\n\n[solver]")
    path = tmp_path / "bad.toml"
    path.write_text(text)
    assert cli.main(["scenario", "check", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "control.rate_hz = 250" in err and "100 Hz" in err
    path.write_text(text.replace("rate_hz = 250.0", "rate_hz = 200.0\nsubsteps = 0"))
    assert cli.main(["scenario", "check", str(path)]) == 2
    assert "substeps" in capsys.readouterr().err
    assert cli.main(["run", "--rate-hz", "nan", "--duration", "1", "--out", str(tmp_path / "r")]) == 2
    assert "\n" not in capsys.readouterr().err.strip()


def test_control_table_round_trips(paper, tmp_path):
    sc = sampled(paper, 400.0, 2)
    text = dump_scenario(sc)
    assert "[control]" in text and "rate_hz = 400" in text
    path = tmp_path / "s.toml"
    path.write_text(text)
    back = load_scenario(path)
    assert back.control == sc.control
    assert dump_scenario(back) == text
    # no [control] table: continuous, as before
    assert "[control]" not in dump_scenario(paper) and paper.control.rate_hz is None
