"""Co-simulation: quadguard's controller, sampled, flying RotorPy's multirotor.

The loop is :func:`quadguard.simulate.solve_sampled`'s, with the plant step handed to
RotorPy (``quadguard.model.rotorpy_plant``): at each sample ``t_k = k T``

1. the controller sees the vehicle (RotorPy's state in the paper's frames) and the
   attackers, through the scenario's sensing when it has one (noise, delay; the same
   keys as quadguard's own loop);
2. its output ``(F, tau)`` is held over ``[t_k, t_k + T)`` and RotorPy integrates its
   vehicle over the period under that command (rotor-speed lag, rotor limits, its
   aerodynamics when on, with the scenario's turbulence as the wind it flies in), with
   the paper's N_1, N_2 held at the period's midpoint;
3. the controller's own state takes one explicit Euler step, as in quadguard's loop;
   the attackers ``p_a' = v_a(p - p_a)`` take four RK4 steps against the vehicle's
   position interpolated linearly over the period.

The stopping conditions (a margin at 0, the thrust turning over, a non-finite state)
are checked at every sample, as in quadguard's loop, and the result is the same
:class:`~quadguard.simulate.SimulationResult`: summary, figures and CSV work unchanged.
The rotor thrusts in the saved states are RotorPy's (``k_eta w^2``, in quadguard's rotor
order), so the delivered thrust and torque in the signals are what RotorPy's rotors gave.

Without a ``[plant.rotors]`` table the vehicle gets the rotors of
:func:`~quadguard.model.rotorpy_plant.vehicle_params`, and the scenario that the result
carries gets the same :class:`~quadguard.model.rotors.Rotors`, so its outputs describe
the vehicle that flew.

RotorPy allocates ``cmd_ctbm`` by clipping each rotor, which is the ``"clip"`` mixer of
:class:`~quadguard.model.rotors.Rotors`; with a desaturating mixer (``"priority"``,
``"uniform"``) the command is desaturated by it first and RotorPy receives the wrench of
its rotor commands, which its allocation then delivers unclipped.

The host-side loop costs about 2 ms per sample (RotorPy's ``solve_ivp`` call
dominates), 10-20 s for the paper's 20 s at 200 Hz; it is a cross-check, not a sweep path.
"""

from __future__ import annotations

import time

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from quadguard.control.base import AbstractController
from quadguard.errors import QuadguardError
from quadguard.model import rotorpy_plant as rp
from quadguard.model.rigid_body import PlantState
from quadguard.scenario.spec import Scenario, attacker_velocities, check_control, check_feasible
from quadguard.simulate import (
    MARGIN_NAMES,
    ClosedLoopState,
    RawSolution,
    SimulationResult,
    control_sample,
    initial_state,
    to_result,
)

#: RK4 steps of the attackers per sample period
ATTACKER_SUBSTEPS = 4


def with_rotorpy_rotors(scenario: Scenario) -> Scenario:
    """The scenario whose ``plant.rotors`` describes the RotorPy vehicle: its own
    ``[plant.rotors]``, or :func:`~quadguard.model.rotorpy_plant.default_rotors`."""
    if scenario.plant.rotors is not None:
        return scenario
    rotors = rp.default_rotors(scenario.plant)
    return eqx.tree_at(lambda sc: sc.plant.rotors, scenario, rotors, is_leaf=lambda x: x is None)


def _jitted_steps(scenario: Scenario, controller: AbstractController):
    """The jitted pieces of one sample: the controller's (:func:`~quadguard.simulate.control_sample`,
    with the disturbances at the period's midpoint and the turbulence's step) and the
    attackers' (RK4 against the vehicle's interpolated position)."""
    attackers, plant, wind = scenario.attackers, scenario.plant, scenario.wind
    T = scenario.control.period
    if wind is not None:
        Phi_w, Lq_w, C_w = wind.discretise(T)

    @jax.jit
    def command(k, y: ClosedLoopState, line, xw):
        out, flags, ctrl, line, seen = control_sample(scenario, controller, k, y, line)
        t_mid = k * T + T / 2
        gust, xw_next = (None, None) if wind is None else (C_w @ xw, wind.advance(xw, k, Phi_w, Lq_w))
        F, tau = out.F, out.tau
        if plant.rotors.mixer != "clip":  # the vehicle's mixer, ahead of RotorPy's allocation
            F, tau = plant.rotors.wrench(plant.rotors.command(F, tau))
        return F, tau, flags, ctrl, line, seen, plant.N1(t_mid), plant.N2(t_mid), gust, xw_next

    @jax.jit
    def advance_attackers(p_a, p0, p1):
        h = T / ATTACKER_SUBSTEPS

        def f(tau, q):  # tau in [0, 1] over the period
            return attacker_velocities(attackers, p0 + tau * (p1 - p0), q)

        def rk4(i, q):
            a = i / ATTACKER_SUBSTEPS
            d = 1.0 / ATTACKER_SUBSTEPS
            k1 = f(a, q)
            k2 = f(a + d / 2, q + h / 2 * k1)
            k3 = f(a + d / 2, q + h / 2 * k2)
            k4 = f(a + d, q + h * k3)
            return q + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)

        return jax.lax.fori_loop(0, ATTACKER_SUBSTEPS, rk4, p_a)

    return command, advance_attackers


