"""The four-rotor model: its allocation reproduces the wrench it allocates, hover is an
equilibrium at m g / 4 per rotor, the moment arms have the body frame's signs, the
per-rotor limit clips, the priority and uniform mixers keep the collective thrust of a
demand the rotors cannot deliver and the direction of its roll-pitch torque (priority)
or of its whole torque (uniform), and change nothing of one they can deliver,
the motor lag is first order with its time constant, and the paper run keeps every
constraint through rotors with a 30-ms lag at 200 Hz."""

from __future__ import annotations

import dataclasses

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import quadguard  # noqa: F401  (x64)
from quadguard import cli, scenarios
from quadguard.control import CompositeBarrier
from quadguard.model.rigid_body import PlantState, plant_vector_field
from quadguard.model.rotors import Rotors
from quadguard.scenario.file import dump_scenario, load_scenario
from quadguard.scenario.spec import ControlSettings
from quadguard.simulate import simulate

M, G = 4.0, 9.81


def rotors(layout="x", **kw):
    return Rotors(**{**dict(layout=layout, arm=0.25, k_tau=0.016, time_constant=0.03, T_max=2 * M * G / 4), **kw})


@pytest.mark.parametrize("layout", ["x", "+"])
def test_allocation_reproduces_the_wrench_it_allocates(layout):
    r = rotors(layout)
    key = jax.random.PRNGKey(0)
    for k in range(20):
        a, b = jax.random.uniform(jax.random.fold_in(key, k), (2, 3), minval=-1.0, maxval=1.0)
        F = M * G * (1.0 + 0.2 * a[0])
        tau = jnp.array([0.5 * b[0], 0.5 * b[1], 0.05 * b[2]])  # inside the rotors' reach
        T = r.command(F, tau)
        assert np.all((np.asarray(T) > 0) & (np.asarray(T) < float(r.T_max)))
        F2, tau2 = r.wrench(T)
        np.testing.assert_allclose(float(F2), float(F), rtol=0, atol=1e-12)
        np.testing.assert_allclose(np.asarray(tau2), np.asarray(tau), rtol=0, atol=1e-12)


@pytest.mark.parametrize("layout", ["x", "+"])
def test_hover_is_an_equilibrium_at_a_quarter_of_m_g_per_rotor(layout):
    r = rotors(layout)
    T = r.command(jnp.asarray(M * G), jnp.zeros(3))
    np.testing.assert_allclose(np.asarray(T), M * G / 4, rtol=0, atol=1e-12)
    F, tau = r.wrench(T)
    x = PlantState(p=jnp.zeros(3), v=jnp.zeros(3), Theta=jnp.zeros(3), omega=jnp.zeros(3))
    J = jnp.diag(jnp.array([0.109, 0.103, 0.0625]))
    d = plant_vector_field(x, F, tau, M, G, J, jnp.zeros(3), jnp.zeros(3))
    for leaf in jax.tree_util.tree_leaves(d):
        np.testing.assert_allclose(np.asarray(leaf), 0.0, atol=1e-12)
    np.testing.assert_array_equal(np.asarray(r.lag(T, T)), 0.0)


def test_moment_arms_have_the_body_frames_signs():
    """x forward, y right, z down, thrust along -z_b: a positive roll moment (right side
    down) needs the left rotors (y < 0) to push harder, a positive pitch moment (nose
    up) the front ones (x > 0), and a yaw moment the rotors of one sense of rotation."""
    for layout in ("x", "+"):
        r = rotors(layout)
        x, y, s = (np.asarray(v) for v in r.positions())
        hover = M * G
        roll = np.asarray(r.command(jnp.asarray(hover), jnp.array([0.4, 0.0, 0.0])))
        assert roll[y < 0].mean() > roll[y > 0].mean()
        pitch = np.asarray(r.command(jnp.asarray(hover), jnp.array([0.0, 0.4, 0.0])))
        assert pitch[x > 0].mean() > pitch[x < 0].mean()
        yaw = np.asarray(r.command(jnp.asarray(hover), jnp.array([0.0, 0.0, 0.05])))
        assert yaw[s > 0].mean() > yaw[s < 0].mean()
    # the X layout reaches sqrt(2) arm (T_max / 2 each side) of roll moment at hover
    r = rotors("x")
    T = r.command(jnp.asarray(M * G), jnp.array([100.0, 0.0, 0.0]))  # far beyond reach
    assert np.all((np.asarray(T) >= 0) & (np.asarray(T) <= float(r.T_max)))
    _, tau = r.wrench(T)
    assert 0 < float(tau[0]) <= 2 * 0.25 / np.sqrt(2) * float(r.T_max) + 1e-12


