"""The composite-barrier controller M_1 of Jin & Hu (Sections IV-V, Appendices A-D).

Position loop (Steps 1-2)::

    alpha_v = G_2 N / (G_2^T G_2)                                                (18)
    N       = -K_e eta_e^2 - K_a eta_a^2 - g_s v_d + G_1^T What^T B_a
              - deltahat |G_1|^2 / sqrt(|G_1|^2 + eps_r^2)
    z_v     = pdot - alpha_v,   z_s = sdot - v_d
    u / m   = K_v z_v + G_2 + g e_z - h_s v_d - H_p pdot
              - (d alpha_v/d What) What' - (d alpha_v/d deltahat) deltahat'
              + H_a What^T B_a + deltahat H_a H_a^T z_v / sqrt(|H_a^T z_v|^2 + eps_r^2)
              + muhat_m z_v / sqrt(|z_v|^2 + eps_r^2)                           (24)

with ``h_s = d alpha_v/ds``, ``H_p = d alpha_v/dp`` and ``H_a = -d alpha_v/dp_a``
(Appendix B), the path-parameter timing law (27) and the adaptive laws (29)-(31)::

    s''      = -K_s z_s + v_d,s sdot + v_d,da e_a^T pdot - g_s + z_v^T h_s
               - v_d,da e_a^T What^T B_a - deltahat z_s v_d,da^2 / sqrt(z_s^2 v_d,da^2 + eps_r^2)
    deltahat' = n_da (r(|G_1|) + r(|H_a^T z_v|) + r(|z_s v_d,da|)) - sigma_da deltahat
    What'     = -n_wa B_a c^T - sigma_wa What,   c = G_1 - H_a^T z_v - z_s v_d,da e_a
    muhat_m'  = n_mu r(|z_v|) - sigma_mu muhat_m,          r(x) = x^2 / sqrt(x^2 + eps_r^2)

then the attitude extraction and adaptive attitude loop of :mod:`quadguard.control.attitude`.

Every partial derivative is automatic: ``g_s, G_2, -G_1`` are ``jax.grad`` of V_p;
``h_s``, ``-H_a`` and ``H_p pdot`` are forward-mode derivatives (``jax.jvp``) of
``alpha_v``, pushed along ``s``, each attacker coordinate and ``pdot`` at once (the law
uses ``H_p`` only in ``H_p pdot``, so its other columns are never formed); the estimate terms
``(d alpha_v/d What) What' + (d alpha_v/d deltahat) deltahat'`` are one ``jax.jvp``
of ``alpha_v`` along ``(What', deltahat')`` - the exact contraction, without
materialising the 3 x n x 3 Jacobian.

Variants (docs/deviations.md argues each):

* ``CompositeBarrier.printed()`` - the consistent reading of the printed law.
* ``CompositeBarrier.regularised()`` - quadguard 0.1's default: D1, a regularised
  stabilising function with path feed-forward,
  ``alpha_v = a0 + G_2 (N - G_2^T a0) / (G_2^T G_2 + lambda^2)``, ``a0 = (dp_d/ds) v_d``;
  D2, a command filter on Theta_d; D3, the projection of rhohat_J.
* ``CompositeBarrier.weighted()`` - quadguard 0.2's default: D1-D3 plus D4, the weighted
  Lyapunov function ``V = k_p V_p + V_v + V_s`` with ``k_p = K_v K_e eps^2`` (the cross
  terms ``G_2`` of (24), ``g_s`` of (27) and ``G_1`` of (29)-(30) carry k_p), and D5,
  integral action in the attitude loop.
* ``CompositeBarrier(step1="composite")`` (``observer``) - D1-D5 with D6: the attacker
  velocity from a position observer in place of the RBF network.
* ``CompositeBarrier()`` (default) - D1-D6 with D7: Step 1 as one decrease condition per
  barrier instead of one on their sum, solved as a QP over ``(alpha_v, sigma)`` whose
  safety row is hard and whose tracking row yields to it; sigma, the path-speed
  reference, replaces v_d in ``z_s`` and (27) (with ``v_d,s``, ``v_d,da e_a`` read as
  the partials of sigma, exactly as above). Signal ``tracking_slack`` says when and by
  how much the tube was given up to safety. With D8, the disturbance observer of
  :mod:`quadguard.control.disturbance` (``CompositeBarrier.rows()`` is D1-D7 without it).
  With D11, D7's tracking preference alpha_e is D1's law with ``lambda^2 + mu |G_1,e|^2``
  in place of ``lambda^2``: where the attackers move the tube barrier more than the
  vehicle can (the path point lies towards an attacker, and the tube narrows as it
  closes), the preference no longer asks for a velocity that grows with that share
  (``CompositeBarrier.disturbance_observed()``, ``disturbance``, is D1-D8 without it).
* ``CompositeBarrier.with_lookahead()`` (``lookahead``) - the default plus D9: the safety
  barrier on the look-ahead distance of :mod:`quadguard.control.lookahead` (the
  predicted miss distance), which asks for the sideways escape a head-on encounter
  needs; opt-in (docs/deviations.md, D9).
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar, Literal, NamedTuple, get_args

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from quadguard.control.attitude import AttitudeLoop, AttitudeState, robust_gain
from quadguard.control.barrier import (
    BarrierGradients,
    barrier_gradients,
    barrier_terms,
    eta_a,
    eta_e,
    geometry,
    safety_distance,
)
from quadguard.control.base import (
    AbstractController,
    ControlOutput,
    attitude_stage,
    start_command_filter,
)
from quadguard.control.disturbance import DisturbanceObserver
from quadguard.control.governor import GovernorState, PathSpeedGovernor
from quadguard.control.lookahead import LookAhead
from quadguard.control.observer import AttackerObserver, AttackerPositionFilter, ObserverState, PositionFilter
from quadguard.control.qp import project_rows
from quadguard.errors import InfeasibleScenarioError
from quadguard.model.rigid_body import E_Z, PlantState
from quadguard.scenario.spec import Knowledge, Scenario, initial_path_speed

Scalar = Float[Array, ""]
Vec3 = Float[Array, "3"]


class CompositeBarrierState(eqx.Module):
    """Controller state: path parameter, position-loop estimates, attitude loop."""

    s: Scalar
    sdot: Scalar
    W_hat: Float[Array, "N n 3"]  # RBF weights What_i (n x 3), one per attacker   (30)
    delta_hat: Float[Array, " N"]  # bounds of the RBF approximation errors   (29)
    mu_m_hat: Scalar  # bound of the attitude-lag/N_1 term       (31)
    attitude: AttitudeState
    observer: ObserverState | None = None  # attacker observer (D6), None with the RBF estimate
    zeta_d: Vec3 | None = None  # disturbance observer (D8): dhat = zeta_d + L v; None without it
    v_a_pred: Float[Array, "N 3"] | None = None  # D9: the attacker velocity the prediction flies on
    governor: GovernorState | None = None  # D10: the path-speed governor (its factor g on v_d); None without it
    p_hat: Vec3 | None = None  # D15: the position filter's prior for this sample; None without it
    p_a_filter: ObserverState | None = None  # D16: the attacker-position filter; None without it


def _row_barriers(terms: Float[Array, " 1+N"]) -> Float[Array, "2"]:
    """D7's two barriers from the terms of V_p: tracking ``eta_e^2/2`` and safety
    ``sum_i eta_a,i^2/2`` (one attacker: the terms themselves)."""
    if terms.shape[0] == 2:
        return terms
    return jnp.stack([terms[0], jnp.sum(terms[1:])])


def _pairs(A: Float[Array, "N 3"], B: Float[Array, "N 3"]) -> Scalar:
    """``sum_i A_i^T B_i``: the attackers' terms of (16), e.g. ``G_1^T vhat_a``."""
    return A.ravel() @ B.ravel()


