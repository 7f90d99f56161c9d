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
``h_s, H_p, -H_a`` are ``jax.jacfwd`` of ``alpha_v``; the estimate terms
``(d alpha_v/d What) What' + (d alpha_v/d deltahat) deltahat'`` are one ``jax.jvp``
of ``alpha_v`` along ``(What', deltahat')`` - the exact contraction, without
materialising the 3 x n x 3 Jacobian.

Variants (docs/deviations.md argues each):

* ``CompositeBarrier.printed()`` - the consistent reading of the printed law.
* ``CompositeBarrier.regularised()`` - quadguard 0.1's default: D1, a regularised
  stabilising function with path feed-forward,
  ``alpha_v = a0 + G_2 (N - G_2^T a0) / (G_2^T G_2 + lambda^2)``, ``a0 = (dp_d/ds) v_d``;
  D2, a command filter on Theta_d; D3, the projection of rhohat_J.
* ``CompositeBarrier()`` (default) - D1-D3 plus D4, the weighted Lyapunov function
  ``V = k_p V_p + V_v + V_s`` with ``k_p = K_v K_e eps^2`` (the cross terms ``G_2`` of
  (24), ``g_s`` of (27) and ``G_1`` of (29)-(30) carry k_p), and D5, integral action
  in the attitude loop.
* ``CompositeBarrier(attacker_velocity="observer")`` - the default with D6: the attacker
  velocity from a position observer in place of the RBF network (a study variant).
