"""Thrust/attitude extraction and the adaptive attitude loop (Steps 3-4, Appendices C-D).

Every position controller in quadguard produces a thrust vector ``u = F R_d e_z``
(N). This module turns it into the thrust ``F`` and the desired attitude
``Theta_d`` (eqs 56-59) and tracks ``Theta_d`` with the adaptive torque law of
eqs (40)-(43), which needs no knowledge of ``J``.

Two forms of the stabilising function are selectable:

* ``command_filter=None`` - **as printed**: ``z_Theta = Theta - Theta_d``,
  ``alpha_Theta = -(K_Theta + nu/2) z_Theta`` (60); ``Thetadot_d`` is an unknown
  bounded term absorbed by ``nu`` and by ``muhat_J``, with Xi of (63).
* ``command_filter=w`` - **deviation D2** (docs/deviations.md): a critically damped
  second-order command filter ``Theta_c'' = w^2 (Theta_d - Theta_c) - 2 w Theta_c'``
  provides ``Theta_c`` and its exact derivatives; ``z_Theta = Theta - Theta_c``,
  ``alpha_Theta = Theta_c' - (K_Theta + nu/2) z_Theta``, and since
  ``alpha_Theta'`` is now known, Xi bounds ``|Psi alpha_Theta'|`` directly.

Optionally (deviation D3) ``rhohat_J`` is kept non-negative by projection, which
the proof of (40)-(43) needs and the sigma-modified law (42) alone does not give.

Optionally (deviation D17) the adaptation integrates only the torque the mixer
delivers: :meth:`AttitudeLoop.gate` scales the error-driven parts of (42), (43) and
D5's integral by the fraction ``kappa`` of the demanded torque that the actuators
allocate, leaving the sigma-modification as it is. The loop is told ``kappa`` by the
closed loop; it never sees the limits.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from quadguard.model.rigid_body import (
    euler_rate_matrix,
    euler_rate_matrix_inverse,
    euler_rate_matrix_inverse_dot,
)
from quadguard.scenario.spec import AttitudeGains

Scalar = Float[Array, ""]
Vec3 = Float[Array, "3"]


def robust_gain(x_sq: Scalar, eps_r: Scalar) -> Scalar:
    """``x^2 / sqrt(x^2 + eps_r^2)`` of Lemma 2.1 (argument given as x^2)."""
    return x_sq / jnp.sqrt(x_sq + eps_r**2)


class ThrustCommand(NamedTuple):
    F: Scalar  # thrust, N                                  (57)
    Theta_d: Vec3  # desired attitude [phi_d, theta_d, psi_d]   (58), (59)


def extract_attitude(u: Vec3, psi_d: Scalar) -> ThrustCommand:
    """Eqs (57)-(59): F = |u|, phi_d, theta_d from u = F R_d e_z and a desired yaw.

    They invert eq (56) exactly while ``u_3 > 0`` (thrust pointing "up", against
    the +z gravity); ``u_3 <= 0`` is outside the arctan of (59) and is reported by
    the simulation as a diagnostic.
    """
    F = jnp.linalg.norm(u)
    c, s = jnp.cos(psi_d), jnp.sin(psi_d)
    phi_d = jnp.arcsin(jnp.clip((u[0] * s - u[1] * c) / F, -1.0, 1.0))
    theta_d = jnp.arctan((u[0] * c + u[1] * s) / u[2])
    return ThrustCommand(F=F, Theta_d=jnp.stack([phi_d, theta_d, psi_d]))


def thrust_direction(Theta: Vec3) -> Vec3:
    """R(Theta) e_z written out as in eq (56)."""
    phi, theta, psi = Theta
    return jnp.array(
        [
            jnp.cos(phi) * jnp.sin(theta) * jnp.cos(psi) + jnp.sin(phi) * jnp.sin(psi),
            jnp.cos(phi) * jnp.sin(theta) * jnp.sin(psi) - jnp.sin(phi) * jnp.cos(psi),
            jnp.cos(phi) * jnp.cos(theta),
        ]
    )


class AttitudeState(eqx.Module):
    """Adaptive estimates of the attitude loop and the command-filter state.

    With ``command_filter=None`` the filter state is carried but frozen.
    """

    rho_J_hat: Scalar  # estimate of rho_J = 1 / J_lower            (42)
    mu_J_hat: Scalar  # estimate of mu_J of (63)                    (43)
    Theta_c: Vec3  # filtered attitude command
    Theta_c_dot: Vec3  # its derivative
    xi: Vec3  # integral of z_Theta (deviation D5; frozen at 0 without integral action)


class AttitudeSignals(NamedTuple):
    tau: Vec3
    z_Theta: Vec3
    z_omega: Vec3
    Xi: Scalar
    Theta_ref: Vec3  # what the loop tracks: Theta_d (printed) or Theta_c (filtered)
    rho_drive: Scalar  # the error-driven part of (42), n_rho_J (Psi z_omega)^T taubar
    mu_drive: Scalar  # the error-driven part of (43)


def _spectral_norm(A: Float[Array, "3 3"]) -> Scalar:
    """|A|_2, the square root of A^T A's largest eigenvalue (:func:`largest_eigenvalue`)."""
    return jnp.sqrt(largest_eigenvalue(A.T @ A))


