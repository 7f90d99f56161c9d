"""Wind: Dryden turbulence has its spectrum and its variance, MIL-F-8785C's intensities,
the drag acts on the velocity relative to the air, the scenario file checks the table,
and the paper run keeps every constraint in light turbulence at 200 Hz."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import signal
from scipy.linalg import solve_discrete_lyapunov

import quadguard  # noqa: F401  (x64)
from quadguard import cli, scenarios
from quadguard.control import CompositeBarrier
from quadguard.model.wind import Wind, dryden_low_altitude
from quadguard.scenario.file import dump_scenario, load_scenario
from quadguard.scenario.spec import ControlSettings
from quadguard.simulate import simulate


def phi_u(w, sigma, L, V):
    return sigma**2 * 2 * L / (math.pi * V) / (1 + (L * w / V) ** 2)


def phi_vw(w, sigma, L, V):
    x = (L * w / V) ** 2
    return sigma**2 * L / (math.pi * V) * (1 + 3 * x) / (1 + x) ** 2


WIND = Wind(sigma_u=1.5, sigma_v=1.2, sigma_w=0.8, L_u=6.0, L_v=4.0, L_w=3.0, airspeed=3.0)


def test_stationary_variance_is_sigma_squared():
    """The exact discretisation keeps the continuous filters' variance: C P C^T has
    sigma_u^2, sigma_v^2, sigma_w^2 on its diagonal, at any sample period."""
    for T in (0.005, 0.05):
        Phi, Lq, C = (np.asarray(x) for x in WIND.discretise(T))
        P = solve_discrete_lyapunov(Phi, Lq @ Lq.T)  # P = Phi P Phi^T + Q_d
        var = np.diag(C @ P @ C.T)
        np.testing.assert_allclose(var, [1.5**2, 1.2**2, 0.8**2], rtol=1e-6)


def test_turbulence_has_the_dryden_spectrum():
    T, n = 0.05, 2**17
    Phi, Lq, C = WIND.discretise(T)
    noise = jax.random.normal(jax.random.PRNGKey(3), (n, 5), dtype=jnp.float64)

    def step(x, e):
        x = Phi @ x + Lq @ e
        return x, C @ x

    x0 = WIND.stationary_state(jax.random.PRNGKey(4), T)
    _, g = jax.lax.scan(step, x0, noise)
    g = np.asarray(g)
    np.testing.assert_allclose(g.std(axis=0), [1.5, 1.2, 0.8], rtol=0.08)
    f, P = signal.welch(g, fs=1 / T, nperseg=4096, axis=0)  # one-sided, per Hz
    w = 2 * np.pi * f
    band = (w > 0.2) & (w < 5.0)
    # per Hz -> per rad/s: divide by 2 pi
    model = np.stack([phi_u(w, 1.5, 6.0, 3.0), phi_vw(w, 1.2, 4.0, 3.0), phi_vw(w, 0.8, 3.0, 3.0)], axis=1)
    ratio = (P / (2 * np.pi))[band] / model[band]
    assert np.all(np.abs(np.median(ratio, axis=0) - 1) < 0.1), np.median(ratio, axis=0)
    # u's autocorrelation is exp(-V tau / L)
    u = g[:, 0] - g[:, 0].mean()
    for lag_s in (0.5, 1.0, 2.0):
        lag = int(lag_s / T)
        rho = np.mean(u[lag:] * u[:-lag]) / u.var()
        assert abs(rho - math.exp(-3.0 * lag_s / 6.0)) < 0.06, (lag_s, rho)


def test_mil_f_8785c_low_altitude_intensities():
    d = dryden_low_altitude("light", 10.0)
    h = 10.0 / 0.3048
    den = 0.177 + 0.000823 * h
    assert d["sigma_w"] == pytest.approx(0.1 * 15 * 0.514444)
    assert d["sigma_u"] == pytest.approx(d["sigma_w"] / den**0.4)
    assert d["L_w"] == pytest.approx(10.0)
    assert d["L_u"] == pytest.approx(h / den**1.2 * 0.3048)
    assert dryden_low_altitude("severe", 10.0)["sigma_w"] == pytest.approx(3 * d["sigma_w"])
    with pytest.raises(ValueError, match="light, moderate, severe"):
        dryden_low_altitude("gusty", 10.0)


def test_gust_scale_moves_light_turbulence_to_moderate_and_severe_exactly():
    """gust_scale multiplies every sigma and leaves the lengths: light x 2 and x 3 have
    MIL-F-8785C's moderate and severe filters, so the same gusts from the same seed, and
    the stationary standard deviations scale with it (0 is calm)."""
    for h in (10.0, 60.0):
        light = Wind.dryden("light", h, seed=3)
        for scale, name in ((2.0, "moderate"), (3.0, "severe")):
            scaled, ref = dataclasses.replace(light, gust_scale=scale), Wind.dryden(name, h, seed=3)
            for a, b in zip(scaled.filters(), ref.filters()):
                np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-14, atol=1e-15)
            T = 0.005
            Phi, Lq, C = scaled.discretise(T)
            x = scaled.advance(scaled.initial_state(T), 7, Phi, Lq)
            Phi_r, Lq_r, C_r = ref.discretise(T)
            x_r = ref.advance(ref.initial_state(T), 7, Phi_r, Lq_r)
            np.testing.assert_allclose(np.asarray(C @ x), np.asarray(C_r @ x_r), rtol=1e-12, atol=1e-14)
        _, _, C0 = dataclasses.replace(light, gust_scale=0.0).filters()
        assert np.all(np.asarray(C0) == 0.0)
    w = dataclasses.replace(WIND, gust_scale=2.5)
    Phi, Lq, C = (np.asarray(x) for x in w.discretise(0.01))
    P = solve_discrete_lyapunov(Phi, Lq @ Lq.T)
    np.testing.assert_allclose(np.sqrt(np.diag(C @ P @ C.T)), 2.5 * np.array([1.5, 1.2, 0.8]), rtol=1e-9)


def test_drag_acts_on_the_velocity_relative_to_the_air():
    w = Wind(steady=(2.0, 0.0, 0.0), drag=0.25)
    np.testing.assert_allclose(np.asarray(w.drag_force(jnp.array([2.0, 0.0, 0.0]), jnp.zeros(3))), 0.0)
    np.testing.assert_allclose(np.asarray(w.drag_force(jnp.zeros(3), jnp.array([0.0, 1.0, 0.0]))), [0.5, 0.25, 0.0])


@pytest.mark.slow
@pytest.mark.study  # moved out of the default suite to keep it under 15 min (README, make test-studies)
def test_paper_run_keeps_every_constraint_in_light_turbulence_at_200_hz():
    sc = scenarios.paper()
    sc = dataclasses.replace(sc, control=ControlSettings(rate_hz=200.0), wind=Wind.dryden("light", 10.0))
    r = simulate(sc, CompositeBarrier())
    assert r.ok, r.message
    for k in ("safety", "upper", "lower"):
        assert r.signals[f"margin_{k}"].min() > 0.05, k
    # the wind did act: the calm 200-Hz run keeps 0.0684 m of lower margin (docs/numerics.md)
    assert abs(r.signals["margin_lower"].min() - 0.0684) > 0.01


def test_wind_table_is_validated_and_round_trips(tmp_path, capsys):
    base = dump_scenario(scenarios.paper(duration=1.0))
    path = tmp_path / "w.toml"
    path.write_text(base.replace("[solver]", '[wind]\nintensity = "light"\n\n[solver]'))
    assert cli.main(["scenario", "check", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "rate_hz" in err
    with_rate = base.replace("[solver]", '[control]\nrate_hz = 200.0\n\n[wind]\nintensity = "light"\nsigma_u = 1.0\n\n[solver]')
    path.write_text(with_rate)
    assert cli.main(["scenario", "check", str(path)]) == 2
    assert "intensity" in capsys.readouterr().err
    path.write_text(with_rate.replace('intensity = "light"\n', ""))
    assert cli.main(["scenario", "check", str(path)]) == 2
    assert "L_u" in capsys.readouterr().err
    path.write_text(with_rate.replace('sigma_u = 1.0\n', "gust_scale = -1.0\n"))
    assert cli.main(["scenario", "check", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "gust_scale" in err and ">= 0" in err
    ok = base.replace("[solver]", '[control]\nrate_hz = 200.0\n\n[wind]\nintensity = "moderate"\nsteady = [1.0, 0.5, 0.0]\ngust_scale = 1.5\nseed = 4\n\n[solver]')
    path.write_text(ok)
    sc = load_scenario(path)
    assert float(sc.wind.sigma_w) == pytest.approx(0.1 * 30 * 0.514444)
    text = dump_scenario(sc)
    path.write_text(text)
    back = load_scenario(path)
    assert dump_scenario(back) == text and int(back.wind.seed) == 4 and float(back.wind.gust_scale) == 1.5
    np.testing.assert_allclose(np.asarray(back.wind.steady), [1.0, 0.5, 0.0])


def test_each_sweep_run_sees_its_own_turbulence():
    from quadguard.study.sweep.params import with_run_noise

    sc = dataclasses.replace(scenarios.paper(duration=1.0), control=ControlSettings(rate_hz=200.0), wind=WIND)
    seeds = [int(with_run_noise(sc, i).wind.seed) for i in range(20)]
    assert len(set(seeds)) == 20 and int(with_run_noise(sc, 5).wind.seed) == seeds[5]
