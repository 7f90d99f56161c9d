"""Bounded external disturbances N_1(t) (force, N) and N_2(t) (torque, N m)."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float


class CosineDisturbance(eqx.Module):
    """``N(t) = amplitude * cos(frequency * t)`` component-wise (the paper's form)."""

    amplitude: Float[Array, "3"] = eqx.field(converter=jnp.asarray)
    frequency: Float[Array, "3"] = eqx.field(converter=jnp.asarray)

    def __call__(self, t: Float[Array, ""]) -> Float[Array, "3"]:
        return self.amplitude * jnp.cos(self.frequency * t)


class ZeroDisturbance(eqx.Module):
    """No disturbance."""

    def __call__(self, t: Float[Array, ""]) -> Float[Array, "3"]:
        return jnp.zeros(3)
