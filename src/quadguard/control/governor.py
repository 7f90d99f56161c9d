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

    v_d,g = g v_d(s, d_a),     g' = (phi(R*) - g) / T,     v_a,f' = lambda (vhat_a - v_a,f)

with ``T = T_g`` while g falls and ``T_r`` while it rises, and ``R*`` the room
(:func:`~quadguard.control.barrier.admissible_margin`) that would be left if s stopped
now, over the attackers' predicted track:

* s would stop at ``s_g = s + T_g sdot`` (the distance a first-order fall of g at T_g
  leaves it to run);
* each attacker flies straight on ``v_a,f``, the observer's estimate (D6) filtered at
  ``lambda``: its mean velocity, not its weave, at ``tau_k = k T_h / (K - 1)``,
  ``k = 0 .. K - 1``;
* the attacker may be elsewhere: an attacker whose velocity turns at up to ``a`` m/s^2
  is within ``a tau^2 / 2`` of that point, so every distance is taken that much
  shorter (``admissible_margin``'s ``inflation``);
* ``R* = min_k R(s_g, p_a + tau_k v_a,f; a tau_k^2 / 2)`` and
  ``phi(R) = smoothstep((R - R_0) / w)``: 0 below the reserve ``R_0``, 1 above
  ``R_0 + w``.

The pursuit gate. The prediction's premise is a track that does not react to the
vehicle. An attacker that flies at the vehicle (pure pursuit, the zoo's commonest law)
breaks it, and holding s against it only lets it arrive sooner. The governor therefore
measures, for each attacker, the filtered misalignment ``e`` between its velocity
estimate and its line of sight to the vehicle (``e' = lambda_e w ((1 - cos theta) - e)``,
evidence weighted by how well the velocity is known), and releases the hold by
``rho = max_i (1 - smoothstep((e_i - e_0)/(e_1 - e_0)))``, ``e_k = 1 - cos theta_k``::

    target <- 1 - (1 - target)(1 - rho)

so against a pursuer (rho = 1) s runs at the mission's speed, as without D10. Every
attacker is taken for a pursuer until its velocity says otherwise (``e(0) = 0``).

It is a reference governor in the sense of Gilbert and Kolmanovsky: holding s is the
fallback it checks, and it lets s advance only while the point where s would stop keeps
room over the predicted encounter. It never retreats s (``g >= 0``), which is what made
the reactive governor of docs/sweeps.md give the tube up. ``g`` is a controller state
with the known rate ``g'``, so ``v_d,g`` and its derivatives along the flow are exact,
and Steps 1-2 keep their form with ``v_d,g`` in place of ``v_d`` (the closed-loop
identity holds with it to round-off). The room enters only through ``g'`` and is never
differentiated: it is a maximum over a grid.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from quadguard.control.barrier import admissible_margin
from quadguard.scenario.spec import Mission

Scalar = Float[Array, ""]


class GovernorState(eqx.Module):
    g: Scalar  # the factor on v_d, in [0, 1]
    v_a_f: Float[Array, "N 3"]  # the attacker velocity the prediction flies on: vhat_a filtered at lambda
    misalignment: Float[Array, " N"] | None = None  # 1 - cos(vhat_a, line of sight), filtered; None without the gate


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
    time_constant: ``T_g``, s: of ``g``'s first-order response when it falls.
    recovery: ``T_r``, s: the same when it rises (slower: a danger predicted once is
        not forgotten at the first better prediction).
    horizon: ``T``, s: the furthest ahead a closest approach is looked for.
    r_max, n: the room's search along the ray (:func:`admissible_margin`): ``n`` points
        in ``[0, r_max]`` m.
    go_or_wait: hold only where going on would leave no room and holding would.
    pursuit_gate: do not hold against an attacker that flies at the vehicle (D10's
        pursuit gate): the prediction's premise, a track that does not react to the
        vehicle, fails for it, and holding only brings the encounter forward.
    pursuit_angles: ``(theta_0, theta_1)``, degrees: an attacker whose velocity
        estimate lies, on the filtered average, within theta_0 of the line of sight to
        the vehicle is a pursuer (the gate closes the hold), one beyond theta_1 is not.
    evidence_rate: ``lambda_e``, 1/s: the rate of the filter on the misalignment.
    speed_floor: ``v_0``, m/s: the evidence accrues at the rate
        ``lambda_e |vhat_a|^2 / (|vhat_a|^2 + v_0^2)``, so an attacker whose velocity is
        not yet known (the observer starts at 0) gives none.
    """

    reserve: float = eqx.field(static=True, default=0.1)
    width: float = eqx.field(static=True, default=0.2)
    time_constant: float = eqx.field(static=True, default=0.5)
    recovery: float = eqx.field(static=True, default=2.0)
    horizon: float = eqx.field(static=True, default=6.0)
    bandwidth: float = eqx.field(static=True, default=1.0)
    acceleration: float = eqx.field(static=True, default=0.4)
    r_max: float = eqx.field(static=True, default=10.0)
    n: int = eqx.field(static=True, default=101)
    n_tau: int = eqx.field(static=True, default=13)
    go_or_wait: bool = eqx.field(static=True, default=True)
    pursuit_gate: bool = eqx.field(static=True, default=True)
    pursuit_angles: tuple[float, float] = eqx.field(static=True, default=(5.0, 15.0))
    evidence_rate: float = eqx.field(static=True, default=1.0)
    speed_floor: float = eqx.field(static=True, default=0.1)

    def __check_init__(self):
        if not self.acceleration >= 0:
            raise ValueError(f"PathSpeedGovernor.acceleration must be >= 0; got {self.acceleration!r}")
        for name in ("width", "time_constant", "recovery", "horizon", "bandwidth", "r_max"):
            value = getattr(self, name)
            if not value > 0:
                raise ValueError(f"PathSpeedGovernor.{name} must be positive; got {value!r}")
        if not self.reserve >= 0:
            raise ValueError(f"PathSpeedGovernor.reserve must be >= 0; got {self.reserve!r}")
        lo, hi = self.pursuit_angles
        if not 0.0 <= lo < hi <= 180.0:
            raise ValueError(f"PathSpeedGovernor.pursuit_angles must be 0 <= theta_0 < theta_1 <= 180; got {self.pursuit_angles!r}")
        for name in ("evidence_rate", "speed_floor"):
            if not getattr(self, name) > 0:
                raise ValueError(f"PathSpeedGovernor.{name} must be positive; got {getattr(self, name)!r}")
        for name in ("n", "n_tau"):
            if not getattr(self, name) >= 2:
                raise ValueError(f"PathSpeedGovernor.{name} must be >= 2; got {getattr(self, name)!r}")

    def init(self, n_attackers: int) -> GovernorState:
        """``g(0) = 1`` (the path speed as the mission asks), and the filtered attacker
        velocity at zero, as the observer's; the misalignment at zero: every attacker is
        taken for a pursuer until its measured velocity says otherwise."""
        return GovernorState(
            g=jnp.ones(()),
            v_a_f=jnp.zeros((n_attackers, 3)),
            misalignment=jnp.zeros((n_attackers,)) if self.pursuit_gate else None,
        )

    def misalignment_rate(self, misalignment, p, p_a, v_a_hat):
        """``e' = lambda_e w ((1 - cos theta) - e)``, ``theta`` the angle between each
        attacker's velocity estimate and its line of sight to the vehicle, and
        ``w = |vhat_a|^2 / (|vhat_a|^2 + v_0^2)``."""
        los = p[None] - p_a
        los = los / jnp.linalg.norm(los, axis=-1, keepdims=True)
        vv = jnp.sum(v_a_hat * v_a_hat, axis=-1)
        cos = jnp.sum(v_a_hat * los, axis=-1) / jnp.sqrt(jnp.maximum(vv, 1e-24))
        weight = vv / (vv + self.speed_floor**2)
        return self.evidence_rate * weight * ((1.0 - cos) - misalignment)

    def pursuit(self, misalignment) -> Scalar:
        """``rho`` in [0, 1]: 1 where some attacker is a pursuer (its filtered misalignment
        below ``1 - cos theta_0``), 0 where none is (all beyond ``1 - cos theta_1``)."""
        lo, hi = (1.0 - jnp.cos(jnp.deg2rad(a)) for a in self.pursuit_angles)
        return jnp.max(1.0 - smoothstep((misalignment - lo) / (hi - lo)))

    def taus(self) -> Float[Array, " K"]:
        """The prediction's times, ``tau_k = k T / (K - 1)``."""
        return jnp.linspace(0.0, self.horizon, self.n_tau)

    def track(self, p_a: Float[Array, "N 3"], v_a: Float[Array, "N 3"]) -> Float[Array, "K N 3"]:
        """The attackers' predicted positions at the times :meth:`taus`, flying straight
        on ``v_a`` (the filtered estimate): ``p_a + tau_k v_a``."""
        return p_a[None] + self.taus()[:, None, None] * v_a[None]

    def room(self, mission: Mission, s, sdot, p_a, v_a_hat, v_go=None) -> Scalar:
        """``R*``: the least room left over the predicted track if s stopped at
        ``s + T_g sdot`` (or, given ``v_go``, if it went on at that path speed)."""
        p_a, v_a_hat = jnp.reshape(p_a, (-1, 3)), jnp.reshape(v_a_hat, (-1, 3))
        taus = self.taus()
        if v_go is None:
            s_k = jnp.full_like(taus, s + self.time_constant * jnp.maximum(sdot, 0.0))
        else:
            s_k = s + v_go * taus
        spread = 0.5 * self.acceleration * taus**2  # where an attacker accelerating at up to a may be instead
        rooms = jax.vmap(lambda s_, pa, rho: admissible_margin(mission, s_, pa, self.r_max, self.n, rho))(
            s_k, self.track(p_a, v_a_hat), spread
        )
        return jnp.min(rooms)

    def __call__(
        self, state: GovernorState, mission: Mission, s, sdot, p_a, v_a_hat, v_d=None, p=None
    ) -> tuple[GovernorState, Scalar, Scalar]:
        """The state's rate, ``g' = (phi - g) / T`` (``T_g`` falling, ``T_r`` rising)
        and ``v_a_f' = lambda (vhat_a - v_a_f)``; and the room ``R*`` of holding.

        With ``go_or_wait`` (and the mission's ``v_d``) the target is
        ``1 - (1 - phi(R_go)) phi(R_hold)``: hold only where going on at v_d would leave
        no room and holding would; where neither would, go on (holding too late keeps
        the path point in the attacker's way).

        With ``pursuit_gate`` (and the vehicle's ``p``) the hold is released by the
        pursuit evidence: ``target <- 1 - (1 - target)(1 - rho)``. Returns the rates,
        the room ``R*`` and ``rho`` (0 without the gate)."""
        p_a, v_a_hat = jnp.reshape(p_a, (-1, 3)), jnp.reshape(v_a_hat, (-1, 3))
        room = self.room(mission, s, sdot, p_a, state.v_a_f)
        target = smoothstep((room - self.reserve) / self.width)
        if self.go_or_wait and v_d is not None:
            going = smoothstep((self.room(mission, s, sdot, p_a, state.v_a_f, v_d) - self.reserve) / self.width)
            target = 1.0 - (1.0 - going) * target
        rho, e_dot = jnp.zeros(()), None
        if state.misalignment is not None:
            if self.pursuit_gate and p is not None:
                rho = self.pursuit(state.misalignment)
                target = 1.0 - (1.0 - target) * (1.0 - rho)
                e_dot = self.misalignment_rate(state.misalignment, p, p_a, v_a_hat)
            else:  # no vehicle position given: the evidence stands still
                e_dot = jnp.zeros_like(state.misalignment)
        change = target - state.g
        g_dot = change / jnp.where(change < 0.0, self.time_constant, self.recovery)
        rates = GovernorState(g=g_dot, v_a_f=self.bandwidth * (v_a_hat - state.v_a_f), misalignment=e_dot)
        return rates, room, rho