"""

from __future__ import annotations

from typing import ClassVar, Literal, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from quadguard.control.attitude import AttitudeLoop, AttitudeState, robust_gain
from quadguard.control.barrier import barrier_gradients, eta_a, eta_e, geometry
from quadguard.control.base import (
    AbstractController,
    ControlOutput,
    attitude_stage,
    start_command_filter,
)
from quadguard.control.observer import AttackerObserver, ObserverState
from quadguard.model.rigid_body import E_Z, PlantState
from quadguard.scenario.spec import Knowledge, Scenario, initial_path_speed

Scalar = Float[Array, ""]
Vec3 = Float[Array, "3"]


class CompositeBarrierState(eqx.Module):
    """Controller state: path parameter, position-loop estimates, attitude loop."""

    s: Scalar
    sdot: Scalar
    W_hat: Float[Array, "n 3"]  # RBF weights What (n x 3)            (30)
    delta_hat: Scalar  # bound of the RBF approximation error     (29)
    mu_m_hat: Scalar  # bound of the attitude-lag/N_1 term       (31)
    attitude: AttitudeState
    observer: ObserverState | None = None  # attacker observer (D6), None with the RBF estimate


class StabilisingFunction(NamedTuple):
    alpha_v: Vec3
    eta_e: Scalar
    eta_a: Scalar
    V_p: Scalar
    g_s: Scalar
    G_1: Vec3
    G_2: Vec3
    N: Scalar  # the bracket of (18): the decrease of V_p demanded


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
        observer: the attacker observer used with ``attacker_velocity="observer"``.
        attitude: the attitude loop (command filter D2, projection D3, integral D5).
    """

    regularisation: float = eqx.field(static=True, default=1.0)
    feedforward: bool = eqx.field(static=True, default=True)
    barrier_weight: float | None = eqx.field(static=True, default=None)
    attacker_velocity: Literal["rbf", "observer"] = eqx.field(static=True, default="rbf")
    observer: AttackerObserver = AttackerObserver()
    attitude: AttitudeLoop = AttitudeLoop(integral_damping=0.5)

    def __check_init__(self):
        if self.attacker_velocity not in ("rbf", "observer"):
            raise ValueError(
                f"CompositeBarrier.attacker_velocity must be 'rbf' or 'observer'; got {self.attacker_velocity!r}"
            )

    name: ClassVar[str] = "composite_barrier"
    terminates_on_violation: ClassVar[bool] = True

    @classmethod
    def printed(cls) -> CompositeBarrier:
        """The law as printed (read consistently): eqs (18), (24), (27), (29)-(31), (40)-(43), (60), (63)."""
        return cls(
            regularisation=0.0,
            feedforward=False,
            barrier_weight=1.0,
            attitude=AttitudeLoop(command_filter=None, rho_projection=False),
        )

    @classmethod
    def regularised(cls) -> CompositeBarrier:
        """quadguard 0.1's default: D1-D3 on the paper's weighting (k_p = 1), no integral action."""
        return cls(barrier_weight=1.0, attitude=AttitudeLoop())

    @classmethod
    def variants(cls) -> dict[str, CompositeBarrier]:
        """The named variants, by name (``quadguard run --variant NAME``)."""
        return {
            "default": cls(),
            "observer": cls(attacker_velocity="observer"),
            "regularised": cls.regularised(),
            "printed": cls.printed(),
        }

    @property
    def variant(self) -> str:
        for name, ctrl in CompositeBarrier.variants().items():
            if ctrl == self:
                return name
        return "custom"

    def k_p(self, knowledge: Knowledge) -> Scalar:
        """The weight k_p of V_p in V = k_p V_p + V_v + V_s (deviation D4).

        ``barrier_weight=None`` chooses it from the design: ``K_v K_e eps^2``."""
        if self.barrier_weight is None:
            gains = knowledge.design.position
            return gains.K_v * gains.K_e * knowledge.mission.eps**2
        return jnp.asarray(self.barrier_weight, dtype=jnp.float64)

    def attacker_velocity_estimate(
        self, knowledge: Knowledge, p: Vec3, p_a: Vec3, W_hat: Float[Array, "n 3"], v_a_obs: Vec3 | None
    ) -> Vec3:
        """``What^T B_a(p - p_a)`` (the paper's RBF estimate), or the observer's (D6)."""
        if self.attacker_velocity == "observer":
            return v_a_obs
        return W_hat.T @ knowledge.design.rbf.basis(p - p_a)

    # --- Step 1 -------------------------------------------------------------------

    def stabilising_function(
        self,
        knowledge: Knowledge,
        s: Scalar,
        p: Vec3,
        p_a: Vec3,
        W_hat: Float[Array, "n 3"],
        delta_hat: Scalar,
        v_a_obs: Vec3 | None = None,
    ) -> StabilisingFunction:
        """alpha_v(s, p, p_a, What, deltahat): eq (18), or its regularised form D1.

        The attacker-velocity estimate is the network's ``What^T B_a(p - p_a)`` (the
        paper), or the observer's ``v_a_obs`` (D6)."""
        mission, design = knowledge.mission, knowledge.design
        gains, eps_r = design.position, design.eps_r
        geo = geometry(mission, s, p, p_a)
        bg = barrier_gradients(mission, s, p, p_a)
        e_e = eta_e(geo.d_e, geo.Omega_H, mission.eps)
        e_a = eta_a(geo.d_a, geo.Omega_a)
        v_d = mission.v_d(s, geo.d_a)
        va_hat = self.attacker_velocity_estimate(knowledge, p, p_a, W_hat, v_a_obs)
        N = (
            -gains.K_e * e_e**2
            - gains.K_a * e_a**2
            - bg.g_s * v_d
            + bg.G_1 @ va_hat
            - delta_hat * robust_gain(bg.G_1 @ bg.G_1, eps_r)
        )
        G2_sq = bg.G_2 @ bg.G_2
        if self.feedforward:
            a0 = jax.jacfwd(mission.p_d, argnums=0)(s, geo.d_a) * v_d
        else:
            a0 = jnp.zeros(3)
        alpha_v = a0 + bg.G_2 * (N - bg.G_2 @ a0) / (G2_sq + self.regularisation**2)
        return StabilisingFunction(
            alpha_v=alpha_v, eta_e=e_e, eta_a=e_a, V_p=bg.V_p, g_s=bg.g_s, G_1=bg.G_1, G_2=bg.G_2, N=N
        )

    # --- interface ----------------------------------------------------------------

    def init(self, scenario: Scenario) -> CompositeBarrierState:
        ic = scenario.initial
        n = scenario.design.rbf.n
        W0 = jnp.zeros((n, 3)) if ic.W_hat0 is None else jnp.asarray(ic.W_hat0, dtype=jnp.float64)
        state = CompositeBarrierState(
            s=ic.s0,
            sdot=initial_path_speed(scenario),
            W_hat=W0,
            delta_hat=ic.delta_hat0,
            mu_m_hat=ic.mu_m_hat0,
            attitude=self.attitude.init(ic.Theta0, ic.rho_J_hat0, ic.mu_J_hat0),
            observer=self.observer.init(scenario.attacker.p_a0) if self.attacker_velocity == "observer" else None,
        )
        return start_command_filter(self, scenario, state)

    def __call__(
        self,
        t: Scalar,
        plant: PlantState,
        p_a: Vec3,
        state: CompositeBarrierState,
        knowledge: Knowledge,
    ) -> ControlOutput:
        mission, design = knowledge.mission, knowledge.design
        gains, eps_r, m, g = design.position, design.eps_r, knowledge.m, knowledge.g
        p, v = plant.p, plant.v
        s, sdot, W_hat, delta_hat = state.s, state.sdot, state.W_hat, state.delta_hat
        k_p = self.k_p(knowledge)

        observing = self.attacker_velocity == "observer"
        v_obs = state.observer.v_a_hat if observing else None

        def alpha_fn(s_, p_, pa_, W_, dh_, vo_):
            sf = self.stabilising_function(knowledge, s_, p_, pa_, W_, dh_, vo_)
            return sf.alpha_v, sf

        # Appendix B: h_s, H_p, H_a by forward-mode Jacobians of alpha_v.
        (h_s, H_p, dalpha_dpa), sf = jax.jacfwd(alpha_fn, argnums=(0, 1, 2), has_aux=True)(
            s, p, p_a, W_hat, delta_hat, v_obs
        )
        H_a = -dalpha_dpa
        alpha_v = sf.alpha_v

        E_a = p - p_a
        d_a = jnp.linalg.norm(E_a)
        e_a = E_a / d_a
        v_d, (dvd_ds, dvd_dda) = jax.value_and_grad(mission.v_d, argnums=(0, 1))(s, d_a)
        B_a = design.rbf.basis(E_a)
        va_hat = self.attacker_velocity_estimate(knowledge, p, p_a, W_hat, v_obs)

        z_v = v - alpha_v
        z_s = sdot - v_d
        Ha_T_zv = H_a.T @ z_v

        # Adaptive laws (29)-(31)
        delta_dot = (
            gains.n_delta_a
            * (
                k_p * robust_gain(sf.G_1 @ sf.G_1, eps_r)
                + robust_gain(Ha_T_zv @ Ha_T_zv, eps_r)
                + robust_gain((z_s * dvd_dda) ** 2, eps_r)
            )
            - gains.sigma_delta_a * delta_hat
        )
        c = k_p * sf.G_1 - Ha_T_zv - z_s * dvd_dda * e_a
        if observing:  # the network is not used: its weights stay where they are
            W_dot = jnp.zeros_like(W_hat)
            obs_dot = self.observer(p_a, state.observer)
        else:
            W_dot = -gains.n_wa * jnp.outer(B_a, c) - gains.sigma_wa * W_hat
            obs_dot = None
        mu_m_dot = gains.n_mu_m * robust_gain(z_v @ z_v, eps_r) - gains.sigma_mu_m * state.mu_m_hat

        # (d alpha_v/d What) What' + (d alpha_v/d deltahat) deltahat' (+ the observer's
        # (d alpha_v/d vhat_a) vhat_a' under D6), exactly.
        _, dalpha_estimates = jax.jvp(
            lambda W_, dh_, vo_: alpha_fn(s, p, p_a, W_, dh_, vo_)[0],
            (W_hat, delta_hat, v_obs),
            (W_dot, delta_dot, obs_dot.v_a_hat if observing else None),
        )

        # Control law (24)
        u_bar = (
            gains.K_v * z_v
            + k_p * sf.G_2
            + g * E_Z
            - h_s * v_d
            - H_p @ v
            - dalpha_estimates
            + H_a @ va_hat
            + delta_hat * (H_a @ Ha_T_zv) / jnp.sqrt(Ha_T_zv @ Ha_T_zv + eps_r**2)
            + state.mu_m_hat * z_v / jnp.sqrt(z_v @ z_v + eps_r**2)
        )
        u = m * u_bar

        # Timing law (27)
        sddot = (
            -gains.K_s * z_s
            + dvd_ds * sdot
            + dvd_dda * (e_a @ v)
            - k_p * sf.g_s
            + z_v @ h_s
            - dvd_dda * (e_a @ va_hat)
            - delta_hat * z_s * dvd_dda**2 / jnp.sqrt((z_s * dvd_dda) ** 2 + eps_r**2)
        )

        # Steps 3-4: attitude extraction and attitude loop
        att = attitude_stage(self.attitude, t, u, plant, state.attitude, knowledge)

        state_dot = CompositeBarrierState(
            s=sdot,
            sdot=sddot,
            W_hat=W_dot,
            delta_hat=delta_dot,
            mu_m_hat=mu_m_dot,
            attitude=att.state_dot,
            observer=obs_dot,
        )
        signals = {
            "eta_e": sf.eta_e,
            "eta_a": sf.eta_a,
            "V_p": sf.V_p,
            "g_s": sf.g_s,
            "G_1_norm": jnp.linalg.norm(sf.G_1),
            "G_2_norm": jnp.linalg.norm(sf.G_2),
            "H_p_norm": jnp.linalg.norm(H_p),
            "alpha_v_norm": jnp.linalg.norm(alpha_v),
            "z_v_norm": jnp.linalg.norm(z_v),
            "z_s": z_s,
            "delta_hat": delta_hat,
            "mu_m_hat": state.mu_m_hat,
            "va_hat": va_hat,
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