def _row_dots(A: Float[Array, "N 3"], B: Float[Array, "N 3"]) -> Float[Array, " N"]:
    """``(A_1^T B_1, ..., A_N^T B_N)``, one term per attacker."""
    return jnp.stack([a @ b for a, b in zip(A, B)])


class StabilisingFunction(NamedTuple):
    alpha_v: Vec3
    sigma: Scalar  # the path-speed reference sdot tracks: v_d(s, d_a), or D7's QP choice
    eta_e: Scalar
    eta_a: Float[Array, " N"]
    V_p: Scalar
    g_s: Scalar
    G_1: Float[Array, "N 3"]
    G_2: Vec3
    N: Scalar  # the bracket of (18): the decrease of V_p demanded
    slack: Scalar  # D7: how far the tracking row is given up to safety (m/s); 0 otherwise


#: the choices of CompositeBarrier's switches, spelled once: the fields' types and their checks
AttackerVelocity = Literal["rbf", "observer"]
Step1 = Literal["composite", "rows"]
TubeBound = Literal["growth", "cbf"]
Preference = Literal["squared", "eta", "blend"]


def _check_one_of(field: str, value, choices) -> None:
    allowed = get_args(choices)
    if value not in allowed:
        names = ", ".join(repr(a) for a in allowed[:-1]) + f" or {allowed[-1]!r}"
        raise ValueError(f"CompositeBarrier.{field} must be {names}; got {value!r}")


