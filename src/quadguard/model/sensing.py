"""What the controller measures under sampled-data control: the true state plus
Gaussian noise, optionally delayed by a whole number of samples.

The controller receives the measured vehicle state (p, v, Theta, omega) and the
measured attacker position, never the attacker's velocity (as in the paper, it is
estimated: by the RBF network, or by the observer of deviation D6). Noise is drawn
with explicit JAX keys, ``fold_in(PRNGKey(seed), k)`` at sample k, so a run is
reproducible from its seed and a batch of runs may carry a batch of seeds.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from quadguard.model.rigid_body import PlantState, f64

Scalar = Float[Array, ""]
Vec3 = Float[Array, "3"]


class Sensing(eqx.Module):
    """Measurement noise (standard deviations, per axis) and delay.

    Attributes:
        sigma_p: position, m.
        sigma_v: velocity, m/s.
        sigma_Theta: Euler angles, rad.
        sigma_omega: body rates, rad/s.
        sigma_p_a: the attacker's position, m.
        delay_samples: the controller at sample k sees the measurement taken at sample
            ``k - delay_samples`` (the first measurement before that).
        seed: the PRNG seed of the noise.
    """

    sigma_p: Scalar = eqx.field(converter=f64, default=0.0)
    sigma_v: Scalar = eqx.field(converter=f64, default=0.0)
    sigma_Theta: Scalar = eqx.field(converter=f64, default=0.0)
    sigma_omega: Scalar = eqx.field(converter=f64, default=0.0)
    sigma_p_a: Scalar = eqx.field(converter=f64, default=0.0)
    delay_samples: int = eqx.field(static=True, default=0)
    seed: Int[Array, ""] = eqx.field(converter=lambda x: jnp.asarray(x, dtype=jnp.uint32), default=0)

    def measure(self, k: Int[Array, ""], plant: PlantState, p_a: Float[Array, "N 3"]) -> tuple[PlantState, Float[Array, "N 3"]]:
        """The noisy measurement taken at sample ``k`` (before any delay); ``p_a`` holds
        one attacker position per row, each with its own draw."""
        key = jax.random.fold_in(jax.random.PRNGKey(self.seed), k)
        n_att = p_a.size // 3  # (N, 3), or a single attacker's 3-vector
        n = jax.random.normal(key, (4 + n_att, 3), dtype=jnp.float64)
        measured = PlantState(
            p=plant.p + self.sigma_p * n[0],
            v=plant.v + self.sigma_v * n[1],
            Theta=plant.Theta + self.sigma_Theta * n[2],
            omega=plant.omega + self.sigma_omega * n[3],
        )
        return measured, p_a + self.sigma_p_a * n[4:].reshape(p_a.shape)

    def start(self, plant: PlantState, p_a: Float[Array, "N 3"]) -> DelayLine:
        """The delay line at t = 0, filled with sample 0's measurement."""
        return DelayLine.filled(self.delay_samples + 1, *self.measure(jnp.asarray(0, dtype=jnp.int64), plant, p_a))

    def observe(
        self, line: DelayLine, k: Int[Array, ""], plant: PlantState, p_a: Float[Array, "N 3"]
    ) -> tuple[DelayLine, PlantState, Float[Array, "N 3"]]:
        """Take sample k's measurement; return the delay line and what the controller
        sees at sample k (the measurement of sample ``k - delay_samples``)."""
        return line.push_and_read(k, *self.measure(k, plant, p_a))


class DelayLine(eqx.Module):
    """A ring buffer of the last ``delay_samples + 1`` measurements."""

    plant: PlantState  # leaves with a leading axis of length delay_samples + 1
    p_a: Float[Array, "d N 3"]

    @staticmethod
    def filled(n: int, plant: PlantState, p_a: Float[Array, "N 3"]) -> DelayLine:
        stack = lambda x: jnp.broadcast_to(x, (n,) + x.shape)  # noqa: E731
        return DelayLine(plant=jax.tree_util.tree_map(stack, plant), p_a=stack(p_a))

    def push_and_read(
        self, k: Int[Array, ""], plant: PlantState, p_a: Float[Array, "N 3"]
    ) -> tuple[DelayLine, PlantState, Float[Array, "N 3"]]:
        """Store sample k's measurement; return the buffer and sample ``k - (n - 1)``'s."""
        n = self.p_a.shape[0]
        slot = k % n
        buf = DelayLine(
            plant=jax.tree_util.tree_map(lambda b, x: b.at[slot].set(x), self.plant, plant),
            p_a=self.p_a.at[slot].set(p_a),
        )
        old = (k + 1) % n  # the oldest entry: sample k - (n - 1), or the first one while k < n - 1
        return buf, jax.tree_util.tree_map(lambda b: b[old], buf.plant), buf.p_a[old]
