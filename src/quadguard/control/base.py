"""The controller interface shared by every position controller.

A controller is an ``eqx.Module`` with a continuous-time internal state (adaptive
estimates, path parameter, filters) that is integrated together with the plant. It
sees only a :class:`~quadguard.scenario.spec.Knowledge` - the mission, its design
constants, ``m`` and ``g`` - and the measured plant state and attacker position; it
never sees the attacker law, ``J`` or the disturbances.
"""

from __future__ import annotations

import abc
from typing import Any, NamedTuple

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float, PyTree

from quadguard.model.rigid_body import PlantState
from quadguard.scenario.spec import Knowledge, Scenario

Scalar = Float[Array, ""]
Vec3 = Float[Array, "3"]


class ControlOutput(NamedTuple):
    """What a controller returns at one instant.

    Attributes:
        F: thrust, N.
        tau: body torques, N m.
        u: the thrust vector F R_d e_z the position loop asked for, N.
        Theta_d: desired attitude [phi_d, theta_d, psi_d], rad.
        s, sdot: path parameter and its rate.
        v_d: desired path speed v_d(s, d_a).
        state_dot: time derivative of the controller state.
        signals: controller-specific diagnostics (name -> scalar or array).
    """

    F: Scalar
    tau: Vec3
    u: Vec3
    Theta_d: Vec3
    s: Scalar
    sdot: Scalar
    v_d: Scalar
    state_dot: PyTree
    signals: dict[str, Any]


class AbstractController(eqx.Module):
    """Base class: ``init`` gives the state at t = 0, ``__call__`` the control law."""

    #: short identifier used on the command line and in reports
    name: eqx.AbstractClassVar[str]
    #: True when the law is undefined past a constraint violation (the barrier
    #: controller); the simulation then stops at the first violation.
    terminates_on_violation: eqx.AbstractClassVar[bool]

    @abc.abstractmethod
    def init(self, scenario: Scenario) -> PyTree:
        """Controller state at t = 0 (uses only what the controller may know)."""

    @abc.abstractmethod
    def __call__(
        self, t: Scalar, plant: PlantState, p_a: Float[Array, "N 3"], state: PyTree, knowledge: Knowledge
    ) -> ControlOutput:
        """The control law at time t; ``p_a`` holds the measured attacker positions, one row each."""

    def with_diagnostics(self) -> AbstractController:
        """This controller where its diagnostic signals are read (:func:`quadguard.simulate.outputs`):
        the same law, which may then compute those signals along with its terms instead of on
        their own. The integration uses the controller itself, whose program leaves them out.
        The controller itself by default."""
        return self

    def initial_barrier_margins(self, scenario: Scenario) -> Float[Array, " N"] | None:
        """The margins of this controller's own barriers at t = 0, one per attacker, all
        positive where it may start (beyond the scenario's constraints, which
        :func:`~quadguard.scenario.spec.check_feasible` checks). Traceable, so that a
        sweep flags an inadmissible draw as it flags an infeasible one. ``None``: no
        barrier of its own (the default)."""
        return None

    def state_dot_given(self, state: PyTree, out: ControlOutput, knowledge: Knowledge, allocate) -> PyTree:
        """The derivative of the controller's state once the vehicle's answer to ``out``
        is known. ``allocate(F, tau) -> (F, tau)`` is what the actuators settle to for
        that command (the closed loop's mixer and limits, which the controller never
        sees as numbers, as a flight stack's rate loop is told its mixer's saturation).

        ``out.state_dot`` unchanged, unless the controller's attitude loop has D17's
        delivery gate: then its adaptation is scaled by the delivered fraction of the
        torque (:func:`delivered_fraction`, :meth:`AttitudeLoop.gate`)."""
        loop = getattr(self, "attitude", None)
        if loop is None or not loop.delivery_gate:
            return out.state_dot
        _, tau_delivered = allocate(out.F, out.tau)
        attitude_dot = loop.gate(
            state.attitude,
            out.state_dot.attitude,
            out.signals["rho_J_drive"],
            out.signals["mu_J_drive"],
            knowledge.design.attitude,
            delivered_fraction(out.tau, tau_delivered),
        )
        return eqx.tree_at(lambda d: d.attitude, out.state_dot, attitude_dot)

    def check_initial(self, scenario: Scenario) -> None:
        """Raise :class:`~quadguard.scenario.spec.InfeasibleScenarioError` if
        :meth:`initial_barrier_margins` is not positive; nothing to check by default."""


