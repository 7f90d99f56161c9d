"""Exact projection onto a few half-spaces: the small QPs of the controllers.

    x* = argmin 1/2 |x - x0|^2 + sum_i psi_i(delta_i)
         s.t.   a_i^T x <= b_i + delta_i        (soft row, weight w_i, cap c_i)
                a_i^T x <= b_i                  (hard row, w_i = inf)

    psi_i(delta) = w_i delta^2 / 2                        for w_i delta <= c_i
                 = c_i delta - c_i^2 / (2 w_i)            beyond (Huber)

A soft row is a hard row in the variable (x, sqrt(w) delta), with the extra column
-1/sqrt(w_i); its Gram matrix then has 1/w_i added on the diagonal and stays positive
definite. Its multiplier is lambda_i = psi_i'(delta_i) = min(w_i delta_i, c_i): a cap
c_i (``soft_cap``; infinite by default, the quadratic penalty) bounds how far the row
moves x, |x - x0| along a_i at most c_i, however far its b_i falls. Beyond the cap the
row is *saturated*: lambda_i = c_i is a constant, and x no longer depends on b_i.
With m rows there are 2^m active sets (3^m with caps: inactive, active, saturated).
For each one the KKT system is solved in closed form; the optimum is the active set
whose multipliers are non-negative and whose point satisfies every row. The QP is strictly convex, so that point is unique and
the solution is continuous, piecewise smooth in (x0, a, b); the active set is the one
nearest to the KKT conditions, so rounding never leaves it without an answer. ``jax.jacfwd`` through it
gives the derivative of the active branch, which is what a backstepping design needs
from its stabilising function. m is static and small (the number of barriers), so the
enumeration is a fixed, branch-free, ``vmap``-able computation with no iteration.

Many hard rows in a few dimensions (the CBF-QP filter: one row per attacker, two
performance rows and a box) are :func:`project_halfspaces`: the dual active-set
method of Goldfarb & Idnani (1983) for ``min 1/2 |x - x0|^2  s.t.  G x <= h``. It
starts at the unconstrained minimiser ``x0`` and repeatedly takes the most violated
row ``p``; it moves ``x`` along the part ``z`` of ``g_p`` orthogonal to the active
rows, and the active multipliers along ``-r`` (``g_p = N^T r + z``), until either
row ``p`` holds (it joins the active set) or an active multiplier reaches zero (that
row leaves). Every step raises the dual objective, so the method ends after finitely
many steps with the exact minimiser (to round-off; the active set never holds more
than ``n`` independent rows, so each step is an ``n x n`` solve and one pass over the
rows), or with a certificate of infeasibility: ``g_p = N^T r`` with ``r <= 0``, the
violated row is a non-positive combination of active ones, and ``p`` with the active
rows is a set of rows no ``x`` satisfies together. It is a ``lax.while_loop`` (about
one step per row active at the optimum), jittable and ``vmap``-able, not reverse-mode
differentiable.
"""

from __future__ import annotations

import itertools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

Vec = Float[Array, " n"]


class RowsSolution(NamedTuple):
    x: Vec  # the minimiser
    multipliers: Float[Array, " m"]  # lambda_i >= 0, zero on inactive rows
    slack: Float[Array, " m"]  # delta_i: how far a soft row is given up (0 on hard rows)
    active: Bool[Array, " m"]  # which rows hold with equality


def _solve(K: Float[Array, "m m"], r: Float[Array, " m"]) -> Float[Array, " m"]:
    """K^-1 r; in closed form for one or two rows (the controllers' case), where a
    general LU costs more than the rest of the QP."""
    if K.shape[0] == 1:
        return r / K[0, 0]
    if K.shape[0] == 2:
        det = K[0, 0] * K[1, 1] - K[0, 1] * K[1, 0]
        return jnp.stack([K[1, 1] * r[0] - K[0, 1] * r[1], K[0, 0] * r[1] - K[1, 0] * r[0]]) / det
    return jnp.linalg.solve(K, r)


def _concrete(x) -> np.ndarray | None:
    """``x`` as a NumPy array when it is not a tracer (its value known at trace time),
    else ``None``."""
    if isinstance(x, jax.core.Tracer):
        return None
    return np.broadcast_to(np.asarray(x, dtype=float), np.shape(x))


