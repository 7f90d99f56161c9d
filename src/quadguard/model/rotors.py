"""Four rotors between the controller's (F, tau) and the rigid body: allocation,
first-order motor lag and per-rotor thrust limits.

Body frame of the paper: x forward, y right, z down; each rotor pushes along -z_b. A
rotor at (x_i, y_i) with thrust T_i gives the moment (x_i, y_i, 0) x (0, 0, -T_i) =
(-y_i T_i, x_i T_i, 0), and its drag a yaw moment s_i k_tau T_i (s_i = +-1, its sense
of rotation). So ``(F, tau) = A T`` with::

    A = [[1, ..., 1], [-y_i], [x_i], [s_i k_tau]]

for the ``"+"`` layout (rotors front, right, back, left at distance ``arm``) and the
``"x"`` layout (front-right, back-right, back-left, front-left, at 45 degrees). A is
invertible for both, so a command is allocated as ``T_cmd = clip(A^-1 (F, tau), 0,
T_max)``, each rotor follows its command with the lag ``T' = (T_cmd - T) / tau_m``, and
the body receives ``A T``. With a rotor model the plant's total-thrust and torque limits
are not used: the per-rotor limit replaces them. The controllers know none of this.
"""

from __future__ import annotations

from typing import Literal

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from quadguard.model.rigid_body import f64

Scalar = Float[Array, ""]
Vec3 = Float[Array, "3"]
Vec4 = Float[Array, "4"]

Layout = Literal["x", "+"]


class Rotors(eqx.Module):
    """Attributes:
    layout: ``"x"`` or ``"+"``.
    arm: distance of each rotor from the centre, m.
    k_tau: yaw moment per newton of thrust (the ratio of the drag and thrust
        coefficients), m.
    time_constant: the motor lag tau_m, s (> 0).
    T_max: the largest thrust of one rotor, N.
    """

    layout: Layout = eqx.field(static=True)
    arm: Scalar = eqx.field(converter=f64)
    k_tau: Scalar = eqx.field(converter=f64)
    time_constant: Scalar = eqx.field(converter=f64)
    T_max: Scalar = eqx.field(converter=f64)

    def positions(self) -> tuple[Vec4, Vec4, Vec4]:
        """``(x_i, y_i, s_i)`` of the four rotors."""
        a = self.arm
        if self.layout == "+":  # front, right, back, left
            x = jnp.stack([a, 0.0 * a, -a, 0.0 * a])
            y = jnp.stack([0.0 * a, a, 0.0 * a, -a])
        else:  # front-right, back-right, back-left, front-left
            c = a / jnp.sqrt(2.0)
            x = jnp.stack([c, -c, -c, c])
            y = jnp.stack([c, c, -c, -c])
        s = jnp.array([1.0, -1.0, 1.0, -1.0])  # opposite rotors turn the same way
        return x, y, s

    def allocation(self) -> Float[Array, "4 4"]:
        """``A`` of ``(F, tau_x, tau_y, tau_z) = A T``."""
        x, y, s = self.positions()
        return jnp.stack([jnp.ones(4), -y, x, s * self.k_tau])

    def allocate(self, F: Scalar, tau: Vec3) -> Vec4:
        """``A^-1 (F, tau)``: the rotor thrusts that deliver ``(F, tau)``, before the limits."""
        return jnp.linalg.solve(self.allocation(), jnp.concatenate([F[None], tau]))

    def command(self, F: Scalar, tau: Vec3) -> Vec4:
        """The rotor thrusts that deliver ``(F, tau)``, each clipped to ``[0, T_max]``."""
        return jnp.clip(self.allocate(F, tau), 0.0, self.T_max)

    def saturated(self, F: Scalar, tau: Vec3) -> Array:
        """Whether ``(F, tau)`` asks some rotor for a thrust outside ``[0, T_max]``."""
        T = self.allocate(F, tau)
        return jnp.any((T < 0.0) | (T > self.T_max))

    def wrench(self, T: Vec4) -> tuple[Scalar, Vec3]:
        """``(F, tau)`` the body receives from rotor thrusts ``T``."""
        w = self.allocation() @ T
        return w[0], w[1:]

    def lag(self, T: Vec4, T_cmd: Vec4) -> Vec4:
        """``T'`` of the first-order motor model."""
        return (T_cmd - T) / self.time_constant

    def __check_init__(self):
        if self.layout not in ("x", "+"):
            raise ValueError(f"Rotors.layout must be 'x' or '+'; got {self.layout!r}")