def _demands(n, seed=0):
    """Demands from hover-like to far beyond the rotors' reach (thrust 0-2.4 m g, roll and
    pitch up to 20 N m, yaw up to 3 N m; the X rotors reach 6.9 and 0.63 N m at hover)."""
    key = jax.random.PRNGKey(seed)
    for k in range(n):
        a, b, c = jax.random.uniform(jax.random.fold_in(key, k), (3, 3), minval=-1.0, maxval=1.0)
        scale = 10.0 ** (2.0 * c[0] - 0.5)  # 0.03 to 3 times the reach
        yield M * G * (1.2 + 1.2 * a[0]), jnp.array([6.9 * scale * b[0], 6.9 * scale * b[1], 0.63 * scale * b[2]])


@pytest.mark.parametrize("layout", ["x", "+"])
def test_priority_mixer_delivers_an_achievable_demand_as_the_allocation_does(layout):
    clip, prio = rotors(layout), rotors(layout, mixer="priority")
    n = 0
    for F, tau in _demands(200):
        if not bool(clip.saturated(F, tau)):
            n += 1
            np.testing.assert_allclose(np.asarray(prio.command(F, tau)), np.asarray(clip.allocate(F, tau)), rtol=0, atol=1e-12)
    assert n > 20  # the draws reach both sides of the rotors' limits


@pytest.mark.parametrize("layout", ["x", "+"])
def test_priority_mixer_keeps_the_thrust_then_scales_roll_pitch_then_yaw(layout):
    """A demand beyond the rotors: the rotors stay in [0, T_max]; the collective thrust
    is the demand's, clipped to [0, 4 T_max]; the roll-pitch moment is alpha times the
    demand's with alpha in [0, 1], and the yaw moment beta times with beta in [0, 1];
    alpha is the largest the rotors allow with some yaw in [0, 1] (a 1% larger one
    breaks a limit with every yaw scale), and beta the largest given that alpha. The
    clip mixer, on the same demands, loses collective thrust."""
    r, clip = rotors(layout, mixer="priority"), rotors(layout)
    T_max = float(r.T_max)
    n, lost = 0, []
    for F, tau in _demands(200, seed=1):
        if not bool(clip.saturated(F, tau)):
            continue
        n += 1
        T = np.asarray(r.command(F, tau))
        assert np.all((T >= -1e-12) & (T <= T_max + 1e-12))
        F2, tau2 = (np.asarray(v) for v in r.wrench(jnp.asarray(T)))
        np.testing.assert_allclose(F2, np.clip(float(F), 0.0, 4 * T_max), rtol=0, atol=1e-10)
        rp, yaw = np.asarray(tau[:2]), float(tau[2])
        alpha = float(np.dot(tau2[:2], rp) / np.dot(rp, rp))
        np.testing.assert_allclose(tau2[:2], alpha * rp, rtol=0, atol=1e-10)
        assert -1e-12 <= alpha <= 1 + 1e-12
        beta = tau2[2] / yaw
        assert -1e-12 <= beta <= 1 + 1e-12
        F_c = jnp.asarray(np.clip(float(F), 0.0, 4 * T_max))
        zero = jnp.zeros(())
        T_rp = np.asarray(r.allocate(zero, jnp.array([rp[0], rp[1], 0.0])))
        T_y = np.asarray(r.allocate(zero, jnp.array([0.0, 0.0, yaw])))
        T_F = np.asarray(r.allocate(F_c, jnp.zeros(3)))
        out = lambda T: np.any((T < -1e-12) | (T > T_max + 1e-12))  # noqa: E731
        if alpha < 1 - 1e-9:
            assert all(out(T_F + (1.01 * alpha + 1e-6) * T_rp + b * T_y) for b in np.linspace(0.0, 1.0, 101))
        if beta < 1 - 1e-9:
            assert out(T_F + alpha * T_rp + (1.01 * beta + 1e-6) * T_y)
        lost.append(float(clip.wrench(clip.command(F, tau))[0]) - min(float(F), 4 * T_max))
    assert n > 50
    assert min(lost) < -1.0  # the clip mixer gives up collective thrust on some of them