def project_rows(
    x0: Vec,
    A: Float[Array, "m n"],
    b: Float[Array, " m"],
    soft_weight: Float[Array, " m"] | None = None,
    soft_cap: Float[Array, " m"] | None = None,
) -> RowsSolution:
    """Solve the QP above exactly. ``soft_weight[i] = inf`` (or ``soft_weight=None``
    for all rows) makes row i hard. ``soft_cap[i]`` caps a soft row's multiplier
    (``None``, or ``inf`` for a row: no cap; a hard row is never capped). Hard rows must
    be linearly independent where they are active together (for one hard row: a
    non-zero ``a``)."""
    m = A.shape[0]
    inv_w = jnp.zeros(m) if soft_weight is None else 1.0 / jnp.asarray(soft_weight, dtype=A.dtype)
    gram = A @ A.T + jnp.diag(inv_w)
    if soft_cap is None:
        states, cap, can_saturate = [(0, 1)] * m, jnp.zeros(m), jnp.zeros(m, bool)
    else:
        cap_in = jnp.asarray(soft_cap, dtype=A.dtype)
        can_saturate = jnp.isfinite(cap_in) & (inv_w > 0.0)
        cap = jnp.where(can_saturate, cap_in, 0.0)
        # a row that can never saturate (hard, or uncapped) has two states, not three.
        # That is known at trace time when the caps and weights are given as NumPy
        # arrays or Python numbers (the controllers' are; a jnp operation inside a trace
        # is staged, so its value is not known), and the states left out are never
        # optimal, so the answer is the same
        known_cap = _concrete(soft_cap)
        known_w = np.full(m, np.inf) if soft_weight is None else _concrete(soft_weight)
        if known_cap is None or known_w is None:
            known = np.ones(m, bool)
        else:
            known = np.isfinite(known_cap) & np.isfinite(known_w)
        states = [(0, 1, 2) if known[i] else (0, 1) for i in range(m)]

    best_x, best_lam, best_v = x0, jnp.zeros(m), jnp.inf
    for combo in itertools.product(*states):
        fm = jnp.asarray([c == 1 for c in combo], dtype=A.dtype)  # active, multiplier free
        sat = jnp.asarray([c == 2 for c in combo])  # saturated: multiplier at its cap
        lam_sat = jnp.where(sat, cap, 0.0)
        x_s = x0 - A.T @ lam_sat
        # the active rows' KKT system at the saturated rows' fixed pull, the other
        # multipliers pinned
        K = gram * jnp.outer(fm, fm) + jnp.diag(1.0 - fm)
        lam = _solve(K, (A @ x_s - b) * fm) + lam_sat
        x = x0 - A.T @ lam
        # how far this state is from the KKT conditions: a negative multiplier, an
        # active multiplier above its cap, a violated row (inactive or active), or a
        # saturated row whose slack is inside the quadratic zone; <= 0 exactly for the
        # optimum (which is unique: the objective is strictly convex)
        excess = A @ x - b - lam * inv_w
        v = jnp.max(
            jnp.stack(
                [
                    -lam,
                    jnp.where(sat, -excess, excess),
                    jnp.where(can_saturate & (fm > 0), lam - cap, -jnp.inf),
                    jnp.where(sat & ~can_saturate, jnp.inf, -jnp.inf),
                ]
            )
        )
        better = v < best_v
        best_x, best_lam, best_v = jnp.where(better, x, best_x), jnp.where(better, lam, best_lam), jnp.minimum(v, best_v)
    lam = jnp.maximum(best_lam, 0.0)
    # a saturated row's slack is its violation, a x - b (>= c / w); an active row's, lambda / w
    saturated = can_saturate & (lam >= cap) & (cap > 0)
    slack = jnp.where(saturated, jnp.maximum(A @ best_x - b, lam * inv_w), lam * inv_w)
    return RowsSolution(x=best_x, multipliers=lam, slack=slack, active=lam > 0.0)


# --- many hard rows: the dual active-set method ---------------------------------------

#: :attr:`HalfspacesSolution.status` values
OPTIMAL, INFEASIBLE, STALLED = 1, 2, 3
_RUNNING = 0


class HalfspacesSolution(NamedTuple):
    """Result of :func:`project_halfspaces`.

    Attributes:
        x: the minimiser when ``status == OPTIMAL``; otherwise the last iterate (no
            meaning of its own: the caller chooses a fallback).
        multipliers: ``lambda_i >= 0`` of each row of ``G`` (``x = x0 - G^T lambda``
            at the optimum), zero on inactive rows.
        status: :data:`OPTIMAL`, :data:`INFEASIBLE` (no ``x`` satisfies every row) or
            :data:`STALLED` (``max_iter`` steps without an answer; not met in the tests).
        conflict: with ``INFEASIBLE``, the rows that cannot hold together (the
            violated row and the active rows that exclude it); else all false.
        iterations: the steps taken.
    """

    x: Vec
    multipliers: Float[Array, " m"]
    status: Int[Array, ""]
    conflict: Bool[Array, " m"]
    iterations: Int[Array, ""]


