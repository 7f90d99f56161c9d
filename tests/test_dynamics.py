"""The rigid-body model of eqs (1)-(6) and Appendix A."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from quadguard.model import rigid_body as dyn
from quadguard.control.attitude import extract_attitude, thrust_direction

rng = np.random.default_rng(0)


def random_attitudes(n, limit=1.3):
    return [jnp.asarray(rng.uniform(-limit, limit, 3) * np.array([1, 1, 2.4])) for _ in range(n)]


@pytest.mark.parametrize("Theta", random_attitudes(8))
def test_rotation_is_orthogonal_with_unit_determinant(Theta):
    R = dyn.rotation(Theta)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-14)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-14)


@pytest.mark.parametrize("Theta", random_attitudes(8))
def test_T_times_Psi_is_identity(Theta):
    T = dyn.euler_rate_matrix(Theta)
    Psi = dyn.euler_rate_matrix_inverse(Theta)
    np.testing.assert_allclose(T @ Psi, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(Psi @ T, np.eye(3), atol=1e-12)


def test_euler_rates_match_rotation_kinematics():
    """Rdot = R S(omega) for Thetadot = T(Theta) omega: T is the right Euler-rate map."""
    Theta = jnp.array([0.3, -0.4, 1.1])
    omega = jnp.array([0.7, -0.2, 0.5])
    Thetadot = dyn.euler_rate_matrix(Theta) @ omega
    _, Rdot = jax.jvp(dyn.rotation, (Theta,), (Thetadot,))
    R = dyn.rotation(Theta)
    np.testing.assert_allclose(Rdot, R @ dyn.skew(omega), atol=1e-13)


J = jnp.array([[0.109, 0.002, -0.001], [0.002, 0.103, 0.003], [-0.001, 0.003, 0.0625]])


@pytest.mark.parametrize("Theta", random_attitudes(6))
def test_M_is_symmetric_positive_definite(Theta):
    M = dyn.inertia_matrix(Theta, J)
    np.testing.assert_allclose(M, M.T, atol=1e-15)
    assert np.all(np.linalg.eigvalsh(np.asarray(M)) > 0)


@pytest.mark.parametrize("Theta", random_attitudes(6))
def test_Mdot_minus_2C_is_skew(Theta):
    """x^T (Mdot - 2C) x = 0 for every x (Appendix A)."""
    Thetadot = jnp.asarray(rng.normal(size=3))
    _, Mdot = jax.jvp(lambda th: dyn.inertia_matrix(th, J), (Theta,), (Thetadot,))
    C = dyn.coriolis_matrix(Theta, Thetadot, J)
    A = Mdot - 2 * C
    np.testing.assert_allclose(A + A.T, np.zeros((3, 3)), atol=1e-12)
    for _ in range(5):
        x = jnp.asarray(rng.normal(size=3))
        assert abs(float(x @ A @ x)) < 1e-12


@pytest.mark.parametrize("Theta", random_attitudes(6))
def test_euler_lagrange_form_equals_newton_euler(Theta):
    """Eq (6) gives the same Thetaddot as differentiating (2) with omegadot from (3)."""
    omega = jnp.asarray(rng.normal(size=3))
    tau = jnp.asarray(rng.normal(size=3))
    N2 = jnp.asarray(rng.normal(size=3) * 0.1)
    Thetadot = dyn.euler_rate_matrix(Theta) @ omega
    omegadot = dyn.angular_acceleration(omega, tau, J, N2)
    _, Tdot = jax.jvp(dyn.euler_rate_matrix, (Theta,), (Thetadot,))
    Thetaddot_newton = Tdot @ omega + dyn.euler_rate_matrix(Theta) @ omegadot
    Thetaddot_lagrange = dyn.euler_acceleration(Theta, Thetadot, tau, J, N2)
    np.testing.assert_allclose(Thetaddot_lagrange, Thetaddot_newton, rtol=1e-10, atol=1e-10)


def test_euler_lagrange_form_along_a_trajectory():
    """Integrate (2)-(3) and check (6) holds at every point, with Thetaddot from
    finite differences of the integrated Thetadot."""
    import diffrax

    tau_fn = lambda t: jnp.array([0.02 * jnp.sin(t), -0.03 * jnp.cos(2 * t), 0.01])  # noqa: E731
    N2_fn = lambda t: jnp.array([0.01, 0.0, -0.01 * t])  # noqa: E731

    def f(t, y, args):
        Theta, omega = y
        return dyn.euler_rate_matrix(Theta) @ omega, dyn.angular_acceleration(omega, tau_fn(t), J, N2_fn(t))

    ts = jnp.linspace(0.0, 2.0, 201)
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(f), diffrax.Dopri8(), 0.0, 2.0, 1e-3,
        (jnp.array([0.1, -0.2, 0.3]), jnp.array([0.5, 0.4, -0.3])),
        saveat=diffrax.SaveAt(ts=ts), stepsize_controller=diffrax.PIDController(rtol=1e-12, atol=1e-12),
    )
    Theta, omega = sol.ys
    Thetadot = jax.vmap(lambda th, w: dyn.euler_rate_matrix(th) @ w)(Theta, omega)
    h = float(ts[1] - ts[0])
    Thetaddot_fd = (Thetadot[2:] - Thetadot[:-2]) / (2 * h)
    for k in range(1, 200, 17):
        M = dyn.inertia_matrix(Theta[k], J)
        C = dyn.coriolis_matrix(Theta[k], Thetadot[k], J)
        Psi = dyn.euler_rate_matrix_inverse(Theta[k])
        lhs = M @ Thetaddot_fd[k - 1] + C @ Thetadot[k]
        rhs = Psi.T @ J.T @ (tau_fn(ts[k]) + N2_fn(ts[k]))
        np.testing.assert_allclose(lhs, rhs, atol=5e-6)


@pytest.mark.parametrize("seed", range(8))
def test_attitude_extraction_inverts_eq56(seed):
    """(57)-(59) recover F, phi_d, theta_d from u = F R_d e_z (eq 56)."""
    r = np.random.default_rng(seed)
    phi, theta = r.uniform(-1.4, 1.4, 2)
    psi = r.uniform(-np.pi, np.pi)
    F = r.uniform(1.0, 100.0)
    Theta_d = jnp.array([phi, theta, psi])
    u = F * thrust_direction(Theta_d)
    np.testing.assert_allclose(u, F * dyn.rotation(Theta_d)[:, 2], atol=1e-12)
    cmd = extract_attitude(u, jnp.asarray(psi))
    assert float(cmd.F) == pytest.approx(F, rel=1e-13)
    np.testing.assert_allclose(cmd.Theta_d, Theta_d, atol=1e-10)


def test_hover_is_an_equilibrium():
    state = dyn.PlantState(p=jnp.zeros(3), v=jnp.zeros(3), Theta=jnp.zeros(3), omega=jnp.zeros(3))
    d = dyn.plant_vector_field(state, jnp.asarray(4.0 * 9.81), jnp.zeros(3), 4.0, 9.81, J, jnp.zeros(3), jnp.zeros(3))
    for leaf in jax.tree_util.tree_leaves(d):
        np.testing.assert_allclose(leaf, 0.0, atol=1e-14)


def test_the_closed_form_largest_eigenvalue_is_lapacks():
    """The attitude loop's |Psi|_2 (Xi of (63)) from the trigonometric solution of the
    characteristic cubic: LAPACK's largest eigenvalue to round-off, for Psi^T Psi at
    random attitudes, random symmetric matrices, and the repeated-eigenvalue cases."""
    from quadguard.control.attitude import _spectral_norm, largest_eigenvalue

    cases = [dyn.euler_rate_matrix_inverse(T).T @ dyn.euler_rate_matrix_inverse(T) for T in random_attitudes(16)]
    for _ in range(16):
        A = rng.normal(size=(3, 3))
        cases.append(jnp.asarray(A + A.T))
    cases += [jnp.eye(3), 2.5 * jnp.eye(3), jnp.diag(jnp.array([1.0, 1.0, 3.0])), jnp.diag(jnp.array([3.0, 1.0, 1.0]))]
    for S in cases:
        ref = np.max(np.linalg.eigvalsh(np.asarray(S)))
        assert float(largest_eigenvalue(S)) == pytest.approx(ref, rel=1e-13, abs=1e-14)
    Psi = dyn.euler_rate_matrix_inverse(jnp.array([0.4, -0.7, 2.0]))
    assert float(_spectral_norm(Psi)) == pytest.approx(np.linalg.norm(np.asarray(Psi), 2), rel=1e-13)