def largest_eigenvalue(S: Float[Array, "3 3"]) -> Scalar:
    """The largest eigenvalue of a symmetric 3 x 3 matrix, in closed form (Smith 1961:
    the characteristic cubic of ``B = (S - q I) / p``, ``q = tr S / 3``, solved by the
    trigonometric formula). Equal to ``max(eigvalsh(S))`` to round-off, also where the
    eigenvalues coincide (``S = q I``). The attitude loop evaluates it at every stage of
    every step (Xi of (63)); LAPACK's ``syevd`` for one 3 x 3 matrix cost a few per cent
    of the whole right-hand side."""
    q = jnp.trace(S) / 3.0
    D = S - q * jnp.eye(3)
    p2 = (jnp.sum(jnp.diag(D) ** 2) + 2.0 * (S[0, 1] ** 2 + S[0, 2] ** 2 + S[1, 2] ** 2)) / 6.0
    distinct = p2 > 0.0
    p = jnp.sqrt(jnp.where(distinct, p2, 1.0))
    B = D / p
    det_B = (
        B[0, 0] * (B[1, 1] * B[2, 2] - B[1, 2] * B[2, 1])
        - B[0, 1] * (B[1, 0] * B[2, 2] - B[1, 2] * B[2, 0])
        + B[0, 2] * (B[1, 0] * B[2, 1] - B[1, 1] * B[2, 0])
    )
    phi = jnp.arccos(jnp.clip(0.5 * det_B, -1.0, 1.0)) / 3.0
    return jnp.where(distinct, q + 2.0 * p * jnp.cos(phi), q)


