"""Quadrotor rigid-body dynamics: eqs (1)-(6) and Appendix A of Jin & Hu.

Frame convention (the paper's): the inertial z axis points *down*, gravity is
``+g e_z`` and the thrust acts along ``-R e_z``, so a climbing vehicle has a
decreasing ``z``.

State ``(p, v, Theta, omega)``:

* ``p``      position in the inertial frame, m                        (eq 1)
* ``v``      ``pdot``, m/s
* ``Theta``  Euler angles ``[phi, theta, psi]`` (ZYX convention), rad  (eq 2)
* ``omega``  body angular rate, rad/s                                   (eq 3)

Equations::

    m pddot   = -F R(Theta) e_z + m g e_z + N_1(t)                       (1)
    Thetadot  = T(Theta) omega                                           (2)
    J omegadot + S(omega) J omega = tau + N_2(t)                         (3)

and the Euler-Lagrange form of Appendix A, with ``Psi = T^{-1}``::

    M(Theta) Thetaddot + C(Theta, Thetadot) Thetadot
        = Psi^T J^T tau + Psi^T J^T N_2                                  (6), (50)
    M = Psi^T J^T J Psi                                                   (51)
    C = Psi^T J^T S(Psi Thetadot) J Psi + Psi^T J^T J Psidot              (52)

Everything is a pure function of explicit arguments; nothing here knows about
controllers or scenarios.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

Vec3 = Float[Array, "3"]
Mat3 = Float[Array, "3 3"]

E_Z = jnp.array([0.0, 0.0, 1.0])


class PlantState(eqx.Module):
    """Rigid-body state of the quadrotor (eqs 1-3)."""

    p: Vec3  # position, m
    v: Vec3  # velocity pdot, m/s
    Theta: Vec3  # Euler angles [phi, theta, psi], rad
    omega: Vec3  # body rates, rad/s


def f64(x):
    """``x`` as a float64 array: the converter of every physical field of the models."""
    return jnp.asarray(x, dtype=jnp.float64)


def skew(v: Vec3) -> Mat3:
    """Cross-product operator S(v): ``skew(a) @ b == cross(a, b)``."""
    return jnp.array(
        [
            [0.0, -v[2], v[1]],
            [v[2], 0.0, -v[0]],
            [-v[1], v[0], 0.0],
        ]
    )


def rotation(Theta: Vec3) -> Mat3:
    """Rotation matrix R(Theta) of eq (4), body to inertial, ZYX Euler angles."""
    phi, theta, psi = Theta
    cf, sf = jnp.cos(phi), jnp.sin(phi)
    ct, st = jnp.cos(theta), jnp.sin(theta)
    cp, sp = jnp.cos(psi), jnp.sin(psi)
    return jnp.array(
        [
            [ct * cp, sf * st * cp - cf * sp, cf * st * cp + sf * sp],
            [ct * sp, sf * st * sp + cf * cp, cf * st * sp - sf * cp],
            [-st, sf * ct, cf * ct],
        ]
    )


def euler_rate_matrix(Theta: Vec3) -> Mat3:
    """T(Theta) of eq (5): ``Thetadot = T(Theta) omega``. Singular at theta = +-pi/2."""
    phi, theta, _ = Theta
    cf, sf = jnp.cos(phi), jnp.sin(phi)
    ct, tt = jnp.cos(theta), jnp.tan(theta)
    return jnp.array(
        [
            [1.0, sf * tt, cf * tt],
            [0.0, cf, -sf],
            [0.0, sf / ct, cf / ct],
        ]
    )


def euler_rate_matrix_inverse(Theta: Vec3) -> Mat3:
    """Psi(Theta) = T(Theta)^{-1} of eq (48): ``omega = Psi(Theta) Thetadot``.

    Written in closed form (the standard ZYX body-rate map), which is exactly the
    inverse of :func:`euler_rate_matrix` wherever ``cos(theta) != 0``.
    """
    phi, theta, _ = Theta
    cf, sf = jnp.cos(phi), jnp.sin(phi)
    ct, st = jnp.cos(theta), jnp.sin(theta)
    return jnp.array(
        [
            [1.0, 0.0, -st],
            [0.0, cf, sf * ct],
            [0.0, -sf, cf * ct],
        ]
    )


def euler_rate_matrix_inverse_dot(Theta: Vec3, Thetadot: Vec3) -> Mat3:
    """Psidot = d/dt Psi(Theta(t)), by forward-mode differentiation along Thetadot."""
    _, Psidot = jax.jvp(euler_rate_matrix_inverse, (Theta,), (Thetadot,))
    return Psidot


def inertia_matrix(Theta: Vec3, J: Mat3) -> Mat3:
    """M(Theta) = Psi^T J^T J Psi of eq (51)."""
    Psi = euler_rate_matrix_inverse(Theta)
    return Psi.T @ J.T @ J @ Psi


def coriolis_matrix(Theta: Vec3, Thetadot: Vec3, J: Mat3) -> Mat3:
    """C(Theta, Thetadot) of eq (52)."""
    Psi = euler_rate_matrix_inverse(Theta)
    Psidot = euler_rate_matrix_inverse_dot(Theta, Thetadot)
    return Psi.T @ J.T @ skew(Psi @ Thetadot) @ J @ Psi + Psi.T @ J.T @ J @ Psidot


def translational_acceleration(
    Theta: Vec3, F: Float[Array, ""], m: Float[Array, ""], g: Float[Array, ""], N1: Vec3
) -> Vec3:
    """pddot from eq (1)."""
    return g * E_Z - F * rotation(Theta)[:, 2] / m + N1 / m


def angular_acceleration(omega: Vec3, tau: Vec3, J: Mat3, N2: Vec3) -> Vec3:
    """omegadot from eq (3)."""
    return jnp.linalg.solve(J, tau + N2 - skew(omega) @ (J @ omega))


def euler_acceleration(Theta: Vec3, Thetadot: Vec3, tau: Vec3, J: Mat3, N2: Vec3) -> Vec3:
    """Thetaddot from the Euler-Lagrange form (6): M Thetaddot = Psi^T J^T (tau + N2) - C Thetadot."""
    Psi = euler_rate_matrix_inverse(Theta)
    rhs = Psi.T @ J.T @ (tau + N2) - coriolis_matrix(Theta, Thetadot, J) @ Thetadot
    return jnp.linalg.solve(inertia_matrix(Theta, J), rhs)


def plant_vector_field(
    state: PlantState,
    F: Float[Array, ""],
    tau: Vec3,
    m: Float[Array, ""],
    g: Float[Array, ""],
    J: Mat3,
    N1: Vec3,
    N2: Vec3,
) -> PlantState:
    """Time derivative of the rigid-body state under thrust F and torque tau (eqs 1-3)."""
    return PlantState(
        p=state.v,
        v=translational_acceleration(state.Theta, F, m, g, N1),
        Theta=euler_rate_matrix(state.Theta) @ state.omega,
        omega=angular_acceleration(state.omega, tau, J, N2),
    )
