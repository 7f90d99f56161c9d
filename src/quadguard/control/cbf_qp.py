"""The CBF-QP safety-filter baseline M_3: a nominal tracking law filtered by a
high-order control barrier function on the paper's safety constraint.

Safety function (eq 8) and its derivatives along the closed loop::

    h(s, p, p_a) = d_a - Omega_a(s),          d_a = |p - p_a|
    h'  = e_a^T (pdot - v_a) - Omega_a'(s) sdot
    h'' = e_a^T (pddot - a_a) + (|pdot - v_a|^2 - (e_a^T (pdot - v_a))^2) / d_a
          - Omega_a''(s) sdot^2 - Omega_a'(s) sddot

with ``pddot = g e_z - u/m`` (eq 1, z down, ``u = F R e_z``; the unknown ``N_1/m``,
at most 0.04 m/s^2 in the paper scenario, is left out). ``h`` has relative degree
two in the thrust vector ``u``, so the filter uses the high-order CBF (HOCBF, Xiao &
Belta 2019) with linear class-K functions::

    psi_0 = h,   psi_1 = h' + alpha_1 h,   require  psi_1' + alpha_2 psi_1 >= 0
    <=>  h'' + (alpha_1 + alpha_2) h' + alpha_1 alpha_2 h >= 0
    <=>  (grad_p h)^T u <= m (h''|_{u=0} + (alpha_1 + alpha_2) h' + alpha_1 alpha_2 h)  =: b

``h'`` and ``h''|_{u=0}`` are ``jax.jvp`` of ``h`` along the state (any
``Omega_a``), ``grad_p h = e_a`` is ``jax.grad``.

What the filter measures: the attacker position ``p_a`` only. Its velocity
``v_a`` and acceleration ``a_a`` are *estimated from positions* by a third-order
linear observer in the controller state (triple pole at ``-omega_o``)::

    e = p_a - phat_a
    phat_a' = vhat_a + 3 omega_o e,   vhat_a' = ahat_a + 3 omega_o^2 e,   ahat_a' = omega_o^3 e

started at ``phat_a(0) = p_a(0)``, ``vhat_a(0) = ahat_a(0) = 0``. The estimates
``vhat_a``, ``ahat_a`` stand for ``v_a``, ``a_a`` in ``h'`` and ``h''``.

Nominal law: the attraction and damping of M_2 (same gains, no repulsion), so the
two baselines differ only in how they keep away from the attacker::

    a_nom = -k_p (p - p_d(s, d_a)) - k_d (pdot - (dp_d/ds) sdot),   u_nom = m (g e_z - a_nom)

and the path parameter advances at ``v_d`` as in M_2: ``s'' = -K_s (sdot - v_d(s, d_a))``.

The QP, solved at every control evaluation::

    u* = argmin |u - u_nom|^2   s.t.   (grad_p h)^T u <= b,   lo <= u <= hi

with the thrust bounds as a box inscribed in the ball ``|u| <= F_max`` and a floor
on the vertical component (the arctan of eq (59) needs ``u_3 > 0``)::

    lo = (-F_max/2, -F_max/2, F_min),   hi = (F_max/2, F_max/2, F_max/sqrt 2)

(``|u|^2 <= F_max^2/4 + F_max^2/4 + F_max^2/2``). Projection onto a box intersected
with one half-space has an exact solution, :func:`project_box_halfspace`:
``u(lambda) = clip(u_nom - lambda a, lo, hi)`` with the multiplier ``lambda >= 0``
the root of the piecewise-linear, non-increasing ``a^T u(lambda) = b``, found
among its (at most six) breakpoints. No iterative solver, so it is exact,
branch-free, jittable and ``vmap``-able, and M_3 batches like M_1. With only the CBF
row active it reduces to the familiar closed form ``u_nom - a (a^T u_nom - b)/|a|^2``.

Infeasibility: when even the box point that minimises ``a^T u`` violates the CBF
row (``min_box a^T u > b``) the QP has no solution. The filter then returns that
box point - the thrust within bounds that comes closest to the CBF inequality - and
reports it: signal ``qp_infeasible = 1`` and a positive ``cbf_residual`` (``a^T u - b``);
``quadguard compare`` counts those samples and their duration.

The commanded ``u`` satisfies the CBF inequality; the vehicle produces
``F R(Theta) e_z``, which lags it through the attitude loop (the same extraction
(57)-(59) and adaptive loop (40)-(43) as M_1), so the guarantee is on the command,
not on the realised thrust. ``terminates_on_violation = False``: the law stays
defined past a violation and the simulation runs on to the end.
"""

