"""The exact small-QP solver (control/qp.py): its answer satisfies the KKT conditions of
the QP it states, which for a strictly convex QP characterise the unique minimiser; its
forward-mode derivative is the derivative of that minimiser."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from quadguard.control.qp import project_rows


def _random_qp(seed):
    r = np.random.default_rng(seed)
    n, m = 4, int(r.integers(1, 4))
    w = np.where(r.random(m) < 0.5, np.inf, r.uniform(0.1, 10.0, m))
    return jnp.asarray(r.normal(size=n)), jnp.asarray(r.normal(size=(m, n))), jnp.asarray(r.normal(size=m)), jnp.asarray(w)


@pytest.mark.parametrize("seed", range(40))
def test_solution_satisfies_the_kkt_conditions(seed):
    x0, A, b, w = _random_qp(seed)
    sol = project_rows(x0, A, b, w)
    lam, delta = np.asarray(sol.multipliers), np.asarray(sol.slack)
    x = np.asarray(sol.x)
    # stationarity in x: x - x0 + A^T lam = 0; in delta: w delta - lam = 0 (soft rows)
    np.testing.assert_allclose(x, np.asarray(x0) - np.asarray(A).T @ lam, atol=1e-10)
    soft = np.isfinite(np.asarray(w))
    np.testing.assert_allclose(delta[soft] * np.asarray(w)[soft], lam[soft], atol=1e-10)
    assert np.all(delta[~soft] == 0.0)
    # primal feasibility, dual feasibility, complementary slackness
    row = np.asarray(A) @ x - np.asarray(b) - delta
    assert np.all(row <= 1e-9)
    assert np.all(lam >= 0.0)
    np.testing.assert_allclose(lam * row, 0.0, atol=1e-9)


def test_a_feasible_point_is_returned_unchanged():
    x0 = jnp.array([0.1, 0.2])
    sol = project_rows(x0, jnp.array([[1.0, 0.0], [0.0, 1.0]]), jnp.array([1.0, 1.0]))
    np.testing.assert_array_equal(sol.x, x0)
    assert not bool(jnp.any(sol.active))


def test_opposed_rows_give_way_on_the_soft_one():
    """x <= -1 (hard) and -x <= -1 (soft, weight w): infeasible together; the hard row
    holds exactly and the soft one is given up by the slack that balances the two costs."""
    A = jnp.array([[1.0], [-1.0]])
    b = jnp.array([-1.0, -1.0])
    sol = project_rows(jnp.array([0.0]), A, b, jnp.array([jnp.inf, 4.0]))
    assert float(sol.x[0]) == pytest.approx(-1.0)
    assert float(sol.slack[1]) == pytest.approx(2.0)  # -x - (-1) = 2 at x = -1
    assert float(sol.slack[0]) == 0.0


def test_forward_derivative_matches_finite_differences():
    x0, A, b, w = _random_qp(3)
    f = lambda x0_, b_: project_rows(x0_, A, b_, w).x  # noqa: E731
    J_x, J_b = jax.jacfwd(f, argnums=(0, 1))(x0, b)
    h = 1e-6
    for i in range(x0.shape[0]):
        e = jnp.zeros_like(x0).at[i].set(h)
        np.testing.assert_allclose((f(x0 + e, b) - f(x0 - e, b)) / (2 * h), J_x[:, i], atol=1e-6)
    for i in range(b.shape[0]):
        e = jnp.zeros_like(b).at[i].set(h)
        np.testing.assert_allclose((f(x0, b + e) - f(x0, b - e)) / (2 * h), J_b[:, i], atol=1e-6)


# --- capped soft rows (a Huber penalty): the tube row of D7 under D12 ----------------


def _random_capped_qp(seed):
    x0, A, b, w = _random_qp(seed)
    r = np.random.default_rng(1000 + seed)
    cap = np.where(np.isfinite(np.asarray(w)) & (r.random(A.shape[0]) < 0.8), r.uniform(0.05, 1.0, A.shape[0]), np.inf)
    return x0, A, b - 1.0, w, jnp.asarray(cap)  # b lowered, so that caps bind often


@pytest.mark.parametrize("seed", range(40))
def test_capped_solution_satisfies_the_huber_kkt_conditions(seed):
    """lambda_i = min(w_i delta_i, c_i) on a soft row: below its cap the row is the
    quadratic one (w delta = lambda), at its cap it is saturated (w delta >= c, delta
    its violation); stationarity, feasibility and complementarity as before."""
    x0, A, b, w, cap = _random_capped_qp(seed)
    sol = project_rows(x0, A, b, w, cap)
    lam, delta, x = np.asarray(sol.multipliers), np.asarray(sol.slack), np.asarray(sol.x)
    A_, b_, w_, c_ = np.asarray(A), np.asarray(b), np.asarray(w), np.asarray(cap)
    np.testing.assert_allclose(x, np.asarray(x0) - A_.T @ lam, atol=1e-10)
    soft = np.isfinite(w_)
    assert np.all(lam[soft] <= c_[soft] + 1e-10)
    free = soft & (lam < c_ - 1e-10)
    np.testing.assert_allclose(delta[free] * w_[free], lam[free], atol=1e-10)
    sat = soft & ~free
    assert np.all(delta[sat] * w_[sat] >= c_[sat] - 1e-9)
    assert np.all(delta[~soft] == 0.0)
    row = A_ @ x - b_ - delta
    assert np.all(row <= 1e-9) and np.all(lam >= 0.0)
    np.testing.assert_allclose(lam * row, 0.0, atol=1e-9)


@pytest.mark.parametrize("seed", range(12))
def test_capped_solution_is_the_minimiser_of_the_huber_objective(seed):
    """Against a general solver on the problem as stated: min 1/2 |x - x0|^2 + sum psi(max(0,
    a x - b)) over the hard rows' polytope (psi the Huber penalty)."""
    from scipy.optimize import minimize

    x0, A, b, w, cap = (np.asarray(v) for v in _random_capped_qp(seed))
    soft = np.isfinite(w)

    def psi(d, wi, ci):
        cf = np.where(np.isfinite(ci), ci, 0.0)  # an infinite cap: the quadratic penalty
        return np.where(~np.isfinite(ci) | (wi * d <= ci), 0.5 * wi * d**2, cf * d - cf**2 / (2 * wi))

    def f(x):
        d = np.maximum(A[soft] @ x - b[soft], 0.0)
        return 0.5 * np.sum((x - x0) ** 2) + np.sum(psi(d, w[soft], cap[soft]))

    cons = [{"type": "ineq", "fun": (lambda x, i=i: b[i] - A[i] @ x)} for i in np.flatnonzero(~soft)]
    ref = minimize(f, x0, constraints=cons, method="SLSQP", options={"ftol": 1e-14, "maxiter": 500})
    sol = project_rows(jnp.asarray(x0), jnp.asarray(A), jnp.asarray(b), jnp.asarray(w), jnp.asarray(cap))
    # SLSQP may end a hair outside the hard rows (1e-8 on seed 11, with scipy 1.17), where
    # f is lower; by weak duality f(x*) <= f(x) + lambda*^T (A x - b) for every x, so its
    # value is credited with our multipliers times its violation
    lam_hard = np.asarray(sol.multipliers)[~soft]
    violation = np.maximum(A[~soft] @ ref.x - b[~soft], 0.0)
    assert f(np.asarray(sol.x)) <= ref.fun + lam_hard @ violation + 1e-9
    np.testing.assert_allclose(np.asarray(sol.x), ref.x, atol=1e-5)


