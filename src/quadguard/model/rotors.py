"""Four rotors between the controller's (F, tau) and the rigid body: allocation,
first-order motor lag and per-rotor thrust limits.

Body frame of the paper: x forward, y right, z down; each rotor pushes along -z_b. A
rotor at (x_i, y_i) with thrust T_i gives the moment (x_i, y_i, 0) x (0, 0, -T_i) =
(-y_i T_i, x_i T_i, 0), and its drag a yaw moment s_i k_tau T_i (s_i = +-1, its sense
of rotation). So ``(F, tau) = A T`` with::

    A = [[1, ..., 1], [-y_i], [x_i], [s_i k_tau]]

for the ``"+"`` layout (rotors front, right, back, left at distance ``arm``) and the
``"x"`` layout (front-right, back-right, back-left, front-left, at 45 degrees). A is
invertible for both. Each rotor follows its command with the lag ``T' = (T_cmd - T) /
tau_m``, and the body receives ``A T``. With a rotor model the plant's total-thrust and
torque limits are not used: the per-rotor limit replaces them. The controllers know none
of this.

**The mixer** turns ``(F, tau)`` into the rotor commands ``T_cmd``; it is the vehicle's
(its flight stack's), not the controller's. Two are modelled:

* ``"clip"``: ``T_cmd = clip(A^-1 (F, tau), 0, T_max)``, each rotor on its own. Where a
  torque asks more than the rotors have, the clipped rotors lose thrust that the others
  do not make up: a torque transient becomes a loss of collective thrust (a 16-N m demand
  on the paper's vehicle takes it from 48 N to 15-25 N, docs/deviations.md, section 8).
* ``"priority"``: thrust first, then roll and pitch, then yaw (flight stacks' mixers
  desaturate in a similar order; PX4's, for one, gives up yaw before roll and pitch,
  though it may also move the collective thrust, which this one never does). With
  ``T_F = A^-1 (clip(F, 0, 4 T_max), 0, 0, 0)``, ``T_rp = A^-1 (0, tau_x, tau_y, 0)``
  and ``T_y = A^-1 (0, 0, 0, tau_z)``::

      T_cmd = T_F + alpha T_rp + beta T_y,

  ``alpha`` the largest scale in [0, 1] for which some ``beta`` in [0, 1] keeps every
  rotor in ``[0, T_max]``, then ``beta`` the largest with that ``alpha``. An achievable
  demand is delivered as it is (``alpha = beta = 1``); one that is not keeps its
  collective thrust and the direction of its roll-pitch torque, and gives up yaw first.
* ``"uniform"``: the thrust kept as in ``"priority"``, and the whole torque scaled by
  the largest ``alpha`` in [0, 1] that keeps every rotor in range,
  ``T_cmd = T_F + alpha (T_rp + T_y)``, so the delivered torque is ``alpha tau``: the
  demand's direction in all three axes (Betaflight's mixer, for one, scales its
  roll-pitch-yaw mix as a whole). No axis is starved for another, and the attitude
  loop's decrease term ``-(Psi z_omega)^T tau`` keeps its sign and its proportions
  (docs/deviations.md, section 7).
"""

from __future__ import annotations

from typing import Literal, get_args

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from quadguard.model.rigid_body import f64

Scalar = Float[Array, ""]
Vec3 = Float[Array, "3"]
Vec4 = Float[Array, "4"]

Layout = Literal["x", "+"]
Mixer = Literal["clip", "priority", "uniform"]
MIXERS: tuple[str, ...] = get_args(Mixer)


