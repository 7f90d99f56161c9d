"""Deviation D17: the attitude adaptation integrates only the torque that is delivered.

The gate's algebra (the paper's law where the torque is delivered, to the bit; only the
sigma-modification where none is), the delivered fraction of a uniform mixer, and the
physical claim it is for: against a torque the actuators cannot deliver, the adaptive
estimates of (42)-(43) wind up without it and stay bounded by their start with it."""

import dataclasses
from pathlib import Path

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from quadguard import scenarios
from quadguard.control.attitude import AttitudeLoop, AttitudeState
from quadguard.control.base import delivered_fraction
from quadguard.control.composite_barrier import CompositeBarrier
from quadguard.model.rigid_body import angular_acceleration, euler_rate_matrix

SC = scenarios.paper()
GAINS = SC.design.attitude
EPS_R = SC.design.eps_r
J = SC.plant.J
GATED = AttitudeLoop(integral_damping=0.5, delivery_gate=True)


def test_the_delivered_fraction():
    tau = jnp.array([0.3, -1.2, 0.4])
    assert float(delivered_fraction(tau, tau)) == 1.0
    assert float(delivered_fraction(tau, 0.37 * tau)) == pytest.approx(0.37, rel=1e-15)  # a uniform mixer's scale
    assert float(delivered_fraction(tau, jnp.zeros(3))) == 0.0
    assert float(delivered_fraction(tau, -tau)) == 0.0  # never negative
    assert float(delivered_fraction(tau, 2.0 * tau)) == 1.0  # never more than all
    assert float(delivered_fraction(jnp.zeros(3), jnp.zeros(3))) == 1.0  # no demand: nothing withheld
    # a clipped axis: the share delivered along the demand
    clipped = jnp.clip(tau, -0.5, 0.5)
    assert float(delivered_fraction(tau, clipped)) == pytest.approx(float(clipped @ tau / (tau @ tau)))


def _evaluation(seed):
    r = np.random.default_rng(seed)
    state = AttitudeState(
        rho_J_hat=jnp.asarray(r.uniform(0.2, 2.0)),
        mu_J_hat=jnp.asarray(r.uniform(0.0, 1.0)),
        Theta_c=jnp.asarray(r.normal(size=3) * 0.3),
        Theta_c_dot=jnp.asarray(r.normal(size=3)),
        xi=jnp.asarray(r.normal(size=3)),
    )
    sig, d = GATED(jnp.asarray(r.normal(size=3) * 0.3), jnp.asarray(r.normal(size=3)), jnp.asarray(r.normal(size=3) * 0.3), state, GAINS, EPS_R)
    return state, sig, d


@pytest.mark.parametrize("seed", range(3))
def test_the_gate_is_the_papers_law_where_the_torque_is_delivered_and_only_leakage_where_none_is(seed):
    state, sig, d = _evaluation(seed)
    gate = lambda kappa: GATED.gate(state, d, sig.rho_drive, sig.mu_drive, GAINS, jnp.asarray(kappa))  # noqa: E731
    for a, b in zip(jax.tree.leaves(gate(1.0)), jax.tree.leaves(d)):
        np.testing.assert_array_equal(a, b)  # to the bit
    # the drives are the error-driven parts of (42), (43)
    assert float(d.rho_J_hat) == pytest.approx(float(sig.rho_drive - GAINS.sigma_rho_J * state.rho_J_hat), rel=1e-14)
    assert float(d.mu_J_hat) == pytest.approx(float(sig.mu_drive - GAINS.sigma_mu_J * state.mu_J_hat), rel=1e-14)
    none = gate(0.0)
    assert float(none.rho_J_hat) == pytest.approx(-float(GAINS.sigma_rho_J * state.rho_J_hat), rel=1e-14)
    assert float(none.mu_J_hat) == pytest.approx(-float(GAINS.sigma_mu_J * state.mu_J_hat), rel=1e-14)
    np.testing.assert_array_equal(none.xi, 0.0)
    # the filter's own states are not adaptation: untouched
    np.testing.assert_array_equal(none.Theta_c, d.Theta_c)
    np.testing.assert_array_equal(none.Theta_c_dot, d.Theta_c_dot)
    # in between, linear in kappa
    half = gate(0.5)
    assert float(half.rho_J_hat) == pytest.approx(0.5 * (float(gate(1.0).rho_J_hat) + float(none.rho_J_hat)), rel=1e-12)
    np.testing.assert_allclose(half.xi, 0.5 * d.xi, rtol=1e-15)


def _hold_against(loop: AttitudeLoop, disturbance, tau_max, T: float = 10.0):
    """The attitude loop alone holding Theta_d = 0 against a constant torque disturbance,
    its torque clipped to |tau_i| <= tau_max; returns (rho_J_hat, mu_J_hat) over time."""
    Theta_d = jnp.zeros(3)

    def f(t, y, args):
        Theta, omega, st = y
        sig, dst = loop(Theta, omega, Theta_d, st, GAINS, EPS_R)
        tau = jnp.clip(sig.tau, -tau_max, tau_max)
        if loop.delivery_gate:
            dst = loop.gate(st, dst, sig.rho_drive, sig.mu_drive, GAINS, delivered_fraction(sig.tau, tau))
        return (euler_rate_matrix(Theta) @ omega, angular_acceleration(omega, tau, J, disturbance), dst)

    y0 = (jnp.zeros(3), jnp.zeros(3), loop.init(Theta_d, 1.0, 0.0))
    ts = jnp.linspace(0.0, T, 101)
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(f),
        diffrax.Tsit5(),
        0.0,
        T,
        1e-3,
        y0,
        saveat=diffrax.SaveAt(ts=ts),
        stepsize_controller=diffrax.PIDController(rtol=1e-8, atol=1e-10),
        max_steps=200_000,
    )
    st = sol.ys[2]
    return st.rho_J_hat, st.mu_J_hat, sol.ys[0]


