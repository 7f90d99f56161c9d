"""The CBF-QP safety-filter baseline M_3: a nominal tracking law filtered by
high-order control barrier functions on every constraint of the paper: one safety row
per attacker and the two performance rows.

Constraint functions (eqs 8, 11), with ``d_a,i = |p - p_a,i|`` (N attackers),
``p_d = p_d(s, d_a)`` and ``d_e = |p - p_d|``::

    h_i     = d_a,i - Omega_a,i(s)          i = 1..N   (safety, eq 8)
    h_upper = Omega_H(s, d_a) - d_e                    (performance, eq 11)
    h_lower = d_e - eps                                (performance, eq 11)

in this order (rows ``0..N-1``, ``N``, ``N+1``). Each ``h_j`` depends on time only
through ``(s, p, p_a)``; along the closed loop::

    h_j'  = dh_j/ds sdot + grad_p h_j . pdot + sum_i grad_{p_a,i} h_j . pdot_a,i
    h_j'' = (the same differentiated once more, at pddot, sddot, pddot_a,i)

with ``pddot = g e_z - u/m + d`` (eq 1, z down, ``u = F R e_z``; ``d``, the acceleration
the rows do not model, below) and ``sddot = -K_s (sdot -
v_d(s, d_a))``, which does not depend on ``u``. For the safety row this is::

    h'' = e_a^T (pddot - a_a) + (|pdot - v_a|^2 - (e_a^T (pdot - v_a))^2) / d_a
          - Omega_a''(s) sdot^2 - Omega_a'(s) sddot

and for the performance rows it carries the path's and ``Omega_H``'s dependence on
``d_a`` (so on ``p`` and on every attacker) too. ``h_j'`` and ``h_j''|_{u=0}`` are
``jax.jvp`` of the vector ``h = (h_1..h_N, h_upper, h_lower)`` along the state (any
``p_d``, ``Omega_a,i``, ``Omega_H``, no hand derivation), ``grad_p h`` its
``jax.jacfwd``. Every ``h_j`` has relative degree two in the thrust vector ``u``, so
each gets the high-order CBF (HOCBF, Xiao & Belta 2019) with the same linear class-K
gains::

    psi_0 = h_j,   psi_1 = h_j' + alpha_1 h_j,   require  psi_1' + alpha_2 psi_1 >= 0
    <=>  h_j'' + (alpha_1 + alpha_2) h_j' + alpha_1 alpha_2 h_j >= 0
    <=>  a_j^T u <= b_j,   a_j = grad_p h_j,
         b_j = m (h_j''|_{u=0} + (alpha_1 + alpha_2) h_j' + alpha_1 alpha_2 h_j - rho |a_j|)

Robust rows (``disturbance_bound = rho``, Jankovic 2018's robust CBF on the HOCBF).
``d`` collects what the rows' model leaves out: ``N_1/m`` and the attitude loop's lag,
``(u - F R e_z)/m`` (the vehicle produces its thrust along its current axis ``R e_z``,
which follows the command's axis through (57)-(59) and (40)-(43)). ``d`` enters ``h_j''``
as ``a_j^T d``, and ``a_j^T d >= -|a_j| rho`` whenever ``|d| <= rho``, so the
``- rho |a_j|`` term makes ``psi_1' + alpha_2 psi_1 >= 0`` hold along the *realised* motion, not only for the
command: then ``psi_1`` and ``h_j`` stay non-negative (Xiao & Belta 2019, Thm 4) as long
as ``|d| <= rho``. The price is the tube: in steady state a row that binds holds ``h_j``
at ``rho |a_j| / (alpha_1 alpha_2)`` or more, 2.5 cm per wall at the defaults.

Why ``rho = 0.1 m/s^2``: on the paper run ``|N_1|/m <= 0.041`` (amplitudes 0.05, 0.05,
0.15 N, m = 4 kg), and the lag's share along the upper row's gradient is at most
0.051 m/s^2 while that row binds (14-17 s; measured with ``rho = 0``, 2026-12-19), so
0.1 covers their sum. The guarantee is conditional on that bound: the lag reaches
0.9 m/s^2 in the turns of the first 10 s, where no tube row binds, and the attacker
observers' errors (``vhat_a``, ``ahat_a`` standing for ``v_a``, ``a_a``) are not covered.
``rho = 0`` (variant ``nominal``) gives the rows of the nominal model.

What the filter measures: the attacker positions ``p_a,i`` only. Their velocities
``v_a,i`` and accelerations ``a_a,i`` are *estimated from positions* by a third-order
linear observer per attacker in the controller state (triple pole at ``-omega_o``)::

    e = p_a - phat_a
    phat_a' = vhat_a + 3 omega_o e,   vhat_a' = ahat_a + 3 omega_o^2 e,   ahat_a' = omega_o^3 e

started at ``phat_a(0) = p_a(0)``, ``vhat_a(0) = ahat_a(0) = 0``. The estimates
``vhat_a,i``, ``ahat_a,i`` stand for ``v_a,i``, ``a_a,i`` in ``h'`` and ``h''``.
``omega_o`` follows the attacker sensor's declared noise by the composite barrier's law
(:meth:`AttackerObserver.bandwidth_for`): ``h''`` carries ``ahat_a`` into the rows'
bounds as D6 carries it into u, so the same budget applies. Without noise it is
``observer_bandwidth``.

Nominal law: the attraction and damping of M_2 (same gains, no repulsion), so the
two baselines differ only in how they keep away from the attacker::

    a_nom = -k_p (p - p_d(s, d_a)) - k_d (pdot - (dp_d/ds) sdot),   u_nom = m (g e_z - a_nom)

and the path parameter advances at ``v_d`` as in M_2: ``s'' = -K_s (sdot - v_d(s, d_a))``.

The QP, solved at every control evaluation (3 variables, ``N + 2`` rows, 6 bounds)::

    u* = argmin |u - u_nom|^2   s.t.   A u <= b,   lo <= u <= hi

with the thrust bounds as a box inscribed in the ball ``|u| <= F_max`` and a floor
on the vertical component (the arctan of eq (59) needs ``u_3 > 0``)::

    lo = (-F_max/2, -F_max/2, F_min),   hi = (F_max/2, F_max/2, F_max/sqrt 2)

(``|u|^2 <= F_max^2/4 + F_max^2/4 + F_max^2/2``).

The solver: the dual active-set method of Goldfarb & Idnani,
:func:`quadguard.control.qp.project_halfspaces`, on the ``N + 8`` rows ``A u <= b``,
``u <= hi``, ``-u <= -lo``. Why this one:

* it is exact: a finite sequence of steps, each an ``n x n`` solve on the active rows,
  ends at the minimiser to round-off (the tests check the KKT conditions, and that it
  reproduces the closed form :func:`project_box_halfspace` on one row to round-off),
  and it leaves ``u_nom`` untouched, bit for bit, when it satisfies every row;
* it proves infeasibility exactly (a violated row that is a non-positive combination
  of active ones) and names the rows that conflict;
* its cost is linear in N: one pass over the rows and a 3 x 3 (4 x 4 for the
  fallback) solve per step, and about one step per row active at the optimum (at most
  8 on random problems of 1 to 7 rows, at most 6 in the paper run, 15 with the
  fallback);
* it is a ``lax.while_loop`` of fixed-shape arrays, so it jits and ``vmap``s, and M_3
  batches like M_1. (Call it under ``jax.jit``: outside one, each call traces anew.)

The candidates it was weighed against. qpax 0.1.4 (a JAX primal-dual interior-point
QP solver) installs and jits and ``vmap``s in float64, and after 20 iterations its
answer matched this one to 8e-13 N on 400 random four-row problems; but in float64
its convergence test never fired at tolerances of 1e-9 or below (so it always runs
``max_iter`` iterations: a batch took 6 to 8 times as long as this solver), it
certifies nothing when the rows conflict (on ``u_3 >= 50``, ``u_3 <= 20`` it returned
an unconverged point outside the thrust box), and its elastic mode softens every
inequality, the thrust box too. A Mehrotra interior-point method of our own (linear
in N) reached only about 1e-9 N in 40 iterations and stalled, oscillating, on about
one random problem in a thousand.
Enumerating active sets as :func:`quadguard.control.qp.project_rows` does is exact
but grows as ``(N + 8)^3``.

Infeasibility: when no ``u`` in the box satisfies every row, the filter returns the box
point that minimises the worst row violation, measured as a distance in thrust space
(``(a_j^T u - b_j)/|a_j|``), and among those the one closest to ``u_nom``: the
generalisation of the one-row fallback (the box point minimising ``a^T u``). It is the
same solver on ``(u, tau)``, with one slack ``t = tau / sqrt(w)`` shared by every row::

    min 1/2 |u - u_nom|^2 + w/2 t^2   s.t.   (a_j^T u - b_j)/|a_j| <= t,   lo <= u <= hi

(``w = fallback_weight``): ``u`` is then exactly the closest box point whose rows are
violated by at most ``t``, and ``t`` is the least worst violation ``t*`` wherever that
linear programme's minimum is a vertex with room to spare (the tests compare it with
an LP solver), and never more than ``t* + |u* - u_nom|^2 / (2 w t*)`` (``u*`` the exact
fallback). The report, as with one row:
signal ``qp_infeasible = 1``, a positive ``cbf_residual`` (the largest ``a_j^T u -
b_j``), and ``qp_rows_violated`` (1 where row ``j`` is violated, rows in the order
above); ``qp_rows_conflict`` names the rows the solver found to exclude each other
(``qp_bounds_conflict`` 1 when a thrust bound is among them); ``quadguard compare``
counts the infeasible samples and their duration.

Signals: ``h``, ``hdot``, ``psi1`` are those of the nearest threat's safety row
(the least ``h_i``; ``h`` is the summary's safety margin), ``h_rows``, ``hdot_rows``,
``psi1_rows`` every row's; ``qp_row_residual`` (``a_j^T u - b_j``), ``qp_lambda_rows``
(the multipliers, ``u = u_nom - A^T lambda - (box)``; in the fallback those of its
problem, of order ``w t``), ``qp_rows_active``,
``qp_rows_violated`` per row; ``qp_lambda`` the largest multiplier, ``qp_active`` 1
when some row is active and the QP feasible, ``qp_bounds_active`` 1 when a thrust
bound is active, ``qp_worst_violation`` the fallback's ``t`` (0 when feasible),
``qp_iterations`` the solver's steps.

On the paper scenario with ``alpha_1 = alpha_2 = 1``, as the attacker closes in the
tube ``eps < d_e < Omega_H`` narrows faster than those rates let ``h_upper`` and
``h_lower`` fall: both rows bind from 7.07 s, their multipliers grow past 1,000 N by
7.71 s, and from 7.72 s no thrust in the box meets the upper row together with the
safety row (from 7.86 s, the upper row alone); the box-corner thrust of the fallback
then drives the attitude loop's rhohat_J from 0.54 to 475 and the run stalls at 8.29 s
(the step budget). With ``alpha_1 = alpha_2 = 2`` every row is feasible on every sample
of the 20 s run (largest residual 7e-15 N). With the nominal rows (``rho = 0``) the run
completes in 1,980 steps with margins 1.148 / -0.0073 / 0.115 m: the 7 mm upper
violation, 14.8-17.9 s, is the realised thrust lagging the command through the attitude
loop, not the QP. With the robust rows (``rho = 0.1``) it completes in 2,031 steps with
margins 1.184 / 0.0167 / 0.117 m and peak thrust 46.0 N (``rho = 0.05``: 0.0046 m of
upper margin; 0.2: 0.040 m; 0.5: 0.094 m in 2,752 steps, 49.2 N). So the
defaults are 2 /s: 1 /s was chosen when M_3 guarded the safety row alone, and a filter
that guards the performance tube must let its rows fall as fast as the tube narrows.

The commanded ``u`` satisfies every HOCBF inequality (when feasible); the vehicle produces
``F R(Theta) e_z``, which lags it through the attitude loop (the same extraction
(57)-(59) and adaptive loop (40)-(43) as M_1), so the guarantee on the realised motion
holds while that lag and ``N_1/m`` stay within ``rho``. ``terminates_on_violation = False``: the law stays
defined past a violation and the simulation runs on to the end.
"""

