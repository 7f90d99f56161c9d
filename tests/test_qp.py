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
