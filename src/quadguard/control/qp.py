"""Exact projection onto a few half-spaces: the small QPs of the controllers.

    x* = argmin 1/2 |x - x0|^2 + 1/2 sum_i w_i delta_i^2
         s.t.   a_i^T x <= b_i + delta_i        (soft row, weight w_i)
                a_i^T x <= b_i                  (hard row, w_i = inf)

A soft row is a hard row in the variable (x, sqrt(w) delta), with the extra column
-1/sqrt(w_i); its Gram matrix then has 1/w_i added on the diagonal and stays positive
definite. With m rows there are 2^m active sets. For each one the KKT system is solved
in closed form; the optimum is the active set whose multipliers are non-negative and
whose point satisfies every row. The QP is strictly convex, so that point is unique and
the solution is continuous, piecewise smooth in (x0, a, b); the active set is the one
nearest to the KKT conditions, so rounding never leaves it without an answer. ``jax.jacfwd`` through it
gives the derivative of the active branch, which is what a backstepping design needs
from its stabilising function. m is static and small (the number of barriers), so the
enumeration is a fixed, branch-free, ``vmap``-able computation with no iteration.
"""

from __future__ import annotations

import itertools
from typing import NamedTuple

import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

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


def project_rows(
    x0: Vec, A: Float[Array, "m n"], b: Float[Array, " m"], soft_weight: Float[Array, " m"] | None = None
) -> RowsSolution:
    """Solve the QP above exactly. ``soft_weight[i] = inf`` (or ``soft_weight=None``
    for all rows) makes row i hard. Hard rows must be linearly independent where
    they are active together (for one hard row: a non-zero ``a``)."""
    m = A.shape[0]
    inv_w = jnp.zeros(m) if soft_weight is None else 1.0 / jnp.asarray(soft_weight, dtype=A.dtype)
    gram = A @ A.T + jnp.diag(inv_w)
    residual = A @ x0 - b

    best_x, best_lam, best_v = x0, jnp.zeros(m), jnp.inf
    for active in itertools.product((False, True), repeat=m):
        fm = jnp.asarray(active, dtype=A.dtype)
        # the active rows' KKT system, the inactive rows' multipliers pinned to zero
        K = gram * jnp.outer(fm, fm) + jnp.diag(1.0 - fm)
        lam = _solve(K, residual * fm)
        x = x0 - A.T @ lam
        # how far this active set is from the KKT conditions: a negative multiplier or
        # a violated row; <= 0 exactly for the optimum (which is unique)
        v = jnp.maximum(jnp.max(-lam), jnp.max(A @ x - b - lam * inv_w))
        better = v < best_v
        best_x, best_lam, best_v = jnp.where(better, x, best_x), jnp.where(better, lam, best_lam), jnp.minimum(v, best_v)
    lam = jnp.maximum(best_lam, 0.0)
    return RowsSolution(x=best_x, multipliers=lam, slack=lam * inv_w, active=lam > 0.0)
