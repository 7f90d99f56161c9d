"""The composite barrier function of Section IV (eqs 14-16).

With ``d_a = |p - p_a|``, ``p_d = p_d(s, d_a)``, ``d_e = |p - p_d|``,
``d_e2 = d_e - 2 eps`` and ``Omega_H2 = Omega_H(s, d_a) - 2 eps``::

    eta_e = Omega_H2 d_e2 / ((Omega_H2 - d_e2)(eps + d_e2))                 (14)
    eta_a = 1 / (d_a - Omega_a(s))
    V_p   = 1/2 eta_e^2 + 1/2 eta_a^2                                      (15)

``V_p`` depends on time only through ``(s, p, p_a)``, so eq (16)
``V_p' = g_s sdot + G_2^T pdot - G_1^T pdot_a`` holds with::

    g_s = dV_p/ds,   G_2 = grad_p V_p,   G_1 = -grad_{p_a} V_p.

With N attackers ``p_a`` is ``(N, 3)``, one row per attacker: the composite barrier
carries one safety term per attacker, ``V_p = 1/2 eta_e^2 + sum_i 1/2 eta_a,i^2`` with
``eta_a,i = 1/(d_a,i - Omega_a,i(s))``, ``p_d``, ``v_d`` and ``Omega_H`` see the
nearest-threat distance (:meth:`~quadguard.scenario.spec.Mission.threat`), and
``G_1 = -grad_{p_a} V_p`` is ``(N, 3)``: row i multiplies attacker i's velocity in (16).

Those are computed here by ``jax.grad``: the printed (16) has two typos (``d eta_e``
for ``d eta_a`` in ``g_s`` and in ``G_1``, see docs/deviations.md) that the gradient
reading makes moot, and a user-defined path or constraint needs no hand derivation.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from quadguard.control.lookahead import LookAhead
from quadguard.scenario.spec import Mission

Scalar = Float[Array, ""]
Vec3 = Float[Array, "3"]


class Geometry(NamedTuple):
    """Distances and constraint values at one instant (N attackers)."""

    d_a: Float[Array, " N"]  # attacker distances |p - p_a,i|         (7)
    p_d: Vec3  # desired position p_d(s, d_a)
    d_e: Scalar  # tracking distance |p - p_d|              (9)
    Omega_a: Float[Array, " N"]  # safety bounds Omega_a,i(s)         (8)
    Omega_H: Scalar  # performance bound Omega_H(s, d_a)         (10)


def geometry(mission: Mission, s: Scalar, p: Vec3, p_a: Float[Array, "N 3"]) -> Geometry:
    """The distances and bounds for the vehicle at ``p`` and the attackers at ``p_a``
    (``(N, 3)``; a single attacker may be given as a 3-vector)."""
    p_a = jnp.reshape(p_a, (-1, 3))
    d_a = jnp.linalg.norm(p - p_a, axis=-1)
    p_d = mission.path(s, d_a)
    return Geometry(
        d_a=d_a,
        p_d=p_d,
        d_e=jnp.linalg.norm(p - p_d),
        Omega_a=mission.bounds_a(s, p_a.shape[0]),
        Omega_H=mission.bound_H(s, d_a),
    )


def eta_e(d_e: Scalar, Omega_H: Scalar, eps: Scalar) -> Scalar:
    """Transformed tracking error of eq (14); zero at d_e = 2 eps, infinite at
    d_e = eps and d_e = Omega_H."""
    d_e2 = d_e - 2.0 * eps
    Omega_H2 = Omega_H - 2.0 * eps
    return Omega_H2 * d_e2 / ((Omega_H2 - d_e2) * (eps + d_e2))


def eta_a(d_a: Scalar, Omega_a: Scalar) -> Scalar:
    """Transformed safety distance of eq (14); infinite at d_a = Omega_a."""
    return 1.0 / (d_a - Omega_a)


def safety_distance(
    mission: Mission,
    s: Scalar,
    p: Vec3,
    p_a: Float[Array, "N 3"],
    v_a: Float[Array, "N 3"],
    lookahead: LookAhead,
    geo: Geometry | None = None,
) -> Float[Array, " N"]:
    """D9's distance of each attacker (:class:`~quadguard.control.lookahead.LookAhead`),
    with the attacker's velocity ``v_a`` taken relative to the vehicle flying the path at
    its reference velocity ``a0 = (dp_d/ds) v_d(s, d_a)``. A function of
    ``(s, p, p_a, v_a)`` only, like V_p, so Step 1 keeps its form; ``<= d_a``."""
    p_a = jnp.reshape(p_a, (-1, 3))
    geo = geometry(mission, s, p, p_a) if geo is None else geo
    a0 = jax.jacfwd(mission.path, argnums=0)(s, geo.d_a) * mission.speed(s, geo.d_a)
    return lookahead.distance(p - p_a, jnp.reshape(v_a, (-1, 3)) - a0, geo.Omega_a)


def barrier_terms(
    mission: Mission,
    s: Scalar,
    p: Vec3,
    p_a: Float[Array, "N 3"],
    v_a: Float[Array, "N 3"] | None = None,
    lookahead: LookAhead | None = None,
) -> Float[Array, " 1+N"]:
    """The terms of eq (15), ``(eta_e^2/2, eta_a,1^2/2, ..., eta_a,N^2/2)``: tracking,
    then safety, one per attacker.

    With an attacker velocity ``v_a`` and a ``lookahead`` (D9), each safety term is that
    of the look-ahead distance, ``eta_a,i = 1/(d_p,i - Omega_a,i(s))`` with ``d_p`` of
    :func:`safety_distance`; the tracking term is unchanged."""
    geo = geometry(mission, s, p, p_a)
    d_safe = geo.d_a if lookahead is None else safety_distance(mission, s, p, p_a, v_a, lookahead, geo)
    return jnp.concatenate([(0.5 * eta_e(geo.d_e, geo.Omega_H, mission.eps) ** 2)[None], 0.5 * eta_a(d_safe, geo.Omega_a) ** 2])


def composite_barrier(mission: Mission, s: Scalar, p: Vec3, p_a: Float[Array, "N 3"]) -> Scalar:
    """V_p(s, p, p_a) of eq (15)."""
    terms = barrier_terms(mission, s, p, p_a)
    return terms[0] + jnp.sum(terms[1:])


class BarrierGradients(NamedTuple):
    """The partial derivatives of eq (16), plus the value."""

    V_p: Scalar
    g_s: Scalar  # dV_p/ds
    G_2: Vec3  # grad_p V_p
    G_1: Float[Array, "N 3"]  # -grad_{p_a} V_p, one row per attacker


def barrier_gradients(mission: Mission, s: Scalar, p: Vec3, p_a: Float[Array, "N 3"]) -> BarrierGradients:
    """(V_p, g_s, G_2, G_1) by reverse-mode differentiation of :func:`composite_barrier`."""
    V_p, (g_s, G_2, minus_G_1) = jax.value_and_grad(composite_barrier, argnums=(1, 2, 3))(
        mission, s, p, p_a
    )
    return BarrierGradients(V_p=V_p, g_s=g_s, G_2=G_2, G_1=-minus_G_1)


class CriticalPoint(NamedTuple):
    """How close ``p`` is to a critical point of ``V_p(s, ., p_a)``, and of which kind."""

    V_p: Scalar
    G_2_norm: Scalar  # |grad_p V_p|
    balance: Scalar  # |G_e + G_a| / (|G_e| + |G_a|): 1 no cancellation, 0 the two pulls cancel
    hessian_eigenvalues: Float[Array, "3"]  # of grad_p^2 V_p, ascending
    alignment: Scalar  # cos of the angle between p_d - p and p_a - p


def critical_point(mission: Mission, s: Scalar, p: Vec3, p_a: Vec3) -> CriticalPoint:
    """The character of ``p`` as a point of ``V_p(s, ., p_a)`` (docs/zoo.md).

    ``G_e = grad_p eta_e^2/2`` pulls towards the tube, ``G_a = grad_p eta_a^2/2`` away
    from the attacker; where they cancel (``balance`` near 0) Step 1 cannot be met by
    any velocity, since ``V_p' = g_s sdot - G_1^T pdot_a`` there whatever ``pdot`` is.
    When ``p_d`` lies between the vehicle and the attacker (``alignment`` near 1) such a
    point is a local *minimum* of ``V_p`` in ``p`` with ``V_p > 0``: moving sideways by
    ``h`` changes ``V_p`` by ``|G_e| (1/d_e - 1/d_a) h^2 / 2 > 0`` for ``d_e < d_a``.
    """
    p_a = jnp.reshape(p_a, (-1, 3))
    grads = jax.jacfwd(barrier_terms, argnums=2)(mission, s, p, p_a)
    G_e, G_a = grads[0], jnp.sum(grads[1:], axis=0)
    H = jax.hessian(composite_barrier, argnums=2)(mission, s, p, p_a)
    G_2 = G_e + G_a
    geo = geometry(mission, s, p, p_a)
    nearest = jnp.argmin(geo.d_a - geo.Omega_a)  # with several attackers: the nearest threat's direction
    to_pd, to_pa = geo.p_d - p, p_a[nearest] - p
    return CriticalPoint(
        V_p=composite_barrier(mission, s, p, p_a),
        G_2_norm=jnp.linalg.norm(G_2),
        balance=jnp.linalg.norm(G_2) / (jnp.linalg.norm(G_e) + jnp.linalg.norm(G_a)),
        hessian_eigenvalues=jnp.linalg.eigvalsh(H),
        alignment=to_pd @ to_pa / (jnp.linalg.norm(to_pd) * jnp.linalg.norm(to_pa)),
    )


def margins(geo: Geometry, eps: Scalar) -> dict[str, Scalar]:
    """Signed constraint margins; all positive inside the admissible set.

    * ``safety``: d_a - Omega_a(s)                         (eq 8); with several
      attackers the nearest threat's, ``min_i d_a,i - Omega_a,i(s)``
      (:func:`safety_margins` has each)
    * ``upper``:  Omega_H(s, d_a) - d_e                    (eq 10)
    * ``lower``:  d_e - eps                                (eq 11)
    * ``bound``:  Omega_H(s, d_a) - 2 eps, the barrier's own domain (Omega_H2 > 0)
    """
    return {
        "safety": jnp.min(safety_margins(geo)),
        "upper": geo.Omega_H - geo.d_e,
        "lower": geo.d_e - eps,
        "bound": geo.Omega_H - 2.0 * eps,
    }


def safety_margins(geo: Geometry) -> Float[Array, " N"]:
    """``d_a,i - Omega_a,i(s)``, one per attacker (eq 8)."""
    return geo.d_a - geo.Omega_a


def admissible_margin(
    mission: Mission, s: Scalar, p_a: Vec3, r_max: float = 20.0, n: int = 401, inflation: Scalar = 0.0
) -> Scalar:
    """How much room the constraints leave at one instant, whatever the vehicle does:
    ``max_p min(d_a - Omega_a, Omega_H - d_e, d_e - eps)`` over positions ``p``, for the
    path parameter ``s`` and the attacker at ``p_a``. Negative: no position satisfies
    every constraint (the scenario asks the impossible there), whatever the controller.

    For a given tracking distance ``d_e = r`` the attacker distance is largest on the
    ray from ``p_a`` through ``p_d`` (triangle inequality), and ``Omega_a`` does not
    depend on ``p`` while ``Omega_H`` is evaluated at that ``d_a``; so the maximum is a
    search over ``r`` on that ray (``n`` points in ``[0, r_max]``), with ``p_d(s, d_a)``
    and ``d_a`` made consistent by three fixed-point passes. Where ``Omega_H`` falls
    with ``d_a`` (an environment-aware funnel) the ray is where the maximum lies;
    exact when ``p_d`` does not depend on ``d_a``. A positive value is certified (the
    point on the ray is admissible); a negative one means no admissible point lies on
    that ray.

    With several attackers the search runs along the ray from each attacker through
    ``p_d`` and keeps every attacker's safety margin; the largest value found is a
    certified lower bound of the room (no longer the exact maximum).

    ``inflation`` (m) is an uncertainty in the attackers' positions: each distance is
    taken ``inflation`` shorter, which is the worst case over a ball of that radius
    about each ``p_a`` (``Omega_H`` grows with ``d_a`` where the funnel is
    environment-aware, as on the paper's).
    """
    p_a = jnp.reshape(p_a, (-1, 3))
    n_att = p_a.shape[0]
    Omega_a = mission.bounds_a(s, n_att)
    r = jnp.linspace(0.0, r_max, n)

    def at(i, r_):
        # on the ray from attacker i through p_d, at r_ from p_d: d_a,i = |p_d - p_a,i| + r_
        # exactly (the triangle inequality's equality case), the others from the point
        def distances(d_a):
            p_d = mission.path(s, d_a)
            ray = p_d - p_a[i]
            length = jnp.linalg.norm(ray)
            u = jnp.where(length > 0, ray / jnp.where(length > 0, length, 1.0), jnp.array([1.0, 0.0, 0.0]))
            d = jnp.linalg.norm(p_d + r_ * u - p_a, axis=-1)
            return jnp.maximum(d.at[i].set(length + r_) - inflation, 1e-6)

        d_a = distances(jnp.full(n_att, 10.0))
        for _ in range(3):
            d_a = distances(d_a)
        return jnp.minimum(jnp.minimum(jnp.min(d_a - Omega_a), mission.bound_H(s, d_a) - r_), r_ - mission.eps)

    return jnp.max(jax.vmap(lambda i: jax.vmap(lambda r_: at(i, r_))(r))(jnp.arange(n_att)))