from __future__ import annotations

from typing import ClassVar, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from quadguard.control.attitude import AttitudeLoop, AttitudeState
from quadguard.control.base import (
    AbstractController,
    ControlOutput,
    attitude_stage,
    start_command_filter,
)
from quadguard.control.observer import NOISE_BUDGET, AttackerObserver, ObserverState
from quadguard.control.qp import OPTIMAL, project_halfspaces
from quadguard.model.rigid_body import E_Z, PlantState
from quadguard.errors import QuadguardError
from quadguard.scenario.spec import Knowledge, Scenario, initial_path_speed

Scalar = Float[Array, ""]
Vec3 = Float[Array, "3"]
Rows = Float[Array, " R"]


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
    """Exact Euclidean projection of ``u0`` onto ``{u : a^T u <= b, lo <= u <= hi}``: the
    one-row case in closed form (the filter was this before it had a row per
    constraint; kept as the reference :func:`solve_thrust_qp` must reproduce).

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


class ThrustQPSolution(NamedTuple):
    """Solution of ``min |u - u0|^2  s.t.  A u <= b,  lo <= u <= hi`` (:func:`solve_thrust_qp`).

    Attributes:
        u: the minimiser; when infeasible, the fallback of the module docstring (the
            box point minimising the worst row violation, closest to ``u0``).
        lam: the rows' multipliers (``u = u0 - A^T lam - lam_upper + lam_lower``).
        lam_upper, lam_lower: the multipliers of ``u <= hi`` and ``u >= lo``.
        residual: ``A u - b``; ``<= 0`` (to round-off) on every row when feasible.
        active: the rows with a positive multiplier.
        bounds_active: at least one box bound has a positive multiplier.
        infeasible: no ``u`` in the box satisfies every row.
        violated: the rows ``u`` violates (all false when feasible).
        conflict: when infeasible, the rows the solver found cannot hold together (with
            ``bounds_conflict``, the box bounds among them): a violated row that is a
            non-positive combination of the others; all false when feasible.
        bounds_conflict: some thrust bound is part of that conflict.
        worst: the fallback's worst violation ``t`` (a distance in ``u``, N); 0 when feasible.
        iterations: the solver's steps (the hard QP's, plus the fallback's).
    """

    u: Vec3
    lam: Rows
    lam_upper: Vec3
    lam_lower: Vec3
    residual: Rows
    active: Bool[Array, " R"]
    bounds_active: Bool[Array, ""]
    infeasible: Bool[Array, ""]
    violated: Bool[Array, " R"]
    conflict: Bool[Array, " R"]
    bounds_conflict: Bool[Array, ""]
    worst: Scalar
    iterations: Int[Array, ""]


def solve_thrust_qp(
    u0: Vec3, A: Float[Array, "R 3"], b: Rows, lo: Vec3, hi: Vec3, fallback_weight: float = 1e6
) -> ThrustQPSolution:
    """The filter's QP with every row and the thrust box, exactly (module docstring).

    The hard QP by :func:`~quadguard.control.qp.project_halfspaces`; where it has no
    solution (or, never met, the solver stalls), the least-worst-violation fallback
    on ``(u, tau)``, ``tau = sqrt(fallback_weight) t``. Requires ``lo <= hi``.

    Args:
        u0: the nominal input.
        A, b: the rows ``A u <= b``, ``(R, 3)`` and ``(R,)``.
        lo, hi: the box.
        fallback_weight: ``w`` of the fallback (the price of a violation against a
            change of ``u``, both in N).

    Returns:
        A :class:`ThrustQPSolution`.
    """
    u0, A, b, lo, hi = (jnp.asarray(x, dtype=jnp.float64) for x in (u0, A, b, lo, hi))
    R = A.shape[0]
    eye = jnp.eye(3)
    G = jnp.concatenate([A, eye, -eye])
    h = jnp.concatenate([b, hi, -lo])
    hard = project_halfspaces(u0, G, h)
    feasible = hard.status == OPTIMAL

    # the fallback: one slack t = tau c shared by the rows, each row scaled to unit |a_j|
    c = 1.0 / jnp.sqrt(jnp.asarray(fallback_weight, dtype=jnp.float64))
    norms = jnp.linalg.norm(A, axis=1)
    unit = jnp.where(norms > 0.0, norms, 1.0)
    G4 = jnp.concatenate(
        [
            jnp.concatenate([A / unit[:, None], -c * jnp.ones((R, 1))], axis=1),
            jnp.concatenate([eye, jnp.zeros((3, 1))], axis=1),
            jnp.concatenate([-eye, jnp.zeros((3, 1))], axis=1),
        ]
    )
    h4 = jnp.concatenate([b / unit, hi, -lo])

    def fallback(_):
        sol = project_halfspaces(jnp.concatenate([u0, jnp.zeros(1)]), G4, h4)
        lam = jnp.concatenate([sol.multipliers[:R] / unit, sol.multipliers[R:]])  # per row of G
        return sol.x[:3], sol.x[3] * c, lam, sol.iterations

    def skip(_):
        return u0, jnp.asarray(0.0), jnp.zeros(R + 6), jnp.asarray(0, dtype=jnp.int32)

    u_f, t, lam_f, it_f = jax.lax.cond(feasible, skip, fallback, None)
    u = jnp.where(feasible, hard.x, u_f)
    lam = jnp.where(feasible, hard.multipliers, lam_f)
    u = jnp.clip(u, lo, hi)  # the solver meets the bounds to round-off; the command meets them exactly
    residual = A @ u - b
    infeasible = ~feasible
    scale = jnp.abs(b) + norms * jnp.linalg.norm(u)
    return ThrustQPSolution(
        u=u,
        lam=lam[:R],
        lam_upper=lam[R : R + 3],
        lam_lower=lam[R + 3 :],
        residual=residual,
        active=lam[:R] > 0.0,
        bounds_active=jnp.any(lam[R:] > 0.0),
        infeasible=infeasible,
        violated=infeasible & (residual > 1e-12 * scale),
        conflict=hard.conflict[:R],
        bounds_conflict=jnp.any(hard.conflict[R:]),
        worst=jnp.where(feasible, 0.0, jnp.maximum(t, 0.0)),
        iterations=hard.iterations + it_f,
    )


# --- the controller ---------------------------------------------------------------------


class CBFQPState(eqx.Module):
    """Controller state: path parameter, attacker observers, attitude loop."""

    s: Scalar
    sdot: Scalar
    p_a_hat: Float[Array, "N 3"]  # observer estimates of the attackers' positions
    v_a_hat: Float[Array, "N 3"]  # ... of their velocities
    a_a_hat: Float[Array, "N 3"]  # ... of their accelerations
    attitude: AttitudeState


class CBFRows(NamedTuple):
    """The HOCBF rows ``A u <= b`` (safety of attackers 1..N, upper, lower) and the
    barrier values they came from."""

    A: Float[Array, "R 3"]
    b: Rows
    h: Rows
    hdot: Rows
    psi1: Rows


def _norm(x: Float[Array, "... 3"]) -> Float[Array, "..."]:
    """``|x|`` along the last axis, with derivatives 0 (not NaN) at ``x = 0``."""
    sq = jnp.sum(x * x, axis=-1)
    pos = sq > 0.0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)


class CBFQP(AbstractController):
    """Nominal tracking law + HOCBF-QP safety filter M_3 (see the module docstring).

    Attributes:
        k_p, k_d: nominal PD gains (M_2's kappa_1 = 0.4, kappa_2 = 1).
        alpha_1, alpha_2: the linear class-K gains of the HOCBF, 1/s (every row).
        thrust_to_weight: ``F_max / (m g)``.
        min_thrust_ratio: ``F_min / (m g)``, the floor on ``u_3``.
        observer_bandwidth: ``omega_o`` of the attacker observers, rad/s, with a noiseless
            attacker sensor, and the most the noise law allows.
        observer_noise_budget: ``B`` of :class:`AttackerObserver`'s noise law
            (``omega_o = min(observer_bandwidth, (B^2 / r)^(1/5))``), or ``None`` for
            ``omega_o`` fixed at ``observer_bandwidth``.
        fallback_weight: ``w`` of the infeasible case's fallback (module docstring).
        attitude: the attitude loop (the same default as M_1).
    """

    k_p: float = eqx.field(static=True, default=0.4)
    k_d: float = eqx.field(static=True, default=1.0)
    alpha_1: float = eqx.field(static=True, default=2.0)  # 1/s; 1 lets the tube outrun the rows (docstring)
    alpha_2: float = eqx.field(static=True, default=2.0)
    thrust_to_weight: float = eqx.field(static=True, default=2.5)
    min_thrust_ratio: float = eqx.field(static=True, default=0.1)
    observer_bandwidth: float = eqx.field(static=True, default=20.0)
    observer_noise_budget: float | None = eqx.field(static=True, default=NOISE_BUDGET)
    fallback_weight: float = eqx.field(static=True, default=1e6)
    disturbance_bound: float = eqx.field(static=True, default=0.1)  # rho, m/s^2 (module docstring)
    attitude: AttitudeLoop = AttitudeLoop(integral_damping=0.5)  # M_1's default loop (D2, D3, D5)

    name: ClassVar[str] = "cbf_qp"
    terminates_on_violation: ClassVar[bool] = False

    def __check_init__(self):
        example = "CBFQP(alpha_1=1.0, alpha_2=1.0, thrust_to_weight=2.5, min_thrust_ratio=0.1)"
        for field in ("k_p", "k_d", "alpha_1", "alpha_2", "thrust_to_weight", "observer_bandwidth", "fallback_weight"):
            if not getattr(self, field) > 0:
                raise QuadguardError(f"CBFQP.{field} must be positive; got {getattr(self, field)} ({example})")
        if not self.disturbance_bound >= 0:
            raise QuadguardError(
                f"CBFQP.disturbance_bound must be >= 0 (m/s^2, 0 for the nominal rows); got {self.disturbance_bound}"
            )
        if self.observer_noise_budget is not None and not self.observer_noise_budget > 0:
            raise QuadguardError(
                f"CBFQP.observer_noise_budget must be positive, or None for a fixed bandwidth; got {self.observer_noise_budget}"
            )
        if not 0 < self.min_thrust_ratio < self.thrust_to_weight / 2**0.5:
            raise QuadguardError(
                "CBFQP.min_thrust_ratio must lie in (0, thrust_to_weight/sqrt(2)) so the thrust box "
                f"is not empty; got {self.min_thrust_ratio} with thrust_to_weight = "
                f"{self.thrust_to_weight} ({example})"
            )

    @classmethod
    def variants(cls) -> dict[str, CBFQP]:
        """The named variants (``quadguard run --controller cbf_qp --variant NAME``):
        ``default`` (rows robust to ``rho = 0.1 m/s^2``) and ``nominal`` (``rho = 0``, the
        rows on the nominal model, as M_3 was until 2026-12-19)."""
        return {"default": cls(), "nominal": cls(disturbance_bound=0.0)}

    @property
    def variant(self) -> str:
        for name, ctrl in CBFQP.variants().items():
            if ctrl == self:
                return name
        return "custom"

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

    @staticmethod
    def barriers(knowledge: Knowledge, s: Scalar, p: Vec3, p_a: Float[Array, "N 3"]) -> Rows:
        """``h = (h_1, ..., h_N, h_upper, h_lower)`` at ``(s, p, p_a)`` (module docstring)."""
        mission = knowledge.mission
        n = p_a.shape[0]
        d_a = _norm(p - p_a)
        d_e = _norm(p - mission.path(s, d_a))
        return jnp.concatenate(
            [d_a - mission.bounds_a(s, n), jnp.stack([mission.bound_H(s, d_a) - d_e, d_e - mission.eps])]
        )

    def rows(
        self,
        knowledge: Knowledge,
        s: Scalar,
        sdot: Scalar,
        sddot: Scalar,
        p: Vec3,
        v: Vec3,
        p_a: Float[Array, "N 3"],
        v_a: Float[Array, "N 3"],
        a_a: Float[Array, "N 3"],
    ) -> CBFRows:
        """Every HOCBF inequality as ``A u <= b`` (module docstring): ``N + 2`` rows."""
        m, g = knowledge.m, knowledge.g

        def h_fn(s_, p_, pa_):
            return self.barriers(knowledge, s_, p_, pa_)

        def hdot_fn(s_, p_, pa_, sd_, v_, va_):
            return jax.jvp(h_fn, (s_, p_, pa_), (sd_, v_, va_))[1]

        h = h_fn(s, p, p_a)
        hdot = hdot_fn(s, p, p_a, sdot, v, v_a)
        acc0 = g * E_Z  # pddot with u = 0
        _, hddot0 = jax.jvp(hdot_fn, (s, p, p_a, sdot, v, v_a), (sdot, v, v_a, sddot, acc0, a_a))
        A = jax.jacfwd(h_fn, argnums=1)(s, p, p_a)  # (N + 2, 3): grad_p h_j; pddot = g e_z - u/m
        a1, a2 = self.alpha_1, self.alpha_2
        rho = self.disturbance_bound
        b = m * (hddot0 + (a1 + a2) * hdot + a1 * a2 * h - rho * _norm(A))
        return CBFRows(A=A, b=b, h=h, hdot=hdot, psi1=hdot + a1 * h)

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

        # attacker observers (velocity and acceleration from positions), one per attacker
        observer = AttackerObserver(self.observer_bandwidth, self.observer_noise_budget)
        obs_dot = observer(
            p_a,
            ObserverState(p_a_hat=state.p_a_hat, v_a_hat=state.v_a_hat, a_a_hat=state.a_a_hat),
            observer.bandwidth_for(knowledge.attacker_noise_density),
        )

        u_nom = self.nominal(knowledge, s, sdot, p, v, p_a)
        n = p_a.shape[0]
        rows = self.rows(knowledge, s, sdot, sddot, p, v, p_a, state.v_a_hat, state.a_a_hat)
        lo, hi = self.thrust_box(knowledge.m, knowledge.g)
        qp = solve_thrust_qp(u_nom, rows.A, rows.b, lo, hi, self.fallback_weight)
        u = qp.u
        nearest = jnp.argmin(rows.h[:n])  # the nearest threat's safety row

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
            "h": rows.h[nearest],
            "hdot": rows.hdot[nearest],
            "psi1": rows.psi1[nearest],
            "h_rows": rows.h,
            "hdot_rows": rows.hdot,
            "psi1_rows": rows.psi1,
            "cbf_residual": jnp.max(qp.residual),
            "qp_row_residual": qp.residual,
            "qp_lambda": jnp.max(qp.lam),
            "qp_lambda_rows": qp.lam,
            "qp_active": as_float(jnp.any(qp.active) & ~qp.infeasible),
            "qp_rows_active": as_float(qp.active),
            "qp_bounds_active": as_float(qp.bounds_active),
            "qp_infeasible": as_float(qp.infeasible),
            "qp_rows_violated": as_float(qp.violated),
            "qp_rows_conflict": as_float(qp.conflict),
            "qp_bounds_conflict": as_float(qp.bounds_conflict),
            "qp_worst_violation": qp.worst,
            "qp_iterations": as_float(qp.iterations),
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
