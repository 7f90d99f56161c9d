"""D9, the look-ahead safety barrier (docs/deviations.md): its distance against the
properties the proof uses, and its gradient against the geometry it is for.

``d_p = Omega_a + softmin_k(d_a - Omega_a, d_m + u c(tau) - Omega_a)`` with ``d_m`` the
predicted miss distance and ``c`` the (Huber-smoothed) time left, capped by ``T tanh``.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from quadguard.control.lookahead import LookAhead

LA = LookAhead()
K = LA.sharpness


def d_p(Z, w, Omega=1.5):
    return LA.distance(jnp.asarray(Z)[None], jnp.asarray(w)[None], jnp.asarray([Omega]))[0]


@pytest.mark.parametrize("seed", range(5))
def test_predicted_distance_never_exceeds_the_distance(seed):
    """d_p <= d_a everywhere, so d_p > Omega_a implies the safety constraint (8) whatever
    the prediction."""
    r = np.random.default_rng(seed)
    Z = r.normal(size=(200, 3)) * r.uniform(0.5, 20, size=(200, 1))
    w = r.normal(size=(200, 3)) * r.uniform(0.0, 4, size=(200, 1))
    Om = r.uniform(0.5, 3.0, size=200)
    dp = LA.distance(jnp.asarray(Z), jnp.asarray(w), jnp.asarray(Om))
    d_a = np.linalg.norm(Z, axis=1)
    assert np.all(np.asarray(dp) <= d_a + 1e-12)
    assert np.all(np.isfinite(np.asarray(dp)))


def test_a_separating_attacker_is_measured_by_its_distance():
    """tau* = 0 (the attacker moving away): the cone term is d_a itself, and d_p is
    d_a less the softmin's log(2)/k."""
    Z = jnp.array([3.0, 1.0, 0.0])
    w = -0.7 * Z  # relative velocity away from the vehicle: Z^T w < 0
    assert float(d_p(Z, w)) == pytest.approx(float(jnp.linalg.norm(Z)) - np.log(2.0) / K, rel=1e-12)


def test_head_on_gradient_is_the_sideways_escape():
    """An attacker 5 m ahead, closing head-on at 2 m/s, 0.3 m off the vehicle's line:
    the printed barrier's gradient is along the line of sight (retreat); d_p's is
    across it, towards the side the vehicle is already on."""
    Z = jnp.array([-5.0, 0.3, 0.0])  # p - p_a: the attacker at +x, 2.5 s from closest approach
    w = jnp.array([-2.0, 0.0, 0.0])  # the attacker's velocity relative to the vehicle
    g = jax.grad(lambda z: d_p(z, w))(Z)
    g_printed = Z / jnp.linalg.norm(Z)
    assert abs(float(g_printed[0])) > 0.99  # along the line of sight
    assert float(g[1]) > 0.9 * float(jnp.linalg.norm(g))  # across it, to +y
    # and the value is the miss-distance margin: much nearer Omega_a than d_a is
    assert float(d_p(Z, w)) < 0.5 * float(jnp.linalg.norm(Z))


def test_a_far_or_slow_encounter_leaves_the_printed_barrier():
    """With time to escape at u, the cone term exceeds d_a - Omega_a and d_p is the
    distance (up to the softmin's log(2)/k at most)."""
    Z = jnp.array([-30.0, 2.0, 0.0])
    w = jnp.array([-0.3, 0.0, 0.0])
    assert float(d_p(Z, w)) == pytest.approx(float(jnp.linalg.norm(Z)), abs=np.log(2.0) / K)


def test_predicted_distance_is_continuously_differentiable_across_closest_approach():
    """tau* crosses 0 at the closest approach: the gradient is continuous there
    (envelope theorem for d_m, the Huber credit for the time left)."""
    w = jnp.array([-2.0, 0.0, 0.0])
    grad = jax.grad(lambda x: d_p(jnp.array([x, 1.8, 0.2]), w))
    left, right = float(grad(-1e-7)), float(grad(1e-7))
    assert left == pytest.approx(right, abs=1e-5)


def test_a_start_inside_the_look_ahead_barrier_is_refused_with_the_numbers():
    """An attacker 1.4 m ahead on the path at t = 0 satisfies (8) (Omega_a(0) = 1 m),
    but the vehicle's reference velocity runs into it: D9's barrier starts violated, and
    the look-ahead variant says so before running; the default (without it) accepts the start."""
    import dataclasses

    import equinox as eqx

    from quadguard import scenarios
    from quadguard.control import CompositeBarrier
    from quadguard.scenario.spec import InfeasibleScenarioError, check_feasible

    sc = scenarios.paper()
    d_a = jnp.asarray(1.4)
    tangent = jax.jacfwd(sc.mission.p_d, argnums=0)(jnp.asarray(0.0), d_a)
    p_a0 = jnp.asarray(sc.initial.p0) + 1.4 * tangent / jnp.linalg.norm(tangent)
    sc = eqx.tree_at(lambda s: s.attackers[0].p_a0, sc, p_a0)
    check_feasible(sc)  # the scenario's own constraints hold at t = 0
    with pytest.raises(InfeasibleScenarioError, match=r"look-ahead safety barrier \(D9\).*attacker 1.*--variant default"):
        CompositeBarrier.with_lookahead().check_initial(sc)
    CompositeBarrier().check_initial(sc)
    assert dataclasses.replace(CompositeBarrier.with_lookahead(), lookahead=None) == CompositeBarrier()
    # a sweep flags the same start as infeasible for the look-ahead variant only (traceably)
    from quadguard.study.sweep.batch import initial_margins

    assert not bool(jax.jit(lambda c: initial_margins(sc, c)["feasible"])(CompositeBarrier.with_lookahead()))
    assert bool(initial_margins(sc, CompositeBarrier())["feasible"])
