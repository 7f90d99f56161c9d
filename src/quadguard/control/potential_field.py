"""The potential-field baseline M_2 of Jin & Hu's Fig. 4.

The paper compares its controller with "the potential function (PF)-based
controller [24]" and prints only its gains, ``kappa_1 = 0.4``, ``kappa_2 = 1`` and
``kappa_obs = 0.01``; ref. [24] is not available. quadguard uses the classic
artificial potential field of Khatib (1986): a quadratic attractive potential to
the (attacker-aware) desired position ``p_d(s, d_a)``, velocity damping relative to
the path's own velocity, and Khatib's FIRAS repulsion from the attacker, treated as
a point obstacle with an influence distance ``d_0``::

    U_att = 1/2 kappa_1 |p - p_d(s, d_a)|^2
    U_rep = 1/2 kappa_obs (1/d_a - 1/d_0)^2     for d_a < d_0,  0 otherwise
    a_des = -grad_p U_att - kappa_2 (pdot - (dp_d/ds) sdot) - grad_p U_rep
          = -kappa_1 (p - p_d) - kappa_2 (pdot - (dp_d/ds) sdot)
            + kappa_obs (1/d_a - 1/d_0) e_a / d_a^2 [d_a < d_0]

with ``e_a = (p - p_a)/d_a``. ``grad_p U_att`` holds ``p_d`` fixed (the classic
goal-attraction term; ``p_d`` moves with ``d_a`` but the attraction is not
differentiated through that dependence). The repulsion is the exact negative
gradient of ``U_rep``, continuous at ``d_a = d_0`` and pointing away from the
attacker. The path parameter advances at the desired speed through the leading
term of the timing law (27), ``s'' = -K_s (sdot - v_d(s, d_a))`` with the scenario's
``K_s`` (100: a 10 ms lag), so ``sdot = v_d`` to within that lag.

Why this form: it is the textbook PF law with exactly three gains, which matches
the three gains the paper prints; it uses only what a real vehicle measures (its
own state and the attacker position), and - like every PF law - it encodes neither
the safety bound ``Omega_a(s)`` nor the performance bound ``Omega_H(s, d_a)``: those
are what the paper's composite barrier adds. ``d_0`` is not printed; 5 m (a few
times the largest ``Omega_a``, 2 m) is our choice.

The demanded acceleration becomes a thrust vector in the paper's z-down frame
(``m pddot = m g e_z - u + N_1``)::

    u = m (g e_z - a_des)

which feeds the same thrust/attitude extraction (57)-(59) and the same adaptive
attitude loop (40)-(43) as M_1 (:mod:`quadguard.control.attitude`, by default M_1's default
loop: D2, D3 and D5's integral action, with the scenario's attitude gains). The law stays defined past a constraint
violation, so the simulation runs to the end (``terminates_on_violation = False``).
"""

from __future__ import annotations

from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from quadguard.control.attitude import AttitudeLoop, AttitudeState
from quadguard.control.base import (
    AbstractController,
    ControlOutput,
    attitude_stage,
    start_command_filter,
)
from quadguard.model.rigid_body import E_Z, PlantState
from quadguard.errors import QuadguardError
from quadguard.scenario.spec import Knowledge, Scenario, initial_path_speed

Scalar = Float[Array, ""]
Vec3 = Float[Array, "3"]


class PotentialFieldState(eqx.Module):
    """Controller state: the path parameter and the attitude loop."""

    s: Scalar
    sdot: Scalar
    attitude: AttitudeState


def repulsion(p: Vec3, p_a: Vec3, kappa_obs: Scalar, d_0: Scalar) -> Vec3:
    """Khatib's repulsive acceleration ``-grad_p U_rep`` from a point obstacle at ``p_a``.

    ``kappa_obs (1/d_a - 1/d_0) e_a / d_a^2`` inside the influence distance ``d_0``,
    zero outside; it points along ``e_a = (p - p_a)/d_a``, away from the attacker.
    """
    E_a = p - p_a
    d_a = jnp.linalg.norm(E_a)
    e_a = E_a / d_a
    magnitude = kappa_obs * (1.0 / d_a - 1.0 / d_0) / d_a**2
    return jnp.where(d_a < d_0, magnitude, 0.0) * e_a


