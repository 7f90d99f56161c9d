"""The "attacker": p_a' = v_a(Z_a) with Z_a = p - p_a (Assumption 2.4).

The law is known to the simulator and *unknown* to the controllers, which only
measure ``p_a`` (the composite-barrier controller learns ``v_a`` with an RBF network).
Any JAX callable ``Z_a -> v_a`` works; parameterised laws are ``eqx.Module``s so that
their coefficients are pytree leaves a sweep can vary.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float


class PaperAttackerLaw(eqx.Module):
    """Section VI attacker velocity, a function of d_a = |Z_a| only::

        v_a = [c_x + a_x sin(2 d_a) + b_x cos(2 d_a),
               c_y + a_y sin(2 d_a) + b_y cos(2 d_a),
               c_z + k_z / (d_a + 1)]

    with ``c = (0.3, 0.55, -1.25)``, ``a = (0.25, 0.4, 0)``, ``b = (0.25, 0.45, 0)``,
    ``k_z = -0.15`` (the reading of the garbled print in shared/notes/paper-reading.md).
    """

    c: Float[Array, "3"] = eqx.field(converter=jnp.asarray, default=(0.3, 0.55, -1.25))
    a: Float[Array, "3"] = eqx.field(converter=jnp.asarray, default=(0.25, 0.4, 0.0))
    b: Float[Array, "3"] = eqx.field(converter=jnp.asarray, default=(0.25, 0.45, 0.0))
    k_z: Float[Array, ""] = eqx.field(converter=jnp.asarray, default=-0.15)
    frequency: Float[Array, ""] = eqx.field(converter=jnp.asarray, default=2.0)

    def __call__(self, Z_a: Float[Array, "3"]) -> Float[Array, "3"]:
        d_a = jnp.linalg.norm(Z_a)
        w = self.frequency * d_a
        v = self.c + self.a * jnp.sin(w) + self.b * jnp.cos(w)
        return v.at[2].add(self.k_z / (d_a + 1.0))


class PursuitAttackerLaw(eqx.Module):
    """A simple pursuer: flies at ``speed`` straight at the quadrotor (``+Z_a`` direction)."""

    speed: Float[Array, ""] = eqx.field(converter=jnp.asarray, default=1.0)

    def __call__(self, Z_a: Float[Array, "3"]) -> Float[Array, "3"]:
        return self.speed * Z_a / jnp.sqrt(Z_a @ Z_a + 1e-12)