# --- what every controller shares: the attitude stage and the filter start ----------


def delivered_fraction(tau: Vec3, tau_delivered: Vec3) -> Scalar:
    """D17's ``kappa``: the share of the demanded torque that is delivered along it,
    ``clip(tau_delivered . tau / |tau|^2, 0, 1)``; 1 for no demand. Exactly 1 where
    the torque is delivered as demanded; a uniform mixer's scale where it scales."""
    tt = tau @ tau
    kappa = jnp.clip((tau_delivered @ tau) / jnp.where(tt > 0.0, tt, 1.0), 0.0, 1.0)
    return jnp.where(tt > 0.0, kappa, 1.0)


class AttitudeStage(NamedTuple):
    """The thrust/attitude part shared by every position controller."""

    F: Scalar
    Theta_d: Vec3
    tau: Vec3
    state_dot: Any  # AttitudeState derivative
    signals: dict[str, Any]


def attitude_stage(loop, t: Scalar, u: Vec3, plant: PlantState, state, knowledge: Knowledge) -> AttitudeStage:
    """Eqs (57)-(59) on the thrust vector ``u``, then the attitude loop ``loop``
    (an :class:`~quadguard.control.attitude.AttitudeLoop`) on ``state`` (its AttitudeState)."""
    from quadguard.control.attitude import extract_attitude

    design = knowledge.design
    cmd = extract_attitude(u, knowledge.mission.psi_d(t))
    att, att_dot = loop(plant.Theta, plant.omega, cmd.Theta_d, state, design.attitude, design.eps_r)
    signals = {
        "u3": u[2],
        "rho_J_hat": state.rho_J_hat,
        "mu_J_hat": state.mu_J_hat,
        "z_Theta": att.z_Theta,
        "Theta_ref": att.Theta_ref,
        # D17's gate needs the error-driven parts of (42), (43) (AbstractController.state_dot_given)
        **({"rho_J_drive": att.rho_drive, "mu_J_drive": att.mu_drive} if loop.delivery_gate else {}),
    }
    return AttitudeStage(F=cmd.F, Theta_d=cmd.Theta_d, tau=att.tau, state_dot=att_dot, signals=signals)


def initial_plant(scenario: Scenario) -> PlantState:
    ic = scenario.initial
    return PlantState(p=ic.p0, v=ic.v0, Theta=ic.Theta0, omega=ic.omega0)


@eqx.filter_jit
def law(
    controller: AbstractController, t: Scalar, plant: PlantState, p_a: Float[Array, "N 3"], state: PyTree,
    knowledge: Knowledge,
) -> ControlOutput:
    """``controller(t, plant, p_a, state, knowledge)``, jitted. The closed loop calls the
    law once per stage of its solver and once more at t = 0: through this one jitted
    function JAX traces it once per program and reuses that trace at every other call
    with the same shapes (measured: the paper run's trace 9.2 -> 5.2 s). XLA inlines the calls
    before it optimises, so the arithmetic is the same to the bit."""
    return controller(t, plant, p_a, state, knowledge)


@eqx.filter_jit
def first_output(controller: AbstractController, scenario: Scenario, state: PyTree) -> ControlOutput:
    """The law at t = 0 on the initial plant and attacker (the command filter's start, the
    rotors' trim). Jitted: outside a trace (a controller's init called on its own), JAX
    would run the law's few thousand operations one by one, about 30 s on the first call
    of a process."""
    return law(controller, jnp.zeros(()), initial_plant(scenario), scenario.p_a0, state, scenario.knowledge)


def start_command_filter(controller: AbstractController, scenario: Scenario, state: PyTree) -> PyTree:
    """Set the command filter of ``state.attitude`` on the first desired attitude.

    u(0) does not depend on the filter state, so one evaluation of the law at t = 0
    gives Theta_d(0)."""
    return eqx.tree_at(lambda st: st.attitude.Theta_c, state, first_output(controller, scenario, state).Theta_d)
