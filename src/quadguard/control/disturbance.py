"""A disturbance observer for the translational loop (deviation D8, docs/deviations.md).

The paper's model (1) is ``pdot' = g e_z - (F/m) R e_3 + N_1(t)/m`` with N_1 a bounded
function of time, small on Section VI (0.05-0.15 N on a 4-kg vehicle), and Step 2 covers
it with the robust term ``muhat_m z_v / sqrt(|z_v|^2 + eps_r^2)`` of (24). A real vehicle
feels more: drag on its airspeed ``-c (v - w)``, which on a rotorcraft is mostly rotor
drag, about 1.8 N s/m for the paper's vehicle (RotorPy's coefficients); turbulence then
forces it through the same coefficient, ``c w``, several newtons in light turbulence.
Neither is small, and neither is a function of time alone. What they share is that they
are slow: Dryden turbulence at a few m/s has its corner below 0.1 rad/s, and the drag
changes as fast as the vehicle's velocity.

The observer estimates the whole external acceleration
``d = pdot' - g e_z + (F/m) R e_3`` from the measured velocity and attitude and the
commanded thrust, as a first-order filter of bandwidth ``L`` (no differentiation of v)::

    dhat = zeta + L v,    zeta' = -L zeta - L (L v + g e_z - (F/m) R(Theta) e_3)

so that ``dhat' = L (d - dhat)``. The velocity loop adds ``dhat`` to u/m. Then z_v' of
Step 2 carries ``d - dhat`` where it carried N_1/m: an error that obeys
``dtilde' = -L dtilde + d'``, so ``|dtilde| <= |dtilde(0)| e^{-L t} + sup|d'| / L``. It is
a bounded disturbance, which is all that Step 2 asks of N_1/m, and muhat_m's term covers
it as it covered N_1/m; Theorem 5.1 keeps its form with the bound on the residual in
place of the bound on N_1. What the commanded thrust does not deliver (rotor lag, a
saturated rotor) is part of d too, since F is the command.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from quadguard.model.rigid_body import translational_acceleration

Vec3 = Float[Array, "3"]
Scalar = Float[Array, ""]


class DisturbanceObserver(eqx.Module):
    """Attributes:
    bandwidth: ``L``, rad/s.
    """

    bandwidth: float = eqx.field(static=True, default=2.0)

    def __check_init__(self):
        if not self.bandwidth > 0:
            raise ValueError(f"DisturbanceObserver.bandwidth must be positive; got {self.bandwidth!r}")

    def init(self, v0: Vec3) -> Vec3:
        """``zeta(0)`` for ``dhat(0) = 0``."""
        return -self.bandwidth * jnp.asarray(v0, dtype=jnp.float64)

    def estimate(self, zeta: Vec3, v: Vec3) -> Vec3:
        """``dhat = zeta + L v``, m/s^2."""
        return zeta + self.bandwidth * v

    def __call__(self, zeta: Vec3, v: Vec3, Theta: Vec3, F: Scalar, m: Scalar, g: Scalar) -> Vec3:
        """``zeta'`` given the measured v, Theta and the commanded thrust F."""
        L = self.bandwidth
        model = translational_acceleration(Theta, F, m, g, jnp.zeros(3))  # eq (1) without N_1
        return -L * zeta - L * (L * v + model)