def test_against_an_undeliverable_torque_the_gate_stops_the_wind_up():
    """A yaw disturbance of 0.15 N m against a yaw limit of 0.1 N m: no torque within the
    limits holds the attitude, and the vehicle spins up in yaw whatever the law. (42)-(43)
    as printed integrate that growing error against a torque that never arrives:
    rho_J_hat passes 1e10 in 10 s (measured 1.9e10), and mu_J_hat 1e5. Gated, the
    estimates integrate only the share delivered, which falls as the demand grows: they
    stay within a few times their start (measured 2.6 and 1.9)."""
    disturbance = jnp.array([0.0, 0.0, 0.15])
    tau_max = jnp.array([4.9, 4.9, 0.1])
    hold = eqx.filter_jit(_hold_against)
    rho, mu, Theta = map(np.asarray, hold(AttitudeLoop(integral_damping=0.5), disturbance, tau_max))
    rho_g, mu_g, Theta_g = map(np.asarray, hold(GATED, disturbance, tau_max))
    assert abs(Theta[-1, 2]) > 10.0 and abs(Theta_g[-1, 2]) > 10.0  # the yaw is lost either way
    assert rho.max() > 1e9 and mu.max() > 1e4  # wind-up
    assert rho_g.max() < 5.0 and mu_g.max() < 5.0


def _expected_rho_dot(sc, out, state, kappa):
    """(42) with its drive scaled by kappa (rho_J_hat starts at 1, above D3's floor)."""
    assert float(state.attitude.rho_J_hat) > 0.0
    return float(kappa * out.signals["rho_J_drive"] - sc.design.attitude.sigma_rho_J * state.attitude.rho_J_hat)


def test_the_variant_is_the_default_with_the_gate():
    assert CompositeBarrier.variants()["delivery-gated"] == CompositeBarrier(
        attitude=AttitudeLoop(integral_damping=0.5, delivery_gate=True)
    )
    assert not CompositeBarrier().attitude.delivery_gate


def test_the_closed_loop_tells_the_gate_what_the_actuators_allocate():
    """Both loops pass the vehicle's allocation of the command to the gate, for any
    controller with the attitude loop (here the potential-field baseline, whose law
    compiles in a fraction of M_1's time; RotorPy seed 11 flies M_1's, in
    tests/test_rotorpy.py). On the paper scenario at t = 0 the yaw torque demanded is
    over the yaw limit (0.628 N m), so the continuous loop's rho_J_hat' is (42) with
    its drive scaled by the delivered share, where the law's own output carries (42)
    itself. Under sampled control with four rotors the share is that of the mixer's
    rotor thrusts, and the controller's Euler step carries it."""
    from quadguard.control.base import first_output
    from quadguard.control.potential_field import PotentialField
    from quadguard.scenario.file import load
    from quadguard.simulate import closed_loop_vector_field, control_sample, initial_state

    gated = PotentialField(attitude=GATED)
    sc = scenarios.paper(duration=1.0)
    y = initial_state(sc, gated)
    out = first_output(gated, sc, y.controller)
    kappa = float(delivered_fraction(out.tau, sc.plant.allocated(out.F, out.tau)[1]))
    assert 0.0 < kappa < 1.0  # the yaw limit binds
    dy = eqx.filter_jit(closed_loop_vector_field)(jnp.asarray(0.0), y, (sc, gated))
    assert float(dy.controller.attitude.rho_J_hat) == pytest.approx(_expected_rho_dot(sc, out, y.controller, kappa), rel=1e-12)
    # ungated, the same evaluation's rho_J_hat' is (42) itself
    assert float(out.state_dot.attitude.rho_J_hat) == pytest.approx(_expected_rho_dot(sc, out, y.controller, 1.0), rel=1e-12)

    vehicle = load(Path(__file__).resolve().parents[1] / "examples" / "paper-vehicle.toml")
    vehicle = dataclasses.replace(vehicle, sensing=None, wind=None, duration=1.0)
    yv = initial_state(vehicle, gated)
    outv = first_output(gated, vehicle, yv.controller)
    kv = float(delivered_fraction(outv.tau, vehicle.plant.allocated(outv.F, outv.tau)[1]))
    assert kv < 1.0  # the mixer scales the torque down
    _, _, ctrl, _, _ = eqx.filter_jit(control_sample)(vehicle, gated, jnp.asarray(0), yv, None)
    step = float(ctrl.attitude.rho_J_hat - yv.controller.attitude.rho_J_hat) * vehicle.control.rate_hz
    assert step == pytest.approx(_expected_rho_dot(vehicle, outv, yv.controller, kv), rel=1e-9)