class PotentialField(AbstractController):
    """Artificial-potential-field position law M_2 (see the module docstring).

    Attributes:
        kappa_1: attraction gain (the paper's 0.4), 1/s^2.
        kappa_2: damping gain (the paper's 1), 1/s.
        kappa_obs: repulsion gain (the paper's 0.01), m^3/s^2.
        d_0: influence distance of the repulsion, m (not printed; our choice).
        attitude: the attitude loop (the same default as M_1).
    """

    kappa_1: float = eqx.field(static=True, default=0.4)
    kappa_2: float = eqx.field(static=True, default=1.0)
    kappa_obs: float = eqx.field(static=True, default=0.01)
    d_0: float = eqx.field(static=True, default=5.0)
    attitude: AttitudeLoop = AttitudeLoop(integral_damping=0.5)

    name: ClassVar[str] = "potential_field"
    terminates_on_violation: ClassVar[bool] = False

    def __check_init__(self):
        for field in ("kappa_1", "kappa_2", "kappa_obs", "d_0"):
            value = getattr(self, field)
            if not value >= 0 or (field == "d_0" and not value > 0):
                raise QuadguardError(
                    f"PotentialField.{field} must be {'positive' if field == 'd_0' else 'non-negative'}; "
                    f"got {value} (e.g. PotentialField(kappa_1=0.4, kappa_2=1.0, kappa_obs=0.01, d_0=5.0))"
                )

    @property
    def variant(self) -> str:
        paper = (0.4, 1.0, 0.01, 5.0)
        mine = (self.kappa_1, self.kappa_2, self.kappa_obs, self.d_0)
        return "default" if mine == paper and self.attitude == AttitudeLoop(integral_damping=0.5) else "custom"

    def desired_acceleration(
        self, knowledge: Knowledge, s: Scalar, sdot: Scalar, p: Vec3, v: Vec3, p_a: Float[Array, "N 3"]
    ) -> tuple[Vec3, Vec3, Vec3]:
        """``(a_des, a_att, a_rep)``: the total, the attraction + damping part, the
        repulsion (summed over the attackers, one point obstacle each)."""
        mission = knowledge.mission
        p_a = jnp.reshape(p_a, (-1, 3))  # one attacker may come as a 3-vector
        d_a = jnp.linalg.norm(p - p_a, axis=-1)
        p_d = mission.path(s, d_a)
        dpd_ds = jax.jacfwd(mission.path, argnums=0)(s, d_a)
        a_att = -self.kappa_1 * (p - p_d) - self.kappa_2 * (v - dpd_ds * sdot)
        a_rep = sum(repulsion(p, p_a[i], self.kappa_obs, self.d_0) for i in range(p_a.shape[0]))
        return a_att + a_rep, a_att, a_rep

    # --- interface ----------------------------------------------------------------

    def init(self, scenario: Scenario) -> PotentialFieldState:
        ic = scenario.initial
        state = PotentialFieldState(
            s=ic.s0,
            sdot=initial_path_speed(scenario),
            attitude=self.attitude.init(ic.Theta0, ic.rho_J_hat0, ic.mu_J_hat0),
        )
        return start_command_filter(self, scenario, state)

    def __call__(
        self,
        t: Scalar,
        plant: PlantState,
        p_a: Float[Array, "N 3"],
        state: PotentialFieldState,
        knowledge: Knowledge,
    ) -> ControlOutput:
        mission, design = knowledge.mission, knowledge.design
        m, g = knowledge.m, knowledge.g
        s, sdot = state.s, state.sdot
        p_a = jnp.reshape(p_a, (-1, 3))
        v_d = mission.speed(s, jnp.linalg.norm(plant.p - p_a, axis=-1))

        a_des, a_att, a_rep = self.desired_acceleration(knowledge, s, sdot, plant.p, plant.v, p_a)
        u = m * (g * E_Z - a_des)

        # the path parameter follows v_d: leading term of the timing law (27)
        sddot = -design.position.K_s * (sdot - v_d)

        att = attitude_stage(self.attitude, t, u, plant, state.attitude, knowledge)
        state_dot = PotentialFieldState(s=sdot, sdot=sddot, attitude=att.state_dot)
        signals = {
            "a_att_norm": jnp.linalg.norm(a_att),
            "a_rep_norm": jnp.linalg.norm(a_rep),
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