def project_halfspaces(
    x0: Vec, G: Float[Array, "m n"], h: Float[Array, " m"], *, max_iter: int | None = None, rtol: float = 1e-12
) -> HalfspacesSolution:
    """Solve ``min 1/2 |x - x0|^2  s.t.  G x <= h`` exactly by the dual active-set method
    (module docstring).

    Rows are scaled to unit length internally, so that a violation is a distance and
    ``rtol`` relative: row ``i`` counts as violated when ``(g_i^T x - h_i)/|g_i|``
    exceeds ``rtol (|h_i|/|g_i| + |x0|)``. A zero row ``0 <= h_i`` holds or, for
    ``h_i < 0``, is infeasible by itself. A row that is a combination of the active
    ones to within ``1e-7`` of its length (``|z| <= 1e-7 |g_p|``) is treated as
    dependent on them.

    Args:
        x0: the point to project, ``(n,)``; ``n`` is small (each step solves ``n x n``).
        G, h: the rows ``G x <= h``, ``(m, n)`` and ``(m,)``.
        max_iter: the most steps (default ``4 (m + n)``; one step adds or drops a row).
        rtol: the relative tolerance of a violation.

    Returns:
        A :class:`HalfspacesSolution`.
    """
    x0 = jnp.asarray(x0, dtype=jnp.float64)
    G = jnp.asarray(G, dtype=jnp.float64)
    h = jnp.asarray(h, dtype=jnp.float64)
    m, n = G.shape
    max_iter = 4 * (m + n) if max_iter is None else max_iter
    norms = jnp.linalg.norm(G, axis=1)
    nonzero = norms > 0.0
    scale = jnp.where(nonzero, norms, 1.0)
    Gn = G / scale[:, None]
    hn = h / scale
    # the violation tolerance is relative to the problem (|h_i|, |x0|), never to the
    # iterate: near a dependent row a step can throw x far out (z small, t = e/|z|^2
    # large), and a tolerance growing with |x| would then call every row satisfied
    x0_norm = jnp.linalg.norm(x0)

    def body(c):
        x, act, mask, lam, p, lam_p, adding, status, it = c
        running = status == _RUNNING
        in_active = jnp.zeros(m, bool).at[act].max(mask)
        tol = rtol * (jnp.abs(hn) + x0_norm)
        # choose: the most violated row not in the active set
        excess = jnp.where(in_active, -jnp.inf, Gn @ x - hn - tol)
        p_new = jnp.argmax(excess).astype(jnp.int32)
        choose = running & ~adding
        optimal = choose & (excess[p_new] <= 0.0)  # a NaN row is not: it ends as infeasible
        p = jnp.where(choose, p_new, p)
        lam_p = jnp.where(choose, 0.0, lam_p)
        # step: g_p = N^T r + z, z orthogonal to the active rows N
        g_p = Gn[p]
        N = Gn[act] * mask[:, None]
        # by least squares on N^T (an SVD), not the normal equations N N^T r = N g_p:
        # active rows that are nearly dependent square their condition number there,
        # and the sign of r (which rows block, whether p conflicts) is what matters
        r = jnp.linalg.lstsq(N.T, g_p)[0] * mask
        z = g_p - N.T @ r
        zz = z @ z
        # n active rows span R^n: any further row depends on them, whatever round-off
        # leaves in z
        independent = (zz > 1e-14 * (g_p @ g_p)) & (jnp.sum(mask) < n)
        blocking = mask & (r > 0.0)
        ratio = jnp.where(blocking, lam / jnp.where(blocking, r, 1.0), jnp.inf)
        k = jnp.argmin(ratio)
        t_drop = ratio[k]  # the step at which active multiplier k reaches zero
        t_full = jnp.where(independent, (g_p @ x - hn[p]) / jnp.where(independent, zz, 1.0), jnp.inf)  # row p holds
        t = jnp.minimum(t_drop, t_full)
        infeasible = ~jnp.isfinite(t)  # z = 0 and r <= 0: p conflicts with the active rows
        full = t_full <= t_drop
        step = running & ~optimal & ~infeasible
        ts = jnp.where(step, t, 0.0)
        x = x - jnp.where(independent, ts, 0.0) * z
        lam = jnp.where(mask, jnp.maximum(lam - ts * r, 0.0), 0.0)
        lam_p = lam_p + ts
        free = jnp.argmin(mask)  # a free slot exists whenever row p is independent of the active rows
        joins = step & full
        leaves = step & ~full
        act = jnp.where(joins, act.at[free].set(p), act)
        lam = jnp.where(joins, lam.at[free].set(lam_p), jnp.where(leaves, lam.at[k].set(0.0), lam))
        mask = jnp.where(joins, mask.at[free].set(True), jnp.where(leaves, mask.at[k].set(False), mask))
        adding = jnp.where(running, leaves, adding)
        status = jnp.where(running & optimal, OPTIMAL, jnp.where(running & ~optimal & infeasible, INFEASIBLE, status))
        it = it + running.astype(jnp.int32)
        status = jnp.where((status == _RUNNING) & (it >= max_iter), STALLED, status)
        return x, act, mask, lam, p, lam_p, adding, status, it

    i32 = lambda v: jnp.asarray(v, dtype=jnp.int32)  # noqa: E731
    start = (x0, jnp.zeros(n, jnp.int32), jnp.zeros(n, bool), jnp.zeros(n), i32(0), jnp.asarray(0.0), jnp.asarray(False), i32(_RUNNING), i32(0))
    x, act, mask, lam, p, _, _, status, it = jax.lax.while_loop(lambda c: c[7] == _RUNNING, body, start)
    multipliers = jnp.zeros(m).at[act].add(jnp.where(mask, lam, 0.0)) / scale
    infeasible = status == INFEASIBLE
    conflict = jnp.zeros(m, bool).at[act].max(mask & infeasible).at[p].max(infeasible)
    return HalfspacesSolution(x=x, multipliers=jnp.where(nonzero, multipliers, 0.0), status=status, conflict=conflict, iterations=it)
