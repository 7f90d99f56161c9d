"""The composite barrier (eqs 14-16): values, gradients against the hand-derived (16)
(with its two typos corrected), and the time derivative along a motion."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from quadguard import scenarios

from quadguard.control import barrier

mission = scenarios.paper_mission()
EPS = float(mission.eps)


def sample_point(seed):
    r = np.random.default_rng(seed)
    s = r.uniform(0.0, 12.0)
    p_a = jnp.asarray(r.normal(size=3) * 4.0 + np.array([2.0, 1.0, -3.0]))
    # choose p at a target d_e in (eps, Omega_H) and d_a comfortably > Omega_a
    for _ in range(1000):
        p = jnp.asarray(r.normal(size=3) * 2.0)
        geo = barrier.geometry(mission, s, p, p_a)
        d_e_target = r.uniform(1.2 * EPS, 0.8 * float(geo.Omega_H))
        direction = p - geo.p_d
        p = geo.p_d + direction / jnp.linalg.norm(direction) * d_e_target
        geo = barrier.geometry(mission, s, p, p_a)
        m = barrier.margins(geo, mission.eps)
        if all(float(v) > 0.05 for v in m.values()):
            return jnp.asarray(s), p, p_a
    raise RuntimeError("no feasible sample")


def hand_gradients(s, p, p_a):
    """Eq (16) written out by hand for the Section VI functions, reading d eta_a where
    the print has d eta_e in the last terms of g_s and G_1."""
    E_a = p - p_a
    d_a = jnp.linalg.norm(E_a)
    p_d = mission.p_d(s, d_a)
    E_d = p - p_d
    d_e = jnp.linalg.norm(E_d)
    Om_H2 = mission.Omega_H(s, d_a) - 2 * EPS
    d_e2 = d_e - 2 * EPS
    eta_e = Om_H2 * d_e2 / ((Om_H2 - d_e2) * (EPS + d_e2))
    eta_a = 1.0 / (d_a - mission.Omega_a(s))
    deta_dOm = -(d_e2**2) / ((Om_H2 - d_e2) ** 2 * (EPS + d_e2))
    deta_dde2 = Om_H2 * (Om_H2 * EPS + d_e2**2) / ((Om_H2 - d_e2) ** 2 * (EPS + d_e2) ** 2)
    deta_a_dda = -(eta_a**2)
    deta_a_dOma = eta_a**2
    dOmH_ds = -0.13 * 7.1 * jnp.exp(-0.13 * s)
    dOmH_dda = 4.5 / d_a**2
    dpd_ds = jnp.array([0.25, 3.5 * 0.2 * jnp.cos(0.2 * s), -0.4])
    dpd_dda = -jnp.array([0.85, 0.85, 1.15]) / d_a**2
    dOma_ds = 0.1 * jnp.exp(-0.1 * s)
    g_s = (
        eta_e * deta_dOm * dOmH_ds
        - eta_e * deta_dde2 / d_e * (E_d @ dpd_ds)
        + eta_a * deta_a_dOma * dOma_ds
    )
    G_1 = (
        eta_e * deta_dOm * dOmH_dda - eta_e * deta_dde2 / d_e * (E_d @ dpd_dda) + eta_a * deta_a_dda
    ) / d_a * E_a
    G_2 = G_1 + eta_e * deta_dde2 / d_e * E_d
    return g_s, G_1, G_2


@pytest.mark.parametrize("seed", range(10))
def test_autodiff_gradients_equal_eq16(seed):
    s, p, p_a = sample_point(seed)
    bg = barrier.barrier_gradients(mission, s, p, p_a)
    g_s, G_1, G_2 = hand_gradients(s, p, p_a)
    assert float(bg.g_s) == pytest.approx(float(g_s), rel=1e-10, abs=1e-12)
    np.testing.assert_allclose(bg.G_1, G_1, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(bg.G_2, G_2, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("seed", range(6))
def test_Vp_time_derivative_along_a_motion(seed):
    """d/dt V_p(s(t), p(t), p_a(t)) = g_s sdot + G_2^T pdot - G_1^T pdot_a (eq 16),
    checked against a central finite difference along a curved motion."""
    s0, p0, pa0 = sample_point(seed)
    r = np.random.default_rng(100 + seed)
    ds, dp, dpa = 0.8, jnp.asarray(r.normal(size=3) * 0.3), jnp.asarray(r.normal(size=3) * 0.5)
    curv = jnp.asarray(r.normal(size=3) * 0.2)

    def motion(t):
        return s0 + ds * t, p0 + dp * t + curv * t**2, pa0 + dpa * t

    def Vp(t):
        return barrier.composite_barrier(mission, *motion(t))

    h = 1e-5
    fd = (Vp(h) - Vp(-h)) / (2 * h)
    bg = barrier.barrier_gradients(mission, s0, p0, pa0)
    formula = bg.g_s * ds + bg.G_2 @ dp - bg.G_1 @ dpa
    assert float(formula) == pytest.approx(float(fd), rel=1e-6, abs=1e-8)


def test_eta_e_zero_at_twice_eps_and_blows_up_at_the_bounds():
    Om = 2.0
    assert float(barrier.eta_e(2 * EPS, Om, EPS)) == 0.0
    assert float(barrier.eta_e(EPS * 1.000001, Om, EPS)) < -1e4
    assert float(barrier.eta_e(Om * 0.999999, Om, EPS)) > 1e4
    assert float(barrier.eta_a(1.0 + 1e-7, 1.0)) > 1e6


def test_margins_signs():
    s, p, p_a = sample_point(3)
    geo = barrier.geometry(mission, s, p, p_a)
    m = barrier.margins(geo, mission.eps)
    assert float(m["safety"]) == pytest.approx(float(geo.d_a[0] - geo.Omega_a[0]))
    assert float(m["upper"]) == pytest.approx(float(geo.Omega_H - geo.d_e))
    assert float(m["lower"]) == pytest.approx(float(geo.d_e - EPS))


def test_gradients_are_jittable_and_vmappable():
    pts = [sample_point(k) for k in range(4)]
    s = jnp.stack([q[0] for q in pts])
    p = jnp.stack([q[1] for q in pts])
    pa = jnp.stack([q[2] for q in pts])
    batched = jax.jit(jax.vmap(lambda a, b, c: barrier.barrier_gradients(mission, a, b, c)))(s, p, pa)
    for k in range(4):
        single = barrier.barrier_gradients(mission, s[k], p[k], pa[k])
        np.testing.assert_allclose(batched.G_2[k], single.G_2, rtol=1e-12)


def test_admissible_margin_with_a_far_attacker_is_half_the_tube():
    """Far from the attacker the best position sits mid-way between eps and Omega_H:
    the room is (Omega_H - eps) / 2."""
    from quadguard.control.barrier import admissible_margin

    mission = scenarios.paper().mission
    s = jnp.asarray(4.0)
    p_a = mission.p_d(s, jnp.asarray(1e4)) + jnp.array([1e4, 0.0, 0.0])
    room = float(admissible_margin(mission, s, p_a, r_max=10.0, n=4001))
    expected = (float(mission.Omega_H(s, jnp.asarray(1e4))) - float(mission.eps)) / 2
    assert room == pytest.approx(expected, abs=5e-3)


def test_admissible_margin_is_negative_when_the_constraints_exclude_each_other():
    """An attacker sitting on a fixed path whose tube (1 m) lies inside its safety ball
    (5 m): no position keeps both, and the room is -2 m (at d_e = d_a = 3 m)."""
    from quadguard.control.barrier import admissible_margin
    from quadguard.scenario.spec import Mission

    mission = Mission(
        p_d=lambda s, d_a: jnp.zeros(3),
        v_d=lambda s, d_a: jnp.asarray(1.0),
        Omega_a=lambda s: jnp.asarray(5.0),
        Omega_H=lambda s, d_a: jnp.asarray(1.0),
        psi_d=lambda t: jnp.asarray(0.0),
        eps=0.05,
    )
    room = float(admissible_margin(mission, jnp.asarray(0.0), jnp.zeros(3), r_max=10.0, n=1001))
    assert room == pytest.approx(-2.0, abs=1e-2)


def _straight_mission(Omega_H=2.0, Omega_a=1.0):
    from quadguard.scenario.spec import Mission

    return Mission(
        p_d=lambda s, d_a: jnp.zeros(3),
        v_d=lambda s, d_a: jnp.asarray(1.0),
        Omega_a=lambda s: jnp.asarray(Omega_a),
        Omega_H=lambda s, d_a: jnp.asarray(Omega_H),
        psi_d=lambda t: jnp.asarray(0.0),
        eps=0.05,
    )


def _balance_on_the_x_axis(mission, p_a, lo, hi):
    """The point (x, 0, 0) in (lo, hi) where the x-component of grad_p V_p vanishes (bisection)."""
    s = jnp.asarray(0.0)
    gx = lambda x: float(barrier.barrier_gradients(mission, s, jnp.array([x, 0.0, 0.0]), p_a).G_2[0])
    assert gx(lo) * gx(hi) < 0
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if gx(lo) * gx(mid) > 0 else (lo, mid)
    return jnp.array([0.5 * (lo + hi), 0.0, 0.0])


def test_the_composite_barrier_has_a_local_minimum_when_p_d_lies_between_vehicle_and_attacker():
    """p_d = 0, attacker at (3, 0, 0), vehicle on the far side of p_d (x < 0): the tube's
    pull towards p_d and the attacker's push cancel at a point where V_p > 0, and there
    the Hessian of V_p in p is positive definite: a spurious local minimum, where no
    velocity gives Step 1's decrease. The sideways curvature is |G_e| (1/d_e - 1/d_a)."""
    mission = _straight_mission()
    p_a = jnp.array([3.0, 0.0, 0.0])
    p_star = _balance_on_the_x_axis(mission, p_a, -1.9, -0.1001)
    cp = barrier.critical_point(mission, jnp.asarray(0.0), p_star, p_a)
    assert float(cp.balance) < 1e-9 and float(cp.V_p) > 0.1
    eig = np.asarray(cp.hessian_eigenvalues)
    assert eig.min() > 0
    assert float(cp.alignment) == pytest.approx(1.0)
    # the sideways eigenvalue is |G_e| (1/d_e - 1/d_a)
    d_e, d_a = float(-p_star[0]), float(3.0 - p_star[0])
    G_e = float(jnp.linalg.norm(jax.grad(lambda p_: 0.5 * barrier.eta_e(jnp.linalg.norm(p_), 2.0, 0.05) ** 2)(p_star)))
    assert eig[0] == pytest.approx(G_e * (1 / d_e - 1 / d_a), rel=1e-6)


def test_with_the_attacker_behind_the_two_pulls_add_up():
    """Vehicle between p_d and the attacker (pursuit from behind): the pulls point the
    same way, so V_p has no critical point on that side and the balance is 1."""
    mission = _straight_mission()
    p_a = jnp.array([-3.0, 0.0, 0.0])
    for x in np.linspace(-1.9, -0.11, 25):
        cp = barrier.critical_point(mission, jnp.asarray(0.0), jnp.array([x, 0.0, 0.0]), p_a)
        assert float(cp.balance) == pytest.approx(1.0, abs=1e-12)
        assert float(cp.alignment) == pytest.approx(-1.0)