class AttitudeLoop(eqx.Module):
    """The adaptive attitude controller of eqs (40)-(43), (60), (63).

    Attributes:
        command_filter: natural frequency ``w`` (rad/s) of the command filter on
            ``Theta_d`` (deviation D2), or ``None`` for the law as printed.
        rho_projection: keep ``rhohat_J >= 0`` by projection (deviation D3).
        eps_tau: the Lemma 2.1 constant used in (40), (41), (43), or ``None`` to use
            the design's ``eps_r`` as printed (a study knob, see docs/deviations.md).
        rho_min: projection floor for ``rhohat_J`` (D3 uses 0; a positive floor is a
            study knob, see docs/deviations.md).
        integral_damping: integral action on ``z_Theta`` (deviation D5), given as the
            damping ratio ``zeta_I`` of the z_Theta subsystem ``z'' + k z' + k_I z = 0``,
            ``k = K_Theta + nu/2``, so ``k_I = (k / (2 zeta_I))^2``; ``None`` turns it
            off (as printed). Needs the command filter.
        delivery_gate: the adaptation sees only the torque delivered (deviation D17):
            the closed loop passes the delivered fraction to :meth:`gate`. ``False``:
            (42), (43) as printed, integrating whatever the torque demand.
    """

    command_filter: float | None = eqx.field(static=True, default=20.0)
    rho_projection: bool = eqx.field(static=True, default=True)
    eps_tau: float | None = eqx.field(static=True, default=None)
    rho_min: float = eqx.field(static=True, default=0.0)
    integral_damping: float | None = eqx.field(static=True, default=None)
    delivery_gate: bool = eqx.field(static=True, default=False)

    def __check_init__(self):
        if self.integral_damping is not None:
            if self.command_filter is None:
                raise ValueError("AttitudeLoop: integral action (D5) needs the command filter (D2)")
            if not self.integral_damping > 0:
                raise ValueError(f"AttitudeLoop.integral_damping must be positive; got {self.integral_damping!r}")

    def k_I(self, gains: AttitudeGains) -> Scalar:
        """Integral gain of D5, ``k_I = (k / (2 zeta_I))^2`` with ``k = K_Theta + nu/2``
        (0 without integral action)."""
        if self.integral_damping is None:
            return jnp.asarray(0.0)
        return (0.5 * (gains.K_Theta + 0.5 * gains.nu) / self.integral_damping) ** 2

    def init(self, Theta_d0: Vec3, rho_J_hat0: Scalar, mu_J_hat0: Scalar) -> AttitudeState:
        return AttitudeState(
            rho_J_hat=jnp.asarray(rho_J_hat0, dtype=jnp.float64),
            mu_J_hat=jnp.asarray(mu_J_hat0, dtype=jnp.float64),
            Theta_c=jnp.asarray(Theta_d0, dtype=jnp.float64),
            Theta_c_dot=jnp.zeros(3),
            xi=jnp.zeros(3),
        )

    def __call__(
        self,
        Theta: Vec3,
        omega: Vec3,
        Theta_d: Vec3,
        state: AttitudeState,
        gains: AttitudeGains,
        eps_r: Scalar,
    ) -> tuple[AttitudeSignals, AttitudeState]:
        """Torque tau and the time derivative of the loop's state."""
        T = euler_rate_matrix(Theta)
        Psi = euler_rate_matrix_inverse(Theta)
        Thetadot = T @ omega
        Psidot = euler_rate_matrix_inverse_dot(Theta, Thetadot)
        k = gains.K_Theta + 0.5 * gains.nu

        if self.command_filter is None:
            # (60) with Thetadot_d treated as an unknown bounded term.
            Theta_ref = Theta_d
            z_Theta = Theta - Theta_d
            alpha = -k * z_Theta
            # Xi of (63)
            Xi = _spectral_norm(Psi) * (
                jnp.linalg.norm(Psidot @ alpha)
                + jnp.linalg.norm(k * Psi @ Thetadot)
                + jnp.linalg.norm(Psi @ Thetadot) * jnp.linalg.norm(Psi @ alpha)
                + k * _spectral_norm(Psi)
                + 1.0
            )
            Theta_c_dot = jnp.zeros(3)
            Theta_c_ddot = jnp.zeros(3)
        else:
            w = self.command_filter
            Theta_ref = state.Theta_c
            Theta_c_dot = state.Theta_c_dot
            Theta_c_ddot = w**2 * (Theta_d - state.Theta_c) - 2.0 * w * Theta_c_dot
            z_Theta = Theta - state.Theta_c
            k_I = self.k_I(gains)
            alpha = Theta_c_dot - k * z_Theta - k_I * state.xi
            alpha_dot = Theta_c_ddot - k * (Thetadot - Theta_c_dot) - k_I * z_Theta
            # Xi with the now-known alpha_Theta' in place of the Thetadot_d bound.
            Xi = _spectral_norm(Psi) * (
                jnp.linalg.norm(Psidot @ alpha)
                + jnp.linalg.norm(Psi @ alpha_dot)
                + jnp.linalg.norm(Psi @ Thetadot) * jnp.linalg.norm(Psi @ alpha)
                + 1.0
            )

        z_omega = Thetadot - alpha
        if self.eps_tau is not None:
            eps_r = jnp.asarray(self.eps_tau)
        eps2 = eps_r**2
        zXi_sq = (z_omega @ z_omega) * Xi**2
        # (41)
        tau_bar = (
            gains.K_omega * T.T @ z_omega
            + T.T @ z_Theta
            + state.mu_J_hat * (T.T @ z_omega) * Xi**2 / jnp.sqrt(zXi_sq + eps2)
        )
        # (40)
        Psi_z = Psi @ z_omega
        scale_sq = (tau_bar @ tau_bar) * state.rho_J_hat**2
        tau = -Psi_z * scale_sq / jnp.sqrt((Psi_z @ Psi_z) * scale_sq + eps2)
        # (42), (43)
        rho_drive = gains.n_rho_J * (Psi_z @ tau_bar)
        mu_drive = gains.n_mu_J * robust_gain(zXi_sq, eps_r)
        rho_dot, mu_dot = self._adaptation(state, rho_drive, mu_drive, gains)

        state_dot = AttitudeState(
            rho_J_hat=rho_dot,
            mu_J_hat=mu_dot,
            Theta_c=Theta_c_dot,
            Theta_c_dot=Theta_c_ddot,
            xi=z_Theta if self.integral_damping is not None else jnp.zeros(3),
        )
        signals = AttitudeSignals(
            tau=tau,
            z_Theta=z_Theta,
            z_omega=z_omega,
            Xi=Xi,
            Theta_ref=Theta_ref,
            rho_drive=rho_drive,
            mu_drive=mu_drive,
        )
        return signals, state_dot

    def _adaptation(
        self, state: AttitudeState, rho_drive: Scalar, mu_drive: Scalar, gains: AttitudeGains, kappa=None
    ) -> tuple[Scalar, Scalar]:
        """(42), (43): ``rhohat_J'`` (with D3's projection) and ``muhat_J'`` from their
        error-driven parts, those scaled by ``kappa`` for D17 (``None``: as printed)."""
        if kappa is not None:
            rho_drive, mu_drive = kappa * rho_drive, kappa * mu_drive
        rho_dot = rho_drive - gains.sigma_rho_J * state.rho_J_hat
        if self.rho_projection:  # D3: no decrease of rhohat_J at or below its floor
            rho_dot = jnp.where((state.rho_J_hat <= self.rho_min) & (rho_dot < 0.0), 0.0, rho_dot)
        return rho_dot, mu_drive - gains.sigma_mu_J * state.mu_J_hat

    def gate(
        self,
        state: AttitudeState,
        state_dot: AttitudeState,
        rho_drive: Scalar,
        mu_drive: Scalar,
        gains: AttitudeGains,
        kappa: Scalar,
    ) -> AttitudeState:
        """Deviation D17: the loop's state derivative when the actuators deliver the
        fraction ``kappa`` in [0, 1] of the demanded torque. The error-driven parts of
        (42), (43) and D5's integral are scaled by ``kappa``; the sigma-modification is
        not, so under saturation the estimates decay instead of winding up. Where
        ``kappa = 1`` the derivative is ``state_dot``, to the bit. ``rho_drive`` and
        ``mu_drive`` are the :class:`AttitudeSignals` of the same evaluation."""
        rho_dot, mu_dot = self._adaptation(state, rho_drive, mu_drive, gains, kappa)
        gated = dataclasses.replace(state_dot, rho_J_hat=rho_dot, mu_J_hat=mu_dot, xi=kappa * state_dot.xi)
        return jax.tree_util.tree_map(lambda g, d: jnp.where(kappa < 1.0, g, d), gated, state_dot)
