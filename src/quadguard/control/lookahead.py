"""D9, a look-ahead safety barrier: the distance an encounter will leave, not the one it
leaves now (docs/deviations.md, D9).

The printed safety barrier ``eta_a = 1/(d_a - Omega_a)`` pushes along the line of sight
only. In a head-on encounter the line of sight is the path, so D7's safety row backs the
vehicle away along it, and an attacker faster than the vehicle is only delayed. Escaping
it means a sideways displacement, started before the encounter, while a small sideways
speed still gives it. D9 measures each attacker by

    d_p = Omega_a + softmin_k(d_a - Omega_a,  d_m + u c(tau) - Omega_a)

with, for ``Z_a = p - p_a`` and ``w`` the attacker's velocity relative to the vehicle,

* ``tau* = max(0, Z_a^T w / |w|^2)``, the time to the closest approach, looked at no
  further than ``T``: ``tau = tau* / (1 + (tau*/T)^4)^(1/4)``;
* ``d_m = |Z_a - tau w|``, the predicted miss distance;
* ``c(tau)``, the time left (Huber-smoothed near 0, so that ``d_p`` is C^1): the second
  term asks that the miss distance's deficit ``Omega_a - d_m`` be one the vehicle can
  make up at the escape speed ``u`` in the time left;
* ``softmin_k(x, y) = -log(exp(-k x) + exp(-k y))/k <= min(x, y)``.

So ``d_p <= d_a``: keeping ``d_p > Omega_a`` keeps the safety constraint (8) whatever the
prediction's quality. The attacker velocity the prediction flies on is the observer's
estimate filtered at ``lambda`` (a state with the known rate
``lambda (vhat_a - vhat_p)``), so that V_p stays a function of states whose rates the
controller knows and Steps 1-2 stay exact.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

_T_SMOOTH = 0.5  # s: the credit u c(tau) is quadratic below this time left, for C^1


class LookAhead(eqx.Module):
    """Attributes:
    escape_speed: ``u``, m/s: the sideways speed an escape may ask for.
    horizon: ``T``, s: how far ahead the prediction looks.
    bandwidth: ``lambda``, rad/s: the filter on the attacker-velocity estimate that the
        prediction flies on.
    sharpness: ``k``, 1/m: of the soft minimum; it costs at most ``log(2)/k``.
    """

    escape_speed: float = eqx.field(static=True, default=0.5)
    horizon: float = eqx.field(static=True, default=4.0)
    bandwidth: float = eqx.field(static=True, default=0.5)
    sharpness: float = eqx.field(static=True, default=5.0)

    def __check_init__(self):
        for name in ("escape_speed", "horizon", "bandwidth", "sharpness"):
            value = getattr(self, name)
            if not value > 0:
                raise ValueError(f"LookAhead.{name} must be positive; got {value!r}")

    def init(self, n_attackers: int) -> Float[Array, "N 3"]:
        """The filtered attacker velocity at t = 0: zero, as the observer's."""
        return jnp.zeros((n_attackers, 3))

    def __call__(self, v_a_pred: Float[Array, "N 3"], v_a_hat: Float[Array, "N 3"]) -> Float[Array, "N 3"]:
        """The filter's rate ``lambda (vhat_a - vhat_p)``."""
        return self.bandwidth * (v_a_hat - v_a_pred)

    def distance(
        self, Z_a: Float[Array, "N 3"], w: Float[Array, "N 3"], Omega_a: Float[Array, " N"]
    ) -> Float[Array, " N"]:
        """``d_p`` of the module docstring, for each attacker."""
        Z_a, w = jnp.reshape(Z_a, (-1, 3)), jnp.reshape(w, (-1, 3))
        d_a = jnp.linalg.norm(Z_a, axis=-1)
        tau_star = jnp.maximum(jnp.sum(Z_a * w, axis=-1) / (jnp.sum(w * w, axis=-1) + 1e-6), 0.0)
        tau = tau_star / (1.0 + (tau_star / self.horizon) ** 4) ** 0.25  # tau* within T, at most T beyond
        d_m = jnp.linalg.norm(Z_a - tau[:, None] * w, axis=-1)
        left = jnp.where(tau < _T_SMOOTH, tau**2 / (2.0 * _T_SMOOTH), tau - _T_SMOOTH / 2.0)
        x, y = d_a - Omega_a, d_m + self.escape_speed * left - Omega_a
        k, lo = self.sharpness, jnp.minimum(x, y)
        return Omega_a + lo - jnp.log(jnp.exp(-k * (x - lo)) + jnp.exp(-k * (y - lo))) / k
