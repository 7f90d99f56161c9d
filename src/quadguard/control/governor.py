"""D10, a path-speed governor: hold the path parameter back before an encounter that
would leave the tube no room (docs/deviations.md, D10).

The mission's path speed ``v_d(s, d_a)`` grows as an attacker closes (the paper's
``+2/d_a``), and its tube ``Omega_H(s, d_a)`` narrows with ``s``; so s can run, during
the seconds of the approach, to where the room the constraints leave at the closest
approach is a few centimetres, and no controller can keep the vehicle inside
(docs/sweeps.md, "The room the constraints leave"). The path parameter is the
controller's own choice, and it is the one lever that moves the room: ``Omega_H`` and
``Omega_a`` are functions of s.

The governor scales the path-speed reference by a state ``g`` in ``[0, 1]``::

    v_d,g = g v_d(s, d_a),       g' = (phi(R*) - g) / T_g

where ``R*`` is the room (:func:`~quadguard.control.barrier.admissible_margin`) that
would be left if s stopped now, at ``s + T_g sdot`` (where it stops, as ``g`` falls
with time constant ``T_g``), at the attacker's predicted closest approach:

* each attacker flies on the observer's velocity estimate ``vhat_a`` (D6), from the
  measured position, for ``tau_i = clip((p_d - p_a,i)^T vhat_a,i / |vhat_a,i|^2, 0, T)``,
  the time to its closest approach to the path point;
* ``R* = min(R(s_g, p_a), R(s_g, p_a + tau vhat_a))``: the room now, and at the
  encounter;
* ``phi(R) = smoothstep((R - R_0) / w)``: 0 below the reserve ``R_0``, 1 above
  ``R_0 + w``.

It is a reference governor in the sense of Gilbert and Kolmanovsky: holding s is the
fallback whose safety it checks (at fixed s the room changes only with the attacker),
and it lets s advance only while the hold point keeps room. It never retreats s
(``g >= 0``), which is what made the reactive governor of docs/sweeps.md give the tube
up. ``g`` is a controller state with the known rate ``g'``, so ``v_d,g`` and its
derivatives along the flow are exact, and Steps 1-2 keep their form with ``v_d,g`` in
place of ``v_d``: the room enters only through ``g'`` and is never differentiated (it is
a maximum over a grid).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from quadguard.control.barrier import admissible_margin
from quadguard.scenario.spec import Mission

Scalar = Float[Array, ""]


def smoothstep(x: Scalar) -> Scalar:
    """``3 x^2 - 2 x^3`` on ``[0, 1]``, 0 below and 1 above: C^1."""
    x = jnp.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


class PathSpeedGovernor(eqx.Module):
    """Attributes:
    reserve: ``R_0``, m: the room held in reserve; s stops when the predicted room
        falls to it.
    width: ``w``, m: s runs at the full path speed while the predicted room is at least
        ``R_0 + w``.
    time_constant: ``T_g``, s: of ``g``'s first-order response.
    horizon: ``T``, s: the furthest ahead a closest approach is looked for.
    r_max, n: the room's search along the ray (:func:`admissible_margin`): ``n`` points
        in ``[0, r_max]`` m.
    """

    reserve: float = eqx.field(static=True, default=0.2)
    width: float = eqx.field(static=True, default=0.3)
    time_constant: float = eqx.field(static=True, default=1.0)
    horizon: float = eqx.field(static=True, default=6.0)
    acceleration: float = eqx.field(static=True, default=0.4)
    r_max: float = eqx.field(static=True, default=10.0)
    n: int = eqx.field(static=True, default=101)
    n_tau: int = eqx.field(static=True, default=13)

    def __check_init__(self):
        if not self.acceleration >= 0:
            raise ValueError(f"PathSpeedGovernor.acceleration must be >= 0; got {self.acceleration!r}")
        for name in ("width", "time_constant", "horizon", "r_max"):
            value = getattr(self, name)
            if not value > 0:
                raise ValueError(f"PathSpeedGovernor.{name} must be positive; got {value!r}")
        if not self.reserve >= 0:
            raise ValueError(f"PathSpeedGovernor.reserve must be >= 0; got {self.reserve!r}")
        for name in ("n", "n_tau"):
            if not getattr(self, name) >= 2:
                raise ValueError(f"PathSpeedGovernor.{name} must be >= 2; got {getattr(self, name)!r}")

    def init(self) -> Scalar:
        """``g(0) = 1``: the path speed as the mission asks."""
        return jnp.ones(())

    def track(self, p_a: Float[Array, "N 3"], v_a_hat: Float[Array, "N 3"]) -> Float[Array, "K N 3"]:
        """The attackers' predicted positions at ``tau_k = k T / (K - 1)``, flying on the
        observer's estimate: ``p_a + tau_k vhat_a``."""
        taus = jnp.linspace(0.0, self.horizon, self.n_tau)
        return p_a[None] + taus[:, None, None] * v_a_hat[None]

    def room(self, mission: Mission, s, sdot, p_a, v_a_hat) -> Scalar:
        """``R*``: the least room left over the predicted track if s stopped at
        ``s + T_g sdot``."""
        p_a, v_a_hat = jnp.reshape(p_a, (-1, 3)), jnp.reshape(v_a_hat, (-1, 3))
        s_g = s + self.time_constant * jnp.maximum(sdot, 0.0)
        taus = jnp.linspace(0.0, self.horizon, self.n_tau)
        spread = 0.5 * self.acceleration * taus**2  # where an attacker accelerating at up to a may be instead
        rooms = jax.vmap(lambda pa, rho: admissible_margin(mission, s_g, pa, self.r_max, self.n, rho))(
            self.track(p_a, v_a_hat), spread
        )
        return jnp.min(rooms)

    def __call__(self, g: Scalar, room: Scalar) -> Scalar:
        """``g' = (phi(R*) - g) / T_g``."""
        return (smoothstep((room - self.reserve) / self.width) - g) / self.time_constant
