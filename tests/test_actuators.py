"""Actuator limits of the plant: the box 0 <= F <= F_max, |tau_i| <= tau_max_i, unknown to
the controllers, and how a run reports saturation."""

import jax.numpy as jnp
import numpy as np
import pytest

import quadguard as qg
from quadguard import metrics
from quadguard.model.rigid_body import PlantState, plant_vector_field
from quadguard.scenario.builtin import paper_actuator_limits

SC = qg.scenarios.paper()
PLANT = SC.plant


def test_paper_limits_are_two_m_g_and_the_rotor_torques():
    F_max, tau_max = paper_actuator_limits()
    assert F_max == pytest.approx(2 * 4.0 * 9.81)
    # l m g / 2 with l = 0.25 m; kappa m g with kappa = 0.016 m
    assert tau_max == pytest.approx((0.25 * 4 * 9.81 / 2, 0.25 * 4 * 9.81 / 2, 0.016 * 4 * 9.81), abs=1e-3)
    np.testing.assert_allclose(PLANT.F_max, F_max)
    np.testing.assert_allclose(PLANT.tau_max, tau_max)


def test_actuate_is_the_identity_inside_the_box_and_clips_outside():
    F, tau = PLANT.actuate(jnp.asarray(30.0), jnp.array([1.0, -2.0, 0.1]))
    assert float(F) == 30.0
    np.testing.assert_array_equal(tau, [1.0, -2.0, 0.1])
    F, tau = PLANT.actuate(jnp.asarray(500.0), jnp.array([10.0, -10.0, 3.0]))
    assert float(F) == pytest.approx(float(PLANT.F_max))
    np.testing.assert_allclose(tau, [4.905, -4.905, 0.628])
    F, _ = PLANT.actuate(jnp.asarray(-5.0), jnp.zeros(3))
    assert float(F) == 0.0  # rotors push, never pull


def test_unlimited_is_the_default():
    plant = qg.scenario.Plant(m=1.0, J=jnp.eye(3), g=9.81, N1=lambda t: jnp.zeros(3), N2=lambda t: jnp.zeros(3))
    F, tau = plant.actuate(jnp.asarray(1e9), jnp.full(3, -1e9))
    assert float(F) == 1e9 and np.all(np.asarray(tau) == -1e9)


def test_hover_is_an_equilibrium_with_the_limits_on():
    state = PlantState(p=jnp.zeros(3), v=jnp.zeros(3), Theta=jnp.zeros(3), omega=jnp.zeros(3))
    F, tau = PLANT.actuate(PLANT.m * PLANT.g, jnp.zeros(3))
    d = plant_vector_field(state, F, tau, PLANT.m, PLANT.g, PLANT.J, jnp.zeros(3), jnp.zeros(3))
    for leaf in (d.p, d.v, d.Theta, d.omega):
        np.testing.assert_allclose(leaf, 0.0, atol=1e-15)


@pytest.mark.slow
def test_a_thrust_limit_below_the_demand_is_reported(paper_short_runs):
    """With F_max under the hover thrust (0.9 m g, the paper run's first 2 s) the plant
    delivers F_max, the summary says for how long and by how much the demand exceeded
    it, and the vehicle sinks (z grows)."""
    r = paper_short_runs["thrust_limited"]
    sat = metrics.summary(r)["saturation"]["thrust"]
    assert sat["limit"] == pytest.approx(0.9 * 39.24)
    assert sat["peak_delivered"] == pytest.approx(sat["limit"])
    assert sat["peak_demanded"] > sat["limit"]
    assert sat["time_saturated_s"] > 0.5
    assert np.all(r.signals["F_delivered"] <= sat["limit"] + 1e-12)
    assert r.signals["p"][-1, 2] > 0.0  # z points down: it sank