def test_a_capped_row_pulls_at_most_its_cap_however_far_its_bound_falls():
    """A soft row against a nearly opposite hard row (the tube row against safety, 170
    degrees apart): with the quadratic penalty x runs off along the gap between them as
    the soft bound falls; with a cap, x stops moving, and its derivative in that bound
    is zero."""
    th = np.deg2rad(170.0)
    A = jnp.array([[1.0, 0.0], [np.cos(th), np.sin(th)]])
    x0, w, cap = jnp.zeros(2), jnp.array([1.0, jnp.inf]), jnp.array([0.5, jnp.inf])
    far = [float(jnp.linalg.norm(project_rows(x0, A, jnp.array([-bb, 0.0]), w).x)) for bb in (1.0, 10.0, 100.0)]
    assert far[2] > 40.0 * far[0]  # the quadratic pull grows with the bound
    capped = [project_rows(x0, A, jnp.array([-bb, 0.0]), w, cap).x for bb in (10.0, 100.0)]
    np.testing.assert_allclose(capped[0], capped[1], atol=1e-12)
    assert float(jnp.linalg.norm(capped[0])) <= 2 * 0.5 + 1e-12
    J = jax.jacfwd(lambda bb: project_rows(x0, A, jnp.array([bb, 0.0]), w, cap).x)(-10.0)
    np.testing.assert_array_equal(np.asarray(J), 0.0)


def test_infinite_caps_are_the_quadratic_penalty_bitwise():
    for seed in range(10):
        x0, A, b, w = _random_qp(seed)
        plain = project_rows(x0, A, b, w)
        capped = project_rows(x0, A, b, w, jnp.full(A.shape[0], jnp.inf))
        np.testing.assert_array_equal(np.asarray(plain.x), np.asarray(capped.x))
        np.testing.assert_array_equal(np.asarray(plain.slack), np.asarray(capped.slack))


def test_rows_that_cannot_saturate_are_not_enumerated_and_the_answer_is_unchanged():
    """With the caps and weights known at trace time (as the controllers pass them), a
    hard or uncapped row has two states instead of three: D12's two rows take 6 states,
    not 9, and the answer equals that of the full enumeration (caps traced)."""
    for seed in range(12):
        x0, A, b, w, cap = _random_capped_qp(seed)
        full = jax.jit(project_rows)(x0, A, b, w, cap)  # caps traced: 3^m states
        w_np, cap_np = np.asarray(w), np.asarray(cap)  # known at trace time
        pruned = jax.jit(lambda x0, A, b: project_rows(x0, A, b, w_np, cap_np))(x0, A, b)
        for a, c in zip(full, pruned):
            np.testing.assert_allclose(np.asarray(a), np.asarray(c), rtol=1e-13, atol=1e-13)
    x0, A, b = jnp.zeros(3), jnp.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]), jnp.array([-1.0, -1.0])
    w, cap = np.array([4.0, np.inf]), np.array([1.0, np.inf])  # D12: a capped soft row and a hard one

    def size(f, *args):
        return len(jax.make_jaxpr(f)(*args).eqns)

    pruned = size(lambda x0, A, b: project_rows(x0, A, b, w, cap), x0, A, b)
    full = size(lambda x0, A, b, w, cap: project_rows(x0, A, b, w, cap), x0, A, b, jnp.asarray(w), jnp.asarray(cap))
    plain = size(lambda x0, A, b: project_rows(x0, A, b, w), x0, A, b)
    assert plain < pruned < full