class Rotors(eqx.Module):
    """Attributes:
    layout: ``"x"`` or ``"+"``.
    arm: distance of each rotor from the centre, m.
    k_tau: yaw moment per newton of thrust (the ratio of the drag and thrust
        coefficients), m.
    time_constant: the motor lag tau_m, s (> 0).
    T_max: the largest thrust of one rotor, N.
    mixer: ``"clip"``, ``"priority"`` or ``"uniform"`` (module docstring).
    """

    layout: Layout = eqx.field(static=True)
    arm: Scalar = eqx.field(converter=f64)
    k_tau: Scalar = eqx.field(converter=f64)
    time_constant: Scalar = eqx.field(converter=f64)
    T_max: Scalar = eqx.field(converter=f64)
    mixer: Mixer = eqx.field(static=True, default="clip")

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
        """The rotor commands of the mixer for ``(F, tau)``, each in ``[0, T_max]``."""
        if self.mixer == "clip":
            return jnp.clip(self.allocate(F, tau), 0.0, self.T_max)
        zero = jnp.zeros(())
        wrenches = jnp.stack(  # columns: the thrust, the roll-pitch moment, the yaw moment
            [
                jnp.stack([jnp.clip(F, 0.0, 4.0 * self.T_max), zero, zero, zero]),
                jnp.stack([zero, tau[0], tau[1], zero]),
                jnp.stack([zero, zero, zero, tau[2]]),
            ],
            axis=1,
        )
        T_F, T_rp, T_y = jnp.linalg.solve(self.allocation(), wrenches).T
        if self.mixer == "uniform":
            alpha = self._largest_scale(T_F, T_rp + T_y)
            return jnp.clip(T_F + alpha * (T_rp + T_y), 0.0, self.T_max)
        alpha, beta = self._priority_scales(T_F, T_rp, T_y)
        return jnp.clip(T_F + alpha * T_rp + beta * T_y, 0.0, self.T_max)

    def _largest_scale(self, base: Vec4, d: Vec4) -> Scalar:
        """The largest ``a`` in [0, 1] with every rotor of ``base + a d`` in [0, T_max]
        (``base`` in range)."""
        room = jnp.where(d > 0, self.T_max - base, -base)  # signed room along d
        ratio = jnp.where(d == 0, jnp.inf, room / jnp.where(d == 0, 1.0, d))
        return jnp.clip(jnp.min(ratio), 0.0, 1.0)

    def _priority_scales(self, T_F: Vec4, T_rp: Vec4, T_y: Vec4) -> tuple[Scalar, Scalar]:
        """``(alpha, beta)``, lexicographically largest in [0, 1]^2 with every rotor of
        ``T_F + alpha T_rp + beta T_y`` in [0, T_max] (``T_F`` in range).

        Fourier-Motzkin: each rotor with ``y_i = (T_y)_i != 0`` bounds beta between two
        lines in alpha, ``L_i(alpha) <= beta <= U_i(alpha)`` (with ``0 <= beta <= 1``
        as one more pair); a rotor with ``y_i = 0`` bounds alpha alone. The alphas with
        some feasible beta are those with ``L_i <= U_j`` for every pair, an interval
        from 0, so alpha is the least of the pairs' upper ends, and beta is
        ``min_j U_j(alpha)``."""
        lo, hi = -T_F, self.T_max - T_F  # r_i alpha + y_i beta in [lo_i, hi_i]
        scale = jnp.max(jnp.abs(T_y))
        has_y = jnp.abs(T_y) > 1e-12 * (1.0 + scale)
        y = jnp.where(has_y, T_y, 1.0)
        # beta >= p_i + q_i alpha (lower) and beta <= P_i + Q_i alpha (upper), per rotor
        b_lo, b_hi = jnp.where(y > 0, lo, hi) / y, jnp.where(y > 0, hi, lo) / y
        q = -T_rp / y
        big = jnp.inf
        p = jnp.concatenate([jnp.where(has_y, b_lo, -big), jnp.zeros(1)])
        P = jnp.concatenate([jnp.where(has_y, b_hi, big), jnp.ones(1)])
        qa = jnp.concatenate([jnp.where(has_y, q, 0.0), jnp.zeros(1)])
        # L_i <= U_j:  (q_i - q_j) alpha <= P_j - p_i, binding where q_i > q_j
        slope = qa[:, None] - qa[None, :]
        room = P[None, :] - p[:, None]
        pairs = jnp.where(slope > 0, room / jnp.where(slope > 0, slope, 1.0), big)
        # rotors without yaw bound alpha alone: r_i alpha in [lo_i, hi_i]
        alone = self._largest_scale(T_F, jnp.where(has_y, 0.0, T_rp))
        alpha = jnp.minimum(jnp.clip(jnp.min(pairs), 0.0, 1.0), alone)
        beta = jnp.clip(jnp.min(P + qa * alpha), 0.0, 1.0)
        return alpha, beta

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
        if self.layout not in get_args(Layout):
            raise ValueError(f"Rotors.layout must be 'x' or '+'; got {self.layout!r}")
        if self.mixer not in MIXERS:
            raise ValueError(f"Rotors.mixer must be one of {MIXERS}; got {self.mixer!r}")