@pytest.mark.parametrize("layout", ["x", "+"])
def test_uniform_mixer_keeps_the_thrust_and_scales_the_torque_as_a_whole(layout):
    """An achievable demand is delivered as allocated; one beyond the rotors keeps the
    collective thrust (clipped to [0, 4 T_max]) and delivers alpha tau, alpha in [0, 1]
    the largest the rotors allow (1% more breaks a limit)."""
    clip, r = rotors(layout), rotors(layout, mixer="uniform")
    T_max = float(r.T_max)
    inside = beyond = 0
    for F, tau in _demands(200, seed=2):
        T = np.asarray(r.command(F, tau))
        if not bool(clip.saturated(F, tau)):
            inside += 1
            np.testing.assert_allclose(T, np.asarray(clip.allocate(F, tau)), rtol=0, atol=1e-12)
            continue
        beyond += 1
        assert np.all((T >= -1e-12) & (T <= T_max + 1e-12))
        F2, tau2 = (np.asarray(v) for v in r.wrench(jnp.asarray(T)))
        np.testing.assert_allclose(F2, np.clip(float(F), 0.0, 4 * T_max), rtol=0, atol=1e-10)
        t = np.asarray(tau)
        alpha = float(np.dot(tau2, t) / np.dot(t, t))
        np.testing.assert_allclose(tau2, alpha * t, rtol=0, atol=1e-10)
        assert -1e-12 <= alpha <= 1 + 1e-12
        T_F = np.asarray(r.allocate(jnp.asarray(np.clip(float(F), 0.0, 4 * T_max)), jnp.zeros(3)))
        T_tau = np.asarray(r.allocate(jnp.zeros(()), jnp.asarray(t)))
        more = T_F + (1.01 * alpha + 1e-6) * T_tau
        assert np.any((more < -1e-12) | (more > T_max + 1e-12))
    assert inside > 20 and beyond > 50


def test_motor_lag_is_first_order_with_its_time_constant():
    r = rotors(time_constant=0.03)
    T0, cmd = jnp.full(4, 5.0), jnp.array([6.0, 9.0, 12.0, 15.0])
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(lambda t, T, args: r.lag(T, cmd)), diffrax.Dopri8(), 0.0, 0.09, 1e-4, T0,
        saveat=diffrax.SaveAt(ts=jnp.array([0.03, 0.09])),
        stepsize_controller=diffrax.PIDController(rtol=1e-12, atol=1e-12),
    )
    for i, t in enumerate((0.03, 0.09)):
        expected = cmd + (T0 - cmd) * np.exp(-t / 0.03)
        np.testing.assert_allclose(np.asarray(sol.ys[i]), np.asarray(expected), rtol=1e-9)


@pytest.mark.slow
@pytest.mark.study  # moved out of the default suite to keep it under 15 min (README, make test-studies)
def test_paper_run_keeps_every_constraint_through_lagging_rotors_at_200_hz():
    """Issue 10's rotor part: 30 ms of motor lag, X layout, each rotor limited to
    m g / 2 (2 m g in all), the law at 200 Hz with its output held."""
    sc = scenarios.paper()
    plant = dataclasses.replace(sc.plant, F_max=float("inf"), tau_max=float("inf"), rotors=rotors())
    r = simulate(dataclasses.replace(sc, plant=plant, control=ControlSettings(rate_hz=200.0)), CompositeBarrier())
    assert r.ok, r.message
    S = r.signals
    for k in ("safety", "upper", "lower"):
        assert S[f"margin_{k}"].min() > 0.05, k
    assert np.all(S["rotor_thrust"] >= -1e-12) and np.all(S["rotor_thrust"] <= float(plant.rotors.T_max) + 1e-12)
    # the delivered thrust lags the command, and the rotors saturate only briefly
    assert np.abs(S["F_delivered"] - S["F"]).max() > 0
    assert S["rotor_saturated"].mean() < 0.01


def test_rotor_table_is_validated_and_round_trips(tmp_path, capsys):
    sc = scenarios.paper(duration=1.0)
    plant = dataclasses.replace(sc.plant, F_max=float("inf"), tau_max=float("inf"), rotors=rotors("+"))
    text = dump_scenario(dataclasses.replace(sc, plant=plant))
    assert "[plant.rotors]" in text and 'layout = "+"' in text and "F_max" not in text
    path = tmp_path / "r.toml"
    path.write_text(text)
    back = load_scenario(path)
    assert back.plant.rotors.layout == "+" and float(back.plant.rotors.time_constant) == 0.03
    assert dump_scenario(back) == text
    # one actuator model at a time, and every number checked
    path.write_text(text.replace("m = 4.0  # kg", "m = 4.0  # kg\nF_max = 78.48"))
    assert cli.main(["scenario", "check", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "F_max" in err and "rotors" in err
    path.write_text(text.replace("time_constant = 0.03", "time_constant = 0.0"))
    assert cli.main(["scenario", "check", str(path)]) == 2
    assert "time_constant" in capsys.readouterr().err
    path.write_text(text.replace('layout = "+"', 'layout = "h"'))
    assert cli.main(["scenario", "check", str(path)]) == 2
    assert "layout" in capsys.readouterr().err
    # the mixer: written, read back, and checked
    assert 'mixer = "clip"' in text
    for mixer in ("priority", "uniform"):
        path.write_text(text.replace('mixer = "clip"', f'mixer = "{mixer}"'))
        assert load_scenario(path).plant.rotors.mixer == mixer
    path.write_text(text.replace('mixer = "clip"', 'mixer = "airmode"'))
    assert cli.main(["scenario", "check", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "mixer" in err
