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

    xs, lams, violations = [], [], []
    for active in itertools.product((False, True), repeat=m):
        fm = jnp.asarray(active, dtype=A.dtype)
        # the active rows' KKT system, the inactive rows' multipliers pinned to zero
        K = gram * jnp.outer(fm, fm) + jnp.diag(1.0 - fm)
        lam = jnp.linalg.solve(K, residual * fm)
        x = x0 - A.T @ lam
        # how far this active set is from the KKT conditions: a negative multiplier or
        # a violated row; <= 0 exactly for the optimum (which is unique)
        violations.append(jnp.maximum(jnp.max(-lam), jnp.max(A @ x - b - lam * inv_w)))
        xs.append(x)
        lams.append(lam)
    best = jnp.argmin(jnp.stack(violations))
    lam = jnp.maximum(jnp.stack(lams)[best], 0.0)
    return RowsSolution(x=jnp.stack(xs)[best], multipliers=lam, slack=lam * inv_w, active=lam > 0.0)