def simulate_rotorpy(
    scenario: Scenario,
    controller: AbstractController,
    *,
    aero: bool = True,
    check: bool = True,
    rtol: float = 1e-9,
    atol: float = 1e-9,
) -> SimulationResult:
    """Fly ``controller`` on RotorPy's multirotor (module docstring).

    Args:
        scenario: needs ``[control] rate_hz`` (RotorPy is stepped once per sample).
        controller: any quadguard controller.
        aero: RotorPy's aerodynamics (drag, rotor drag, inflow, translational lift); with
            a ``[wind]`` table, the turbulence is the wind they see.
        check: refuse an infeasible start (:func:`~quadguard.scenario.spec.check_feasible`, and the controller's own
            ``check_initial``).
        rtol, atol: RotorPy's integrator (DOP853) tolerances.
    """
    if scenario.control.rate_hz is None:
        raise QuadguardError(
            "--plant rotorpy flies the controller at a sample rate: set [control] rate_hz "
            "in the scenario or pass --rate-hz (for example 200)"
        )
    check_control(scenario.control, scenario.duration, scenario.solver.save_dt, scenario.sensing, scenario.wind)
    if check:
        check_feasible(scenario)
        controller.check_initial(scenario)
    scenario = with_rotorpy_rotors(scenario)
    vehicle, params = rp.make_vehicle(scenario.plant, aero=aero, rtol=rtol, atol=atol)
    T = scenario.control.period
    n_samples = int(round(scenario.duration * scenario.control.rate_hz))
    per_save = int(round(scenario.solver.save_dt * scenario.control.rate_hz))
    sensing, wind = scenario.sensing, scenario.wind
    command, advance_attackers = _jitted_steps(scenario, controller)

    t_wall = time.perf_counter()
    y = initial_state(scenario, controller)  # rotors trimmed to the first command's thrusts
    ic = y.plant
    state = rp.to_rotorpy(ic.p, ic.v, ic.Theta, ic.omega)
    speeds = np.sqrt(np.asarray(y.rotors) / params["k_eta"])
    state.update(wind=np.zeros(3), rotor_speeds=speeds)
    line = None if sensing is None else sensing.start(y.plant, y.p_a)
    xw = None if wind is None else wind.initial_state(T)

    saved_t, saved_y, saved_seen = [], [], []
    flags = np.zeros(len(MARGIN_NAMES) + 2, dtype=bool)
    stopped = False
    k = 0
    seen = None
    for k in range(n_samples + 1):
        F, tau, fl, ctrl, line_next, seen, N1, N2, gust, xw_next = command(jnp.asarray(k, jnp.int64), y, line, xw)
        if k % per_save == 0:
            saved_t.append(k * T)
            saved_y.append(y)
            saved_seen.append(seen)
        fl = np.asarray(fl)
        if fl.any():
            flags, stopped = fl, True
            break
        if k == n_samples:
            break
        # RotorPy's step over [t_k, t_k + T] under the held command, gust and disturbances
        if wind is not None:
            state["wind"] = rp.C @ np.asarray(gust)
        vehicle.hold_disturbance(np.asarray(N1), np.asarray(N2))
        state = vehicle.step(state, rp.wrench_to_rotorpy(float(F), np.asarray(tau)), T)
        p, v, Theta, omega = rp.from_rotorpy(state)
        p_a = advance_attackers(y.p_a, y.plant.p, jnp.asarray(p))
        y = ClosedLoopState(
            plant=PlantState(p=jnp.asarray(p), v=jnp.asarray(v), Theta=jnp.asarray(Theta), omega=jnp.asarray(omega)),
            p_a=p_a,
            controller=ctrl,
            rotors=jnp.asarray(rp.rotor_thrusts(params, state["rotor_speeds"])),
        )
        line, xw = line_next, xw_next
    wall = time.perf_counter() - t_wall

    stack = lambda xs: jax.tree_util.tree_map(lambda *a: jnp.stack(a), *xs)  # noqa: E731
    t_final = k * T
    measured = None
    if sensing is not None:
        measured = stack(saved_seen + [seen])  # aligned with the saves, then the end state's
    raw = RawSolution(
        ts=jnp.asarray(saved_t),
        ys=stack(saved_y),
        t_final=jnp.asarray(t_final),
        y_final=y,
        result=jnp.asarray(diffrax.RESULTS.event_occurred._value if stopped else diffrax.RESULTS.successful._value),
        event_mask=tuple(jnp.asarray(f) for f in flags),
        num_steps=jnp.asarray(k),
        num_accepted_steps=jnp.asarray(k),
        num_rejected_steps=jnp.asarray(0),
        measured=measured,
    )
    return to_result(raw, scenario, controller, wall_time_s=wall)