from __future__ import annotations

from typing import ClassVar, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from quadguard.control.attitude import AttitudeLoop, AttitudeState
from quadguard.control.base import (
    AbstractController,
    ControlOutput,
    attitude_stage,
    start_command_filter,
)
from quadguard.control.observer import AttackerObserver, ObserverState
from quadguard.model.rigid_body import E_Z, PlantState
from quadguard.errors import QuadguardError
from quadguard.scenario.spec import Knowledge, Scenario, initial_path_speed

Scalar = Float[Array, ""]
Vec3 = Float[Array, "3"]


# --- the QP ---------------------------------------------------------------------------


class QPSolution(NamedTuple):
    """Solution of ``min |u - u0|^2  s.t.  a^T u <= b,  lo <= u <= hi``.

    Attributes:
        u: the minimiser; when infeasible, the documented fallback (the box point
            minimising ``a^T u``).
        lam: multiplier of the half-space row (``u = clip(u0 - lam a, lo, hi)``).
        cbf_active: the half-space row is active (``lam > 0``) and the QP is feasible.
        bounds_active: at least one box bound is active.
        infeasible: the QP has no solution (``min_box a^T u > b``).
        residual: ``a^T u - b``; ``<= 0`` (to round-off) whenever feasible.
    """

    u: Vec3
    lam: Scalar
    cbf_active: Bool[Array, ""]
    bounds_active: Bool[Array, ""]
    infeasible: Bool[Array, ""]
    residual: Scalar


def project_box_halfspace(u0: Vec3, a: Vec3, b: Scalar, lo: Vec3, hi: Vec3) -> QPSolution:
    """Exact Euclidean projection of ``u0`` onto ``{u : a^T u <= b, lo <= u <= hi}``.

    KKT: ``u = clip(u0 - lam a, lo, hi)`` with ``lam >= 0`` and ``lam (a^T u - b) = 0``.
    ``phi(lam) = a^T clip(u0 - lam a, lo, hi)`` is continuous, piecewise linear and
    non-increasing, with breakpoints where a component reaches a bound; the root
    of ``phi(lam) = b`` is interpolated on the bracketing segment. Requires
    ``lo <= hi``.

    Args:
        u0: the point to project (the nominal input).
        a, b: the half-space ``a^T u <= b``.
        lo, hi: the box.

    Returns:
        A :class:`QPSolution`.
    """
    u0, a, lo, hi = (jnp.asarray(x, dtype=jnp.float64) for x in (u0, a, lo, hi))
    b = jnp.asarray(b, dtype=jnp.float64)

    def phi(lam):
        return a @ jnp.clip(u0 - lam * a, lo, hi)

    # components negligible against the largest one (subnormal ones included) take no
    # part in the breakpoints: their quotients would overflow to inf, and inf * 0 is NaN
    nonzero = jnp.abs(a) > 1e-12 * jnp.max(jnp.abs(a))
    a_safe = jnp.where(nonzero, a, 1.0)
    breaks = jnp.concatenate([(u0 - lo) / a_safe, (u0 - hi) / a_safe])
    breaks = jnp.where(jnp.concatenate([nonzero, nonzero]), jnp.maximum(breaks, 0.0), 0.0)
    lams = jnp.sort(jnp.concatenate([jnp.zeros(1), breaks]))  # lams[0] = 0
    phis = jax.vmap(phi)(lams)  # non-increasing; phis[-1] = min over the box of a^T u
    phi_min = jnp.sum(jnp.where(a > 0.0, a * lo, a * hi))

    infeasible = phi_min > b
    needs_cbf = phis[0] > b
    below = phis <= b
    k = jnp.clip(jnp.argmax(below), 1, lams.shape[0] - 1)  # first breakpoint at or below b
    lam_lo, lam_hi, phi_lo, phi_hi = lams[k - 1], lams[k], phis[k - 1], phis[k]
    drop = phi_lo - phi_hi
    lam_root = lam_lo + jnp.where(drop > 0.0, (phi_lo - b) / jnp.where(drop > 0.0, drop, 1.0), 0.0) * (
        lam_hi - lam_lo
    )
    lam = jnp.where(infeasible, lams[-1], jnp.where(needs_cbf, lam_root, 0.0))
    unclipped = u0 - lam * a
    u = jnp.clip(unclipped, lo, hi)
    return QPSolution(
        u=u,
        lam=lam,
        cbf_active=needs_cbf & ~infeasible,
        bounds_active=jnp.any(u != unclipped),
        infeasible=infeasible,
        residual=a @ u - b,
    )


