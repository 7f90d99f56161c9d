"""The potential-field baseline M_2: its repulsion, its attraction, its closed loop."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import quadguard  # noqa: F401  (x64)
from quadguard import metrics, scenarios
from quadguard.control import CONTROLLERS, PotentialField
from quadguard.control.potential_field import repulsion
from quadguard.model.rigid_body import E_Z, PlantState
from quadguard.errors import QuadguardError
from quadguard.simulate import simulate

_rep = jax.jit(repulsion)
_vec = st.tuples(*[st.floats(-1.0, 1.0)] * 3)


@settings(max_examples=100, deadline=None)
@given(direction=_vec, d_a=st.floats(0.2, 4.99))
def test_repulsion_points_away_from_the_attacker(direction, d_a):
    direction = np.array(direction)
    if np.linalg.norm(direction) < 1e-2:
        direction = np.array([1.0, 0.0, 0.0])
    e = direction / np.linalg.norm(direction)
    p_a = np.array([1.0, -1.0, 3.0])
    p = p_a + d_a * e
    a_rep = np.asarray(_rep(p, p_a, 0.01, 5.0))
    assert a_rep @ e > 0.0  # away from the attacker
    np.testing.assert_allclose(np.cross(a_rep, e), 0.0, atol=1e-14 * np.linalg.norm(a_rep))  # along e_a
    np.testing.assert_allclose(np.linalg.norm(a_rep), 0.01 * (1 / d_a - 1 / 5.0) / d_a**2, rtol=1e-12)


def test_repulsion_vanishes_far_away_and_continuously_at_d0():
    p_a = jnp.array([0.0, 0.0, 0.0])
    for d in (5.0, 5.01, 12.0, 1e3):
        np.testing.assert_array_equal(np.asarray(_rep(jnp.array([0.0, d, 0.0]), p_a, 0.01, 5.0)), 0.0)
    near = np.linalg.norm(np.asarray(_rep(jnp.array([0.0, 5.0 - 1e-6, 0.0]), p_a, 0.01, 5.0)))
    assert near < 1e-9
    # it grows without bound as the attacker closes in
    assert np.linalg.norm(np.asarray(_rep(jnp.array([0.0, 0.05, 0.0]), p_a, 0.01, 5.0))) > 70.0


def test_repulsion_is_the_negative_gradient_of_khatibs_potential():
    def U(p, p_a):
        d = jnp.linalg.norm(p - p_a)
        return jnp.where(d < 5.0, 0.5 * 0.01 * (1 / d - 1 / 5.0) ** 2, 0.0)

    p_a = jnp.array([0.5, 0.2, 1.0])
    for p in (jnp.array([1.0, 2.0, 0.0]), jnp.array([-0.5, 0.1, 2.2])):
        np.testing.assert_allclose(np.asarray(_rep(p, p_a, 0.01, 5.0)), -np.asarray(jax.grad(U)(p, p_a)), rtol=1e-10)


@pytest.fixture(scope="module")
def paper():
    return scenarios.paper(duration=2.0)


def test_on_the_path_at_path_speed_far_from_the_attacker_it_hovers_along(paper):
    """p = p_d, pdot = dp_d/ds sdot, d_a > d_0: a_des = 0, so u = m g e_z (the frame is z down)."""
    pf = PotentialField()
    k = paper.knowledge
    s, sdot = jnp.asarray(3.0), jnp.asarray(1.4)
    p_a = jnp.array([40.0, 0.0, 0.0])
    p = jnp.array([1.0, 2.0, -1.0])
    for _ in range(60):  # p = p_d(s, |p - p_a|) by fixed-point iteration
        p = k.mission.p_d(s, jnp.linalg.norm(p - p_a))
    v = jax.jacfwd(k.mission.p_d)(s, jnp.linalg.norm(p - p_a)) * sdot
    a_des, a_att, a_rep = pf.desired_acceleration(k, s, sdot, p, v, p_a)
    np.testing.assert_allclose(np.asarray(a_des), 0.0, atol=1e-12)
    ic = paper.initial
    state = pf.init(paper)
    state = eqx.tree_at(lambda st: (st.s, st.sdot), state, (s, sdot))
    plant = PlantState(p=p, v=v, Theta=ic.Theta0, omega=ic.omega0)
    out = pf(jnp.asarray(0.0), plant, p_a, state, k)
    np.testing.assert_allclose(np.asarray(out.u), np.asarray(k.m * k.g * E_Z), atol=1e-10)


def test_attraction_pulls_towards_the_path_and_damps(paper):
    pf = PotentialField()
    k = paper.knowledge
    s, sdot = jnp.asarray(0.0), jnp.asarray(0.0)
    p_a = jnp.array([40.0, 0.0, 0.0])
    p_d = k.mission.p_d(s, jnp.linalg.norm(-p_a))
    offset = jnp.array([1.0, -2.0, 0.5])
    a_des, _, _ = pf.desired_acceleration(k, s, sdot, p_d + offset, jnp.zeros(3), p_a)
    # p_d moves slightly with d_a; the pull is along -offset to first order
    np.testing.assert_allclose(np.asarray(a_des), -0.4 * np.asarray(offset), atol=5e-3)
    a_still, _, _ = pf.desired_acceleration(k, s, sdot, p_d, jnp.zeros(3), p_a)
    a_moving, _, _ = pf.desired_acceleration(k, s, sdot, p_d, jnp.array([0.0, 0.0, 2.0]), p_a)
    np.testing.assert_allclose(np.asarray(a_moving - a_still), [0.0, 0.0, -2.0], atol=1e-12)  # -kappa_2 pdot


def test_registered_with_the_paper_gains():
    assert CONTROLLERS["potential_field"] is PotentialField
    pf = PotentialField()
    assert (pf.kappa_1, pf.kappa_2, pf.kappa_obs) == (0.4, 1.0, 0.01)
    assert pf.variant == "default" and PotentialField(d_0=3.0).variant == "custom"
    assert PotentialField.terminates_on_violation is False
    with pytest.raises(QuadguardError, match="d_0 must be positive"):
        PotentialField(d_0=0.0)


def test_short_closed_loop(paper):
    r = simulate(paper, PotentialField())
    assert r.status == "completed" and r.t[-1] == pytest.approx(2.0)
    S = r.signals
    assert all(np.all(np.isfinite(v)) for v in S.values())
    assert np.max(np.abs(S["sdot"][10:] - S["v_d"][10:])) < 0.05  # s advances at v_d
    assert np.all(S["ctrl_u3"] > 0)  # eq (59) valid
    # it approaches the path: d_e decreases from its initial 2.7 m
    assert S["d_e"][-1] < S["d_e"][0]


def test_runs_on_past_a_violation_and_reports_it():
    """With a safety bound that outgrows the attacker distance, M_2 keeps flying to the
    end and the summary records the violation interval with depth and duration."""
    sc = scenarios.paper(duration=1.5)
    sc = eqx.tree_at(lambda s: s.mission.Omega_a, sc, lambda s: 9.0 + 2.0 * s)
    r = simulate(sc, PotentialField())
    assert r.status == "completed" and r.t[-1] == pytest.approx(1.5)
    summ = metrics.summary(r)
    (iv,) = summ["violation_intervals"]["safety"]
    assert iv["t_end"] == pytest.approx(1.5)
    assert iv["duration_s"] > 0.5
    assert iv["depth"] == pytest.approx(float(r.signals["margin_safety"].min()))
    assert iv["depth"] < -1.0