class CompositeBarrier(AbstractController):
    """The composite-barrier controller M_1.

    Attributes:
        regularisation: ``lambda`` of deviation D1; ``0`` with ``feedforward=False``
            is the minimum-norm inverse of (18) as printed.
        feedforward: add the path feed-forward ``a0 = (dp_d/ds) v_d`` (D1).
        barrier_weight: ``k_p`` of D4 (``1`` as printed); ``None`` chooses
            ``K_v K_e eps^2`` (:meth:`k_p`).
        attacker_velocity: ``"rbf"``, the network estimate ``What^T B_a`` of the
            paper, or ``"observer"`` (D6), the estimate of :class:`AttackerObserver`
            from the measured attacker position.
        step1: ``"composite"``, Step 1 as printed: one decrease condition on V_p, solved
            by (18) or D1; or ``"rows"`` (D7): one condition per barrier, solved as a QP.
        growth: ``(gamma_e, gamma_a)`` of D7, 1/s: the rate at which each barrier may grow
            below its ceiling.
        ceiling: ``(c_e, c_a)`` of D7: above ``|eta_i| = c_i`` the barrier must fall
            (``c_a = 1/h_min``, the reserve kept from Omega_a, 1/m).
        tracking_softness: D7's weight of the tracking row's slack, against a m/s of
            velocity; the safety row is hard.
        tube_bound: D7's bound on the tube row: ``"growth"``, gamma_e eta_e^2 (1 - |eta_e| / c_e),
            which vanishes at the target eta_e = 0 (D7 as measured); or ``"cbf"`` (D13), the
            usual CBF on (c_e^2 - eta_e^2)/2, gamma_e (c_e^2 - eta_e^2) / 2, slack at the target.
        preference: D7's tracking preference alpha_e: ``"squared"``, D1's (with D11's
            authority) regularised inverse of the decrease condition on eta_e^2/2, whose
            normal eta_e grad eta_e vanishes at the target, so that the regularisation
            takes the preference back to a0 in a band |eta_e| < lambda / |grad eta_e|
            about it; or ``"eta"`` (D14), the same inverse of the same condition divided
            by eta_e, on eta_e's own rate, whose normal grad eta_e does not vanish there;
            or ``"blend"`` (D14b), at each state the less regularised of the two:
            D14's inverse with lambda^2 / (1 + eta_e^2), so D14 at the target and D11
            towards the walls, where D14's lambda |eta_e| outgrows D11's lambda.
        tracking_cap: D12, m/s: the most the tracking row may move the velocity
            reference along its normal (a cap on its multiplier, a Huber penalty on its
            slack: :func:`~quadguard.control.qp.project_rows`); ``None``: no cap, D7's
            quadratic penalty.
        yield_path_speed: D7's QP also chooses the path-speed reference sigma (else
            sigma = v_d).
        attacker_authority: ``mu`` of D11 (``step1="rows"`` only): D7's tracking preference
            alpha_e is D1's law with ``lambda^2 + mu |G_1,e|^2`` in place of ``lambda^2``,
            where ``G_1,e`` is the gradient of the tube barrier in the attackers'
            positions; ``0`` is D7's preference as in quadguard 0.4.
        observer: the attacker observer used with ``attacker_velocity="observer"``.
        disturbance: D8, an observer of the external acceleration whose estimate the
            velocity loop cancels (:class:`~quadguard.control.disturbance.DisturbanceObserver`);
            ``None`` leaves it out (N_1 is then covered by muhat_m alone, as printed).
        position_filter: D15, the vehicle's measured position through a complementary
            filter with its measured velocity (:class:`~quadguard.control.observer.PositionFilter`),
            with its gain from the declared position noise; it exists only where the
            scenario has a ``[sensing]`` table (sampled-data control), and with no
            declared position noise it passes the measurement through bit for bit.
        attacker_filter: D16, the attackers' measured positions through an observer of
            their own (:class:`~quadguard.control.observer.AttackerPositionFilter`), on
            whose estimate the law runs where attacker noise is declared (on the
            measurement itself where none is); D6's observer keeps the measurement. Like
            D15 it exists only with a ``[sensing]`` table. ``--variant raw-attacker`` is
            the default without it.
        attitude: the attitude loop (command filter D2, projection D3, integral D5).
    """

    regularisation: float = eqx.field(static=True, default=1.0)
    feedforward: bool = eqx.field(static=True, default=True)
    barrier_weight: float | None = eqx.field(static=True, default=None)
    attacker_velocity: AttackerVelocity = eqx.field(static=True, default="observer")
    step1: Step1 = eqx.field(static=True, default="rows")
    growth: tuple[float, float] = eqx.field(static=True, default=(1.0, 1.0))
    ceiling: tuple[float, float] = eqx.field(static=True, default=(10.0, 4.0))
    tracking_softness: float = eqx.field(static=True, default=1.0)
    tracking_cap: float | None = eqx.field(static=True, default=None)
    tube_bound: TubeBound = eqx.field(static=True, default="growth")
    preference: Preference = eqx.field(static=True, default="squared")
    yield_path_speed: bool = eqx.field(static=True, default=False)
    attacker_authority: float = eqx.field(static=True, default=1.0)
    observer: AttackerObserver = AttackerObserver()
    disturbance: DisturbanceObserver | None = DisturbanceObserver()
    lookahead: LookAhead | None = None
    governor: PathSpeedGovernor | None = None
    position_filter: PositionFilter | None = PositionFilter()
    attacker_filter: AttackerPositionFilter | None = AttackerPositionFilter()
    attitude: AttitudeLoop = AttitudeLoop(integral_damping=0.5)
    #: the whole H_p pushed forward with the law's other tangents, for the diagnostic
    #: signal H_p_norm (:meth:`with_diagnostics`, as :func:`quadguard.simulate.outputs`
    #: calls the law); off, the law forms only H_p pdot and its signals leave H_p_norm out
    diagnostics: bool = eqx.field(static=True, default=False)

    def __check_init__(self):
        _check_one_of("attacker_velocity", self.attacker_velocity, AttackerVelocity)
        _check_one_of("step1", self.step1, Step1)
        _check_one_of("tube_bound", self.tube_bound, TubeBound)
        _check_one_of("preference", self.preference, Preference)
        if self.preference != "squared" and self.step1 != "rows":
            raise ValueError(
                f"CompositeBarrier.preference={self.preference!r} (D14, D14b) is D7's tracking preference: it needs step1='rows'"
            )
        if self.tracking_cap is not None and not self.tracking_cap > 0:
            raise ValueError(f"CompositeBarrier.tracking_cap must be positive or None; got {self.tracking_cap!r}")
        if self.lookahead is not None and (self.step1 != "rows" or self.attacker_velocity != "observer"):
            raise ValueError(
                "CompositeBarrier.lookahead (D9) needs step1='rows' and attacker_velocity='observer' "
                "(its filter runs on the observer's estimate); pass lookahead=None otherwise"
            )
        if self.governor is not None and self.attacker_velocity != "observer":
            raise ValueError(
                "CompositeBarrier.governor (D10) needs attacker_velocity='observer' "
                "(its prediction flies on the observer's estimate); pass governor=None otherwise"
            )

    name: ClassVar[str] = "composite_barrier"
    terminates_on_violation: ClassVar[bool] = True

    # Each earlier default is named by what sets it apart from the one after it, so that
    # a later deviation is switched off in one place: D15 and D16 (both opt-out) in
    # `disturbance_observed` and `weighted`, the two roots of the lineage below.

    @classmethod
    def printed(cls) -> CompositeBarrier:
        """The law as printed (read consistently): eqs (18), (24), (27), (29)-(31), (40)-(43), (60), (63)."""
        return dataclasses.replace(
            cls.regularised(),
            regularisation=0.0,
            feedforward=False,
            attitude=AttitudeLoop(command_filter=None, rho_projection=False),
        )

    @classmethod
    def regularised(cls) -> CompositeBarrier:
        """quadguard 0.1's default: D1-D3 on the paper's weighting (k_p = 1), no integral action."""
        return dataclasses.replace(cls.weighted(), barrier_weight=1.0, attitude=AttitudeLoop())

    @classmethod
    def weighted(cls) -> CompositeBarrier:
        """quadguard 0.2's default: D1-D5, Step 1 on the composite condition, the paper's RBF estimate."""
        return cls(attacker_velocity="rbf", step1="composite", disturbance=None, position_filter=None, attacker_filter=None)

    @classmethod
    def rows(cls) -> CompositeBarrier:
        """quadguard 0.3's default: D1-D7, without the disturbance observer D8 (nor D11, D15, D16)."""
        return dataclasses.replace(cls.disturbance_observed(), disturbance=None)

    @classmethod
    def disturbance_observed(cls) -> CompositeBarrier:
        """quadguard 0.4's default: D1-D8, D7's tracking preference without D11 (nor D15, D16)."""
        return cls(attacker_authority=0.0, position_filter=None, attacker_filter=None)

    @classmethod
    def with_lookahead(cls) -> CompositeBarrier:
        """D1-D9: the default with D9, the look-ahead safety barrier (not the default: docs/deviations.md)."""
        return cls(lookahead=LookAhead())

    @classmethod
    def variants(cls) -> dict[str, CompositeBarrier]:
        """The named variants, by name (``quadguard run --variant NAME``)."""
        return {
            "default": cls(),
            "lookahead": cls.with_lookahead(),
            "governed": cls(governor=PathSpeedGovernor()),
            "tube-cbf": cls(tube_bound="cbf"),
            "eta-rate": cls(preference="eta"),
            "eta-blend": cls(preference="blend"),
            "raw-attacker": cls(attacker_filter=None),
            "unfiltered": cls(position_filter=None, attacker_filter=None),
            "delivery-gated": cls(attitude=AttitudeLoop(integral_damping=0.5, delivery_gate=True)),
            "disturbance": cls.disturbance_observed(),
            "rows": cls.rows(),
            "weighted": cls.weighted(),
            "observer": dataclasses.replace(cls.weighted(), attacker_velocity="observer"),  # D1-D6
            "regularised": cls.regularised(),
            "printed": cls.printed(),
        }

    @property
    def variant(self) -> str:
        me = dataclasses.replace(self, diagnostics=False)
        for name, ctrl in CompositeBarrier.variants().items():
            if ctrl == me:
                return name
        return "custom"

    def with_diagnostics(self) -> CompositeBarrier:
        return dataclasses.replace(self, diagnostics=True)

    @property
    def predicts(self) -> bool:
        """D9 is on: the safety barrier is that of the look-ahead distance."""
        return self.lookahead is not None

    def k_p(self, knowledge: Knowledge) -> Scalar:
        """The weight k_p of V_p in V = k_p V_p + V_v + V_s (deviation D4).

        ``barrier_weight=None`` chooses it from the design: ``K_v K_e eps^2``."""
        if self.barrier_weight is None:
            gains = knowledge.design.position
            return gains.K_v * gains.K_e * knowledge.mission.eps**2
        return jnp.asarray(self.barrier_weight, dtype=jnp.float64)

    def attacker_velocity_estimate(
        self, knowledge: Knowledge, p: Vec3, p_a: Float[Array, "N 3"], W_hat: Float[Array, "N n 3"], v_a_obs
    ) -> Float[Array, "N 3"]:
        """``What_i^T B_a(p - p_a,i)`` for each attacker (the paper's RBF estimate), or the observer's (D6)."""
        if self.attacker_velocity == "observer":
            return v_a_obs
        rbf = knowledge.design.rbf
        return jnp.stack([W_hat[i].T @ rbf.basis(p - p_a[i]) for i in range(p_a.shape[0])])

    # --- Step 1 -------------------------------------------------------------------

    def stabilising_function(
        self,
        knowledge: Knowledge,
        s: Scalar,
        p: Vec3,
        p_a: Float[Array, "N 3"],
        W_hat: Float[Array, "N n 3"],
        delta_hat: Float[Array, " N"],
        v_a_obs: Float[Array, "N 3"] | None = None,
        v_a_pred: Float[Array, "N 3"] | None = None,
        g_gov: Scalar | None = None,
    ) -> StabilisingFunction:
        """alpha_v(s, p, p_a, What, deltahat): eq (18), or its regularised form D1.

        The attacker-velocity estimate is the network's ``What^T B_a(p - p_a)`` (the
        paper), or the observer's ``v_a_obs`` (D6). Under D9 the safety barrier is that
        of the look-ahead distance, a function of the filtered estimate ``v_a_pred``
        too; each row then carries its exact rate along the filter,
        ``(d row / d v_a_pred) v_a_pred'``, on its known side."""
        mission, design = knowledge.mission, knowledge.design
        gains, eps_r = design.position, design.eps_r
        geo = geometry(mission, s, p, p_a)
        va_hat = self.attacker_velocity_estimate(knowledge, p, p_a, W_hat, v_a_obs)
        predicting = self.predicts
        known = jnp.zeros(2)  # D9: each row's rate along the prediction filter, known exactly
        eta_grads = None  # D14: the tracking row's gradients of eta_e itself
        e_e = eta_e(geo.d_e, geo.Omega_H, mission.eps)
        if self.step1 == "rows":  # the two rows' barriers (tracking; safety), their gradients and sums
            eta_pref = self.preference != "squared"

            def rows_fn(s_, p_, pa_, vp_):
                b = _row_barriers(barrier_terms(mission, s_, p_, pa_, vp_, self.lookahead))
                if not eta_pref:
                    return b, b
                # D14: the tracking row differentiated as eta_e itself, eta_e^2/2's gradient
                # being eta_e times it (below)
                geo_ = geometry(mission, s_, p_, pa_)
                return jnp.stack([eta_e(geo_.d_e, geo_.Omega_H, mission.eps), b[1]]), b

            per_barrier, terms = jax.jacrev(rows_fn, argnums=(0, 1, 2, 3) if predicting else (0, 1, 2), has_aux=True)(
                s, p, p_a, v_a_pred if predicting else None
            )
            if eta_pref:  # (d eta_e; d sum eta_a^2/2): keep eta_e's gradients, then scale to eta_e^2/2's
                eta_grads = tuple(J[0] for J in per_barrier[:3])
                per_barrier = [J.at[0].multiply(e_e) for J in per_barrier]
            if predicting:
                *per_barrier, J_vp = per_barrier
                vp_dot = self.lookahead(v_a_pred, va_hat)
                known = J_vp.reshape(2, -1) @ vp_dot.ravel()
            J_s, J_p, J_pa = per_barrier
            bg = BarrierGradients(V_p=jnp.sum(terms), g_s=jnp.sum(J_s), G_2=J_p.sum(0), G_1=-J_pa.sum(0))
        else:
            bg = barrier_gradients(mission, s, p, p_a)
        if predicting:
            e_a = eta_a(safety_distance(mission, s, p, p_a, v_a_pred, self.lookahead, geo), geo.Omega_a)
        else:
            e_a = eta_a(geo.d_a, geo.Omega_a)
        v_d = mission.speed(s, geo.d_a)
        if g_gov is not None:  # D10: the governed path speed g v_d
            v_d = g_gov * v_d
        N = (
            -gains.K_e * e_e**2
            - gains.K_a * jnp.sum(e_a**2)
            - bg.g_s * v_d
            + _pairs(bg.G_1, va_hat)
            - jnp.sum(delta_hat * robust_gain(_row_dots(bg.G_1, bg.G_1), eps_r))
        )
        if self.feedforward:
            a0 = jax.jacfwd(mission.path, argnums=0)(s, geo.d_a) * v_d
        else:
            a0 = jnp.zeros(3)
        if self.step1 == "composite":
            alpha_v = self._d1(a0, bg.G_2, N)
            sigma, slack = v_d, jnp.zeros(())
        else:
            alpha_v, sigma, slack = self._rows(
                knowledge, s, geo.d_a, per_barrier, v_d, va_hat, delta_hat, e_e, e_a, a0, known, eta_grads
            )
        return StabilisingFunction(
            alpha_v=alpha_v,
            sigma=sigma,
            eta_e=e_e,
            eta_a=e_a,
            V_p=bg.V_p,
            g_s=bg.g_s,
            G_1=bg.G_1,
            G_2=bg.G_2,
            N=N,
            slack=slack,
        )

    def _d1(
        self, a0: Vec3, G: Vec3, n: Scalar, authority: Scalar | float = 0.0, lambda_scale: Scalar | float = 1.0
    ) -> Vec3:
        """D1's regularised inverse of ``G^T alpha = n``: ``a0 + G (n - G^T a0) / (|G|^2 + lambda^2)``
        (with ``a0 = 0`` and ``lambda = 0``, the minimum-norm inverse of (18)); the minimiser of
        ``(G^T alpha - n)^2 + (lambda^2 + authority) |alpha - a0|^2``. D11 passes the
        attackers' authority over the barrier, ``mu |G_1|^2``, in ``authority``; D14b passes
        the state's factor on lambda^2 in ``lambda_scale``."""
        return a0 + G * (n - G @ a0) / (G @ G + lambda_scale * self.regularisation**2 + authority)

    def _rows(self, knowledge, s, d_a, per_barrier, v_d, va_hat, delta_hat, e_e, e_a, a0, known, eta_grads=None):
        """Step 1 as one decrease condition per barrier, i in (e, a) (D7)::

            min  |alpha - alpha_e|^2 + w^2 (sigma - v_d)^2 + delta^2
            s.t. G_2,e^T alpha + g_s,e sigma <= b_e + delta |(G_2,e, g_s,e / w)|   (tube, soft)
                 G_2,a^T alpha + g_s,a sigma <= b_a                              (safety, hard)
            b_i = gamma_i eta_i^2 (1 - |eta_i| / c_i) + G_1,i^T vhat_a - deltahat r(|G_1,i|)
                  (- (d row_i / d vhat_p) vhat_p' under D9: ``known``)

        with (g_s,i, G_2,i, -G_1,i) the gradients of eta_i^2/2, alpha_e the D1 law on the
        tracking barrier alone and w = |dp_d/ds|, so that sigma is weighed in m/s.

        D12 (``tracking_cap``): the tube row's slack is priced by a Huber penalty, so its
        multiplier, the distance it moves the reference along its normal, is at most the
        cap. Where the two rows' normals are nearly opposite (the path point beyond the
        attacker) and the tube row's bound falls, the quadratic penalty's pull grows with
        the bound and moves the reference along the narrow gap between the rows, at a
        speed of the bound over the gap's width; the cap bounds that pull, and beyond it
        the reference no longer depends on the tube row's bound (docs/deviations.md, D12).

        With N attackers the safety row is that of their sum, eta_a^2/2 := sum_j
        eta_a,j^2/2 (|eta_a| the norm of (eta_a,1, ..., eta_a,N)), with G_1,a^T vhat_a and
        deltahat r(|G_1,a|) summed over the attackers. Bounding the sum bounds every
        term: the row keeps |eta_a| below max(|eta_a(0)|, c_a), so every attacker stays
        at least 1/c_a outside its Omega_a,i. One row for all of them, rather than one
        each, because the attackers' rows can exclude each other (two attackers closing
        from opposite sides ask for decrease in opposite directions) while their sum is
        one condition, met by any velocity with enough component along its gradient; and
        the QP stays two rows, so its cost does not grow with N.
        Returns (alpha_v, sigma, delta)."""
        mission, design = knowledge.mission, knowledge.design
        gains, eps_r = design.position, design.eps_r
        J_s, J_p, J_pa = per_barrier  # rows: tracking, then safety (every attacker's barrier summed)
        G_1 = -J_pa.reshape(2, -1)  # row j: -d(row j's barrier)/dp_a, every attacker's block side by side
        K = jnp.stack([jnp.asarray(gains.K_e), jnp.asarray(gains.K_a)])
        # the safety row's eta: |eta_a| for one attacker, |(eta_a,1, ..., eta_a,N)| for several
        eta_safe = jnp.abs(e_a[0]) if e_a.shape[0] == 1 else jnp.sqrt(e_a @ e_a)
        eta = jnp.stack([e_e, eta_safe])
        gamma = jnp.asarray(self.growth, dtype=jnp.float64)
        c = jnp.asarray(self.ceiling, dtype=jnp.float64)
        # sum_i deltahat_i r(|G_1,ji|): each attacker's robust term in each row
        G_1_blocks = G_1.reshape(2, -1, 3)
        robust = jnp.stack([delta_hat @ robust_gain(jnp.sum(G_1_blocks[j] ** 2, axis=1), eps_r) for j in range(2)])
        comp = G_1 @ va_hat.ravel() - robust - known
        # D11: the preference regularised by the attackers' authority over the tube barrier
        # (|G_1,e|^2 against the vehicle's |G_2,e|^2), so that it never asks for more than
        # |vhat_a| / (2 sqrt(mu)) to compensate the attackers' share of the tube's rate
        if eta_grads is None:
            authority = self.attacker_authority * (G_1[0] @ G_1[0])
            alpha_e = self._d1(a0, J_p[0], -K[0] * eta[0] ** 2 - J_s[0] * v_d + comp[0], authority)
        else:
            # D14: the same condition divided by eta_e, eta_e' = -K_e eta_e + (its share
            # divided by eta_e), on the normal grad eta_e, which does not vanish at the
            # target; the robust term r(|G_1,e|) / eta_e written without the division
            g_s, g_p, g_pa = eta_grads
            g_1 = -g_pa.reshape(-1, 3)  # (N, 3): minus eta_e's gradient in each attacker's position
            g1_sq = jnp.sum(g_1**2, axis=1)
            robust_e = delta_hat @ (e_e * g1_sq / jnp.sqrt(e_e**2 * g1_sq + eps_r**2))
            n = -K[0] * e_e - g_s * v_d + g_1.ravel() @ va_hat.ravel() - robust_e
            # D14b: lambda^2 / (1 + eta_e^2), D14's lambda at the target and D11's lambda / |eta_e| far from it
            lambda_scale = 1.0 / (1.0 + e_e**2) if self.preference == "blend" else 1.0
            alpha_e = self._d1(a0, g_p, n, self.attacker_authority * jnp.sum(g1_sq), lambda_scale)
        allowed = gamma * eta**2 * (1.0 - jnp.abs(eta) / c) + comp
        if self.tube_bound == "cbf":  # the tube row as a CBF on h = (c_e^2 - eta_e^2)/2: slack at the target
            allowed = allowed.at[0].set(0.5 * gamma[0] * (c[0] ** 2 - eta[0] ** 2) + comp[0])
        if self.yield_path_speed:
            # the decision is (alpha_v, w sigma), w = |dp_d/ds|: the path speed in m/s
            w = jnp.sqrt(jnp.sum(jax.jacfwd(mission.path, argnums=0)(s, d_a) ** 2) + eps_r**2)
            rows = jnp.concatenate([J_p, (J_s / w)[:, None]], axis=1)
            x0 = jnp.concatenate([alpha_e, (w * v_d)[None]])
        else:
            rows, x0, allowed = J_p, alpha_e, allowed - J_s * v_d
        scale = jnp.sqrt(jnp.sum(rows**2, axis=1) + eps_r**2)
        cap = None if self.tracking_cap is None else np.array([self.tracking_cap, np.inf])  # known at trace time (project_rows)
        sol = project_rows(
            x0, rows / scale[:, None], allowed / scale, soft_weight=np.array([self.tracking_softness, np.inf]), soft_cap=cap
        )
        sigma = sol.x[3] / w if self.yield_path_speed else v_d
        return sol.x[:3], sigma, sol.slack[0]

    # --- interface ----------------------------------------------------------------

    def initial_barrier_margins(self, scenario: Scenario) -> Float[Array, " N"] | None:
        """D9's look-ahead barrier at t = 0, ``d_p(0) - Omega_a`` for each attacker, with
        the prediction's velocity at its start (zero); ``None`` without D9."""
        if not self.predicts:
            return None
        ic, mission = scenario.initial, scenario.mission
        p_a = jnp.reshape(scenario.p_a0, (-1, 3))
        geo = geometry(mission, ic.s0, ic.p0, p_a)
        return safety_distance(mission, ic.s0, ic.p0, p_a, self.lookahead.init(p_a.shape[0]), self.lookahead, geo) - geo.Omega_a

    def check_initial(self, scenario: Scenario) -> None:
        """D9's look-ahead barrier must start admissible (:meth:`initial_barrier_margins`)."""
        margins = self.initial_barrier_margins(scenario)
        if margins is None:
            return
        for i, h in enumerate(jnp.asarray(margins).tolist()):
            if not h > 0:
                raise InfeasibleScenarioError(
                    f"scenario '{scenario.name}': the look-ahead safety barrier (D9) starts violated for attacker {i + 1}: "
                    f"d_p - Omega_a = {h:.4g} m at t = 0 (the vehicle's path runs into it); start further away, "
                    "or run without the look-ahead (--variant default)"
                )

    def init(self, scenario: Scenario) -> CompositeBarrierState:
        ic = scenario.initial
        n, n_att = scenario.design.rbf.n, scenario.n_attackers
        W0 = jnp.zeros((n, 3)) if ic.W_hat0 is None else jnp.asarray(ic.W_hat0, dtype=jnp.float64)
        state = CompositeBarrierState(
            s=ic.s0,
            sdot=initial_path_speed(scenario),
            W_hat=jnp.broadcast_to(W0, (n_att, n, 3)),  # every attacker's network starts at W_hat0
            delta_hat=jnp.broadcast_to(ic.delta_hat0, (n_att,)),
            mu_m_hat=ic.mu_m_hat0,
            attitude=self.attitude.init(ic.Theta0, ic.rho_J_hat0, ic.mu_J_hat0),
            observer=self.observer.init(scenario.p_a0) if self.attacker_velocity == "observer" else None,
            zeta_d=None if self.disturbance is None else self.disturbance.init(ic.v0),
            v_a_pred=self.lookahead.init(n_att) if self.predicts else None,
            governor=None if self.governor is None else self.governor.init(n_att),
            p_hat=None if self.position_filter is None or scenario.sensing is None else ic.p0,
            p_a_filter=(
                None if self.attacker_filter is None or scenario.sensing is None else self.attacker_filter.init(scenario.p_a0)
            ),
        )
        return start_command_filter(self, scenario, state)

    def __call__(
        self,
        t: Scalar,
        plant: PlantState,
        p_a: Float[Array, "N 3"],
        state: CompositeBarrierState,
        knowledge: Knowledge,
    ) -> ControlOutput:
        mission, design = knowledge.mission, knowledge.design
        gains, eps_r, m, g = design.position, design.eps_r, knowledge.m, knowledge.g
        if state.p_hat is not None:  # D15: the law runs on the filtered position
            kappa = self.position_filter.gain(knowledge.position_noise, mission.eps, self.ceiling[0])
            p_est = self.position_filter.update(plant.p, state.p_hat, kappa)
            T_s = knowledge.sample_period
            p_hat_dot = (p_est + T_s * plant.v - state.p_hat) / T_s  # the next prior, phat + T_s v
            plant = eqx.tree_at(lambda pl: pl.p, plant, p_est)
        else:
            p_hat_dot = None
        p_a_measured = p_a
        if state.p_a_filter is not None:  # D16: the law runs on the filtered attacker position
            r_a = knowledge.attacker_noise_density
            p_a_filter_dot = self.attacker_filter(p_a, state.p_a_filter, self.attacker_filter.bandwidth_for(r_a))
            p_a = jnp.where(r_a > 0, state.p_a_filter.p_a_hat, p_a)  # the measurement itself without noise
        else:
            p_a_filter_dot = None
        p, v = plant.p, plant.v
        s, sdot, W_hat, delta_hat = state.s, state.sdot, state.W_hat, state.delta_hat
        k_p = self.k_p(knowledge)

        observing = self.attacker_velocity == "observer"
        v_obs = state.observer.v_a_hat if observing else None

        v_pred = state.v_a_pred

        governed = self.governor is not None
        g_gov = None if state.governor is None else state.governor.g

        # D10's factor joins the arguments only when it is on, so that without it the
        # traced graph is the one before D10 (bit for bit: test_multi_attacker.py)
        gov_args = (g_gov,) if governed else ()

        def ref_fn(s_, p_, pa_, W_, dh_, vo_, vp_, *g_):
            sf = self.stabilising_function(knowledge, s_, p_, pa_, W_, dh_, vo_, vp_, *g_)
            return (sf.alpha_v, sf.sigma), sf

        # Appendix B: h_s and H_a by forward-mode derivatives of alpha_v, and the same of the
        # path-speed reference sigma (v_d(s, d_a) as printed: sigma_p = v_d,da e_a). Of
        # d alpha_v/dp the law needs only H_p pdot (and of d sigma/dp only sigma_p pdot):
        # one directional derivative along pdot = v, pushed forward with the others, two
        # tangents fewer than the whole Jacobian (a quarter of its cost; H_p itself is
        # taken only for its diagnostic signal, with the other tangents where the outputs
        # are written: with_diagnostics; the integration never traces it)
        rest = (W_hat, delta_hat, v_obs, v_pred, *gov_args)

        def push(ds, dp, dpa):
            return jax.jvp(lambda s_, p_, pa_: ref_fn(s_, p_, pa_, *rest), (s, p, p_a), (ds, dp, dpa), has_aux=True)

        n_att = p_a.shape[0]
        # tangents: s, each coordinate of each attacker's position, (0, v, 0), and with
        # diagnostics each coordinate of p (the whole H_p, for H_p_norm)
        k = 3 * n_att
        n_p = 3 if self.diagnostics else 0
        basis_s = jnp.zeros(k + 2 + n_p).at[0].set(1.0)
        basis_p = jnp.concatenate([jnp.zeros((k + 1, 3)), v[None], jnp.eye(3)[:n_p]])
        basis_pa = jnp.concatenate([jnp.zeros((1, k)), jnp.eye(k), jnp.zeros((1 + n_p, k))]).reshape(-1, n_att, 3)
        (alpha_v, sigma), (d_alpha, d_sigma), sf = jax.vmap(push, out_axes=(None, 0, None))(basis_s, basis_p, basis_pa)
        h_s, sig_s = d_alpha[0], d_sigma[0]
        H_a = -d_alpha[1 : k + 1].T.reshape(3, n_att, 3)  # (3, N, 3): H_a[:, i] = -d alpha_v/d p_a,i
        sig_pa = d_sigma[1 : k + 1].reshape(n_att, 3)
        Hp_v, sigp_v = d_alpha[k + 1], d_sigma[k + 1]  # H_p v, sigma_p v
        # H_p itself: only where the diagnostics are read (with_diagnostics)
        diagnostic = {"H_p_norm": jnp.linalg.norm(d_alpha[k + 2 :].T)} if self.diagnostics else {}

        E_a = p - p_a
        va_hat = self.attacker_velocity_estimate(knowledge, p, p_a, W_hat, v_obs)

        z_v = v - alpha_v
        z_s = sdot - sigma
        Ha_T_zv = jnp.stack([H_a[:, i].T @ z_v for i in range(n_att)])  # (N, 3)
        zs_sig_pa = z_s * sig_pa  # the coefficient of each attacker-velocity error in V_s'
        v_d = mission.speed(s, jnp.linalg.norm(E_a, axis=-1))

        # Adaptive laws (29)-(31), one (deltahat_i, What_i) per attacker
        delta_dot = (
            gains.n_delta_a
            * (
                k_p * robust_gain(_row_dots(sf.G_1, sf.G_1), eps_r)
                + robust_gain(_row_dots(Ha_T_zv, Ha_T_zv), eps_r)
                + robust_gain(_row_dots(zs_sig_pa, zs_sig_pa), eps_r)
            )
            - gains.sigma_delta_a * delta_hat
        )
        c = k_p * sf.G_1 - Ha_T_zv + zs_sig_pa
        if observing:  # the network is not used: its weights stay where they are
            W_dot = jnp.zeros_like(W_hat)
            obs_dot = self.observer(p_a_measured, state.observer, self.observer.bandwidth_for(knowledge.attacker_noise_density))
        else:
            W_dot = jnp.stack(
                [-gains.n_wa * jnp.outer(design.rbf.basis(E_a[i]), c[i]) - gains.sigma_wa * W_hat[i] for i in range(n_att)]
            )
            obs_dot = None
        mu_m_dot = gains.n_mu_m * robust_gain(z_v @ z_v, eps_r) - gains.sigma_mu_m * state.mu_m_hat

        # (d alpha_v/d What) What' + (d alpha_v/d deltahat) deltahat' (+ the observer's
        # (d alpha_v/d vhat_a) vhat_a' under D6), exactly; the same for sigma.
        vp_dot = self.lookahead(v_pred, va_hat) if self.predicts else None
        if governed:  # D10: g' from the room predicted where s would stop
            gov_dot, room, pursuit = self.governor(state.governor, mission, s, sdot, p_a, v_obs, v_d, p)  # v_d: the mission's
            g_dot = gov_dot.g
        else:
            gov_dot, room, pursuit, g_dot = None, None, None, None
        _, (dalpha_estimates, dsigma_estimates) = jax.jvp(
            lambda W_, dh_, vo_, vp_, *g_: ref_fn(s, p, p_a, W_, dh_, vo_, vp_, *g_)[0],
            (W_hat, delta_hat, v_obs, v_pred, *gov_args),
            (W_dot, delta_dot, obs_dot.v_a_hat if observing else None, vp_dot, *((g_dot,) if governed else ())),
        )

        # Control law (24)
        H_a_flat = H_a.reshape(3, -1)  # [H_a,1 ... H_a,N]
        robust_a = sum(
            delta_hat[i] * (H_a[:, i] @ Ha_T_zv[i]) / jnp.sqrt(Ha_T_zv[i] @ Ha_T_zv[i] + eps_r**2) for i in range(n_att)
        )
        u_bar = (
            gains.K_v * z_v
            + k_p * sf.G_2
            + g * E_Z
            - h_s * sigma
            - Hp_v
            - dalpha_estimates
            + H_a_flat @ va_hat.ravel()
            + robust_a
            + state.mu_m_hat * z_v / jnp.sqrt(z_v @ z_v + eps_r**2)
        )
        if self.disturbance is not None:  # D8: the observed external acceleration, cancelled
            d_hat = self.disturbance.estimate(state.zeta_d, v)
            u_bar = u_bar + d_hat
        u = m * u_bar

        # Timing law (27), on sigma (= v_d as printed)
        sddot = (
            -gains.K_s * z_s
            + sig_s * sdot
            + sigp_v
            - k_p * sf.g_s
            + z_v @ h_s
            + _pairs(sig_pa, va_hat)
            + dsigma_estimates
            - jnp.sum(delta_hat * z_s * _row_dots(sig_pa, sig_pa) / jnp.sqrt(_row_dots(zs_sig_pa, zs_sig_pa) + eps_r**2))
        )

        # Steps 3-4: attitude extraction and attitude loop
        att = attitude_stage(self.attitude, t, u, plant, state.attitude, knowledge)
        zeta_d_dot = None if self.disturbance is None else self.disturbance(state.zeta_d, v, plant.Theta, att.F, m, g)

        state_dot = CompositeBarrierState(
            s=sdot,
            sdot=sddot,
            W_hat=W_dot,
            delta_hat=delta_dot,
            mu_m_hat=mu_m_dot,
            attitude=att.state_dot,
            observer=obs_dot,
            zeta_d=zeta_d_dot,
            v_a_pred=vp_dot,
            governor=gov_dot,
            p_hat=p_hat_dot,
            p_a_filter=p_a_filter_dot,
        )
        signals = {
            "eta_e": sf.eta_e,
            "eta_a": sf.eta_a,
            "V_p": sf.V_p,
            "g_s": sf.g_s,
            "G_1_norm": jnp.linalg.norm(sf.G_1, axis=-1),
            "G_2_norm": jnp.linalg.norm(sf.G_2),
            **diagnostic,
            "alpha_v_norm": jnp.linalg.norm(alpha_v),
            "z_v_norm": jnp.linalg.norm(z_v),
            "z_s": z_s,
            "sigma": sigma,
            "tracking_slack": sf.slack,
            "delta_hat": delta_hat,
            "mu_m_hat": state.mu_m_hat,
            "va_hat": va_hat,
            **({} if self.disturbance is None else {"d_hat": d_hat}),
            **({} if not governed else {"governor_g": g_gov, "governor_room": room, "governor_pursuit": pursuit}),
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