# --- the controller ---------------------------------------------------------------------


class CBFQPState(eqx.Module):
    """Controller state: path parameter, attacker observer, attitude loop."""

    s: Scalar
    sdot: Scalar
    p_a_hat: Float[Array, "N 3"]  # observer estimates of the attackers' positions
    v_a_hat: Float[Array, "N 3"]  # ... of their velocities
    a_a_hat: Float[Array, "N 3"]  # ... of their accelerations
    attitude: AttitudeState


class CBFConstraint(NamedTuple):
    """The HOCBF row ``a^T u <= b`` and the barrier values it came from."""

    a: Vec3
    b: Scalar
    h: Scalar
    hdot: Scalar
    psi1: Scalar


class CBFQP(AbstractController):
    """Nominal tracking law + HOCBF-QP safety filter M_3 (see the module docstring).

    Attributes:
        k_p, k_d: nominal PD gains (M_2's kappa_1 = 0.4, kappa_2 = 1).
        alpha_1, alpha_2: the linear class-K gains of the HOCBF, 1/s.
        thrust_to_weight: ``F_max / (m g)``.
        min_thrust_ratio: ``F_min / (m g)``, the floor on ``u_3``.
        observer_bandwidth: ``omega_o`` of the attacker observer, rad/s.
        attitude: the attitude loop (the same default as M_1).
    """

    k_p: float = eqx.field(static=True, default=0.4)
    k_d: float = eqx.field(static=True, default=1.0)
    alpha_1: float = eqx.field(static=True, default=1.0)
    alpha_2: float = eqx.field(static=True, default=1.0)
    thrust_to_weight: float = eqx.field(static=True, default=2.5)
    min_thrust_ratio: float = eqx.field(static=True, default=0.1)
    observer_bandwidth: float = eqx.field(static=True, default=20.0)
    attitude: AttitudeLoop = AttitudeLoop(integral_damping=0.5)  # M_1's default loop (D2, D3, D5)

    name: ClassVar[str] = "cbf_qp"
    terminates_on_violation: ClassVar[bool] = False

    def __check_init__(self):
        example = "CBFQP(alpha_1=1.0, alpha_2=1.0, thrust_to_weight=2.5, min_thrust_ratio=0.1)"
        for field in ("k_p", "k_d", "alpha_1", "alpha_2", "thrust_to_weight", "observer_bandwidth"):
            if not getattr(self, field) > 0:
                raise QuadguardError(f"CBFQP.{field} must be positive; got {getattr(self, field)} ({example})")
        if not 0 < self.min_thrust_ratio < self.thrust_to_weight / 2**0.5:
            raise QuadguardError(
                "CBFQP.min_thrust_ratio must lie in (0, thrust_to_weight/sqrt(2)) so the thrust box "
                f"is not empty; got {self.min_thrust_ratio} with thrust_to_weight = "
                f"{self.thrust_to_weight} ({example})"
            )

    @property
    def variant(self) -> str:
        return "default" if self == CBFQP() else "custom"

    def thrust_box(self, m: Scalar, g: Scalar) -> tuple[Vec3, Vec3]:
        """``(lo, hi)``: the box inscribed in ``|u| <= F_max`` with ``u_3 >= F_min``."""
        F_max = self.thrust_to_weight * m * g
        F_min = self.min_thrust_ratio * m * g
        lo = jnp.stack([-F_max / 2, -F_max / 2, F_min])
        hi = jnp.stack([F_max / 2, F_max / 2, F_max / jnp.sqrt(2.0)])
        return lo, hi

    def nominal(self, knowledge: Knowledge, s: Scalar, sdot: Scalar, p: Vec3, v: Vec3, p_a: Float[Array, "N 3"]) -> Vec3:
        """The nominal thrust vector ``u_nom = m (g e_z - a_nom)``."""
        mission = knowledge.mission
        d_a = jnp.linalg.norm(p - p_a, axis=-1)
        p_d = mission.path(s, d_a)
        dpd_ds = jax.jacfwd(mission.path, argnums=0)(s, d_a)
        a_nom = -self.k_p * (p - p_d) - self.k_d * (v - dpd_ds * sdot)
        return knowledge.m * (knowledge.g * E_Z - a_nom)

    def constraint(
        self,
        knowledge: Knowledge,
        s: Scalar,
        sdot: Scalar,
        sddot: Scalar,
        p: Vec3,
        v: Vec3,
        p_a: Vec3,
        v_a: Vec3,
        a_a: Vec3,
        i: int = 0,
        n: int = 1,
    ) -> CBFConstraint:
        """The HOCBF inequality of attacker ``i`` of ``n`` as ``a^T u <= b`` (module docstring)."""
        mission, m, g = knowledge.mission, knowledge.m, knowledge.g

        def h_fn(s_, p_, pa_):
            return jnp.linalg.norm(p_ - pa_) - mission.bounds_a(s_, n)[i]

        def hdot_fn(s_, p_, pa_, sd_, v_, va_):
            return jax.jvp(h_fn, (s_, p_, pa_), (sd_, v_, va_))[1]

        h = h_fn(s, p, p_a)
        hdot = hdot_fn(s, p, p_a, sdot, v, v_a)
        acc0 = g * E_Z  # pddot with u = 0
        _, hddot0 = jax.jvp(hdot_fn, (s, p, p_a, sdot, v, v_a), (sdot, v, v_a, sddot, acc0, a_a))
        grad_p = jax.grad(h_fn, argnums=1)(s, p, p_a)
        a1, a2 = self.alpha_1, self.alpha_2
        b = m * (hddot0 + (a1 + a2) * hdot + a1 * a2 * h)
        return CBFConstraint(a=grad_p, b=b, h=h, hdot=hdot, psi1=hdot + a1 * h)

    # --- interface ----------------------------------------------------------------

    def init(self, scenario: Scenario) -> CBFQPState:
        ic = scenario.initial
        state = CBFQPState(
            s=ic.s0,
            sdot=initial_path_speed(scenario),
            p_a_hat=scenario.p_a0,
            v_a_hat=jnp.zeros_like(scenario.p_a0),
            a_a_hat=jnp.zeros_like(scenario.p_a0),
            attitude=self.attitude.init(ic.Theta0, ic.rho_J_hat0, ic.mu_J_hat0),
        )
        return start_command_filter(self, scenario, state)

    def __call__(
        self,
        t: Scalar,
        plant: PlantState,
        p_a: Float[Array, "N 3"],
        state: CBFQPState,
        knowledge: Knowledge,
    ) -> ControlOutput:
        mission, design = knowledge.mission, knowledge.design
        s, sdot, p, v = state.s, state.sdot, plant.p, plant.v
        v_d = mission.speed(s, jnp.linalg.norm(p - p_a, axis=-1))
        sddot = -design.position.K_s * (sdot - v_d)

        # attacker observer (velocity and acceleration from positions)
        obs_dot = AttackerObserver(self.observer_bandwidth)(
            p_a, ObserverState(p_a_hat=state.p_a_hat, v_a_hat=state.v_a_hat, a_a_hat=state.a_a_hat)
        )

        u_nom = self.nominal(knowledge, s, sdot, p, v, p_a)
        n = p_a.shape[0]
        rows = [
            self.constraint(knowledge, s, sdot, sddot, p, v, p_a[i], state.v_a_hat[i], state.a_a_hat[i], i, n)
            for i in range(n)
        ]
        nearest = jnp.argmin(jnp.stack([r.h for r in rows]))  # the nearest threat's row
        row = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs)[nearest], *rows)
        lo, hi = self.thrust_box(knowledge.m, knowledge.g)
        qp = project_box_halfspace(u_nom, row.a, row.b, lo, hi)
        u = qp.u

        att = attitude_stage(self.attitude, t, u, plant, state.attitude, knowledge)
        state_dot = CBFQPState(
            s=sdot,
            sdot=sddot,
            p_a_hat=obs_dot.p_a_hat,
            v_a_hat=obs_dot.v_a_hat,
            a_a_hat=obs_dot.a_a_hat,
            attitude=att.state_dot,
        )
        as_float = lambda x: jnp.asarray(x, dtype=jnp.float64)  # noqa: E731
        signals = {
            "u_nom": u_nom,
            "filter_change": jnp.linalg.norm(u - u_nom),
            "h": row.h,
            "hdot": row.hdot,
            "psi1": row.psi1,
            "cbf_residual": qp.residual,
            "qp_lambda": qp.lam,
            "qp_active": as_float(qp.cbf_active),
            "qp_bounds_active": as_float(qp.bounds_active),
            "qp_infeasible": as_float(qp.infeasible),
            "v_a_hat": state.v_a_hat,
            "a_a_hat": state.a_a_hat,
            **att.signals,
        }
        return ControlOutput(
            F=att.F,
            tau=att.tau,
            u=u,
            Theta_d=att.Theta_d,
            s=s,
            sdot=sdot,
            v_d=v_d,
            state_dot=state_dot,
            signals=signals,
        )
