"""The closed loop: plant + attacker + controller state, integrated with diffrax.

:func:`closed_loop_vector_field` is the whole right-hand side as one pure function
``f(t, y, args)``; :func:`solve` integrates it (jit-compilable and ``jax.vmap``-able
over scenarios); :func:`simulate` is the host-side wrapper that checks feasibility,
compiles, runs, times, and turns the solution into a :class:`SimulationResult` with
every signal of Figs 4-10 on the saved time grid.

Integration: explicit Runge-Kutta ``Tsit5`` (5th order, 4th-order embedded error
estimate, FSAL) with a PID step-size controller at ``rtol = 1e-5``, ``atol = 1e-7``
by default (``SolverSettings``): 5e-6 m from a run 10,000 times tighter, and within 8% of
the step count the loop's fastest mode allows. The loop is moderately stiff around the attacker
encounter (the timing law's ``K_s = 100``, barrier curvature ``~ 1/eps^2``); an
adaptive explicit method resolves it with steps of a few ms, which costs less than
the Jacobians an implicit method would need (each one a derivative of a
right-hand side that already holds second derivatives of V_p). ``Kvaerno5`` is
selectable for comparison. See docs/numerics.md for the measurements.

Constraint violations are diffrax events on the signed margins
(:func:`quadguard.control.barrier.margins`), located by Newton's method on the dense
interpolant. For a controller whose law is undefined past a violation
(``terminates_on_violation``) the solve ends there and keeps everything up to it; it also
ends where the controller's demanded thrust turns over (``u_3 <= 0``), outside the domain
of the attitude extraction (57)-(59) (a boolean event on ``ClosedLoopState.reversal``,
at the end of the step in which a stage saw it), instead of grinding through the step
budget as the loop diverges.

The plant receives what its actuators deliver (``Plant.actuate``: the thrust and torque
limits), which the controllers do not know.
"""

from __future__ import annotations

import dataclasses
import os
import time
from pathlib import Path

import diffrax
import equinox as eqx
import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array, Float, PyTree

from quadguard.control.barrier import geometry, margins, safety_margins
from quadguard.control.base import AbstractController, first_output, law
from quadguard.model.rigid_body import PlantState, plant_vector_field
from quadguard.scenario.spec import Scenario, attacker_velocities, check_control, check_feasible

Scalar = Float[Array, ""]

MARGIN_NAMES = ("safety", "upper", "lower", "bound")
MARGIN_TEXT = {
    "safety": "safety constraint d_a > Omega_a(s) (eq 8)",  # (the nearest threat's, with several attackers)
    "upper": "performance constraint d_e < Omega_H(s, d_a) (eq 10)",
    "lower": "performance constraint d_e > eps (eq 11)",
    "bound": "barrier domain Omega_H(s, d_a) > 2 eps",
}


class ClosedLoopState(eqx.Module):
    """Everything that is integrated: plant, attacker position, controller state."""

    plant: PlantState
    p_a: Float[Array, "N 3"]  # the attackers' positions, one row each
    controller: PyTree
    rotors: Float[Array, "4"] | None = None  # rotor thrusts, N (with a rotor model)
    # the integral of max(0, -u_3) dt, a detector rather than physics: exactly 0 while the
    # demanded thrust along e_3 stays positive (continuous control of a controller that stops
    # at violations; :func:`solve`)
    reversal: Float[Array, ""] | None = None


def all_finite(y) -> Array:
    """Whether every leaf of the pytree ``y`` is finite."""
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in jax.tree_util.tree_leaves(y)]))


def closed_loop_vector_field(t: Scalar, y: ClosedLoopState, args) -> ClosedLoopState:
    """d/dt of the closed loop: eqs (1)-(3) under the controller, and p_a' = v_a(Z_a)."""
    scenario, controller = args
    out = law(controller, t, y.plant, y.p_a, y.controller, scenario.knowledge)
    plant = scenario.plant
    F, tau, rotors_dot = plant.deliver(out.F, out.tau, y.rotors)
    plant_dot = plant_vector_field(y.plant, F, tau, plant.m, plant.g, plant.J, plant.N1(t), plant.N2(t))
    p_a_dot = attacker_velocities(scenario.attackers, y.plant.p, y.p_a)
    controller_dot = controller.state_dot_given(y.controller, out, scenario.knowledge, plant.allocated)
    reversal_dot = None if y.reversal is None else jnp.maximum(-out.u[2], 0.0)
    return ClosedLoopState(
        plant=plant_dot, p_a=p_a_dot, controller=controller_dot, rotors=rotors_dot, reversal=reversal_dot
    )


def initial_state(scenario: Scenario, controller: AbstractController) -> ClosedLoopState:
    """The state at t = 0. With a rotor model the rotors start at the thrusts that the
    first command asks (trimmed, as a vehicle that is already flying)."""
    ic = scenario.initial
    y = ClosedLoopState(
        plant=PlantState(p=ic.p0, v=ic.v0, Theta=ic.Theta0, omega=ic.omega0),
        p_a=scenario.p_a0,
        controller=controller.init(scenario),
    )
    rotors = scenario.plant.rotors
    if rotors is None:
        return y
    out = first_output(controller, scenario, y.controller)
    return dataclasses.replace(y, rotors=rotors.command(out.F, out.tau))


def _margins_of(y: ClosedLoopState, scenario: Scenario, controller: AbstractController) -> dict:
    return _margins_at(scenario.mission, controller_path_parameter(y.controller), y.plant.p, y.p_a)


@eqx.filter_jit
def _margins_at(mission, s: Scalar, p, p_a) -> dict:
    """The margins of :func:`~quadguard.control.barrier.margins` at one state. Jitted, as
    :func:`~quadguard.control.base.law` is: the events call it at each step's end, in the
    root find and at the event's state, and JAX traces it once."""
    return margins(geometry(mission, s, p, p_a), mission.eps)


def _margin_vector(marg: dict) -> Array:
    """The margins of ``marg`` as one array, in the order of MARGIN_NAMES."""
    return jnp.stack([marg[name] for name in MARGIN_NAMES])


def controller_path_parameter(state: PyTree) -> Scalar:
    """Every quadguard controller carries the path parameter as ``state.s``."""
    return state.s


def _physics_norm(error: ClosedLoopState) -> Scalar:
    """diffrax's RMS norm of the scaled local error, over the closed loop's state without
    the reversal detector: the steps are those of the physics, with or without it (and its
    kink where u_3 crosses 0 does not grind the step size down)."""
    return optx.rms_norm(dataclasses.replace(error, reversal=None))


def _solver(name: str):
    solvers = {
        "Tsit5": diffrax.Tsit5,
        "Dopri5": diffrax.Dopri5,
        "Dopri8": diffrax.Dopri8,
        "Kvaerno5": diffrax.Kvaerno5,
    }
    try:
        return solvers[name]()
    except KeyError:
        raise ValueError(f"unknown solver '{name}'; choose one of {', '.join(solvers)}") from None


class RawSolution(eqx.Module):
    """What :func:`solve` returns (arrays only, so it batches under vmap)."""

    ts: Float[Array, " n"]  # saved times; +inf past the end of the run
    ys: ClosedLoopState  # saved states (leading axis n)
    t_final: Scalar
    y_final: ClosedLoopState
    result: Array  # diffrax RESULTS code
    event_mask: tuple  # one bool per margin in MARGIN_NAMES, then thrust reversal, then non-finite
    num_steps: Array
    num_accepted_steps: Array
    num_rejected_steps: Array
    # sampled-data control with sensing: what the controller measured at each saved
    # instant (plant, p_a), so that the saved signals are the outputs it applied
    measured: tuple | None = None


class _RememberedStep(diffrax.AbstractAdaptiveStepSizeController):
    """diffrax's PID controller, whose state also keeps the step it proposes next.

    A solve that stops on its step budget and is resumed from its saved state
    (:func:`advance`) needs that step: ``SaveAt(controller_state=True)`` returns the
    controller's state but not the proposal. With it, the resumed solve takes the very
    steps the uninterrupted one would have, to the bit. The step sizes are the PID
    controller's own; this only remembers them."""

    pid: diffrax.PIDController

    @property
    def rtol(self):
        return self.pid.rtol

    @property
    def atol(self):
        return self.pid.atol

    @property
    def norm(self):
        return self.pid.norm

    def wrap(self, direction):
        return _RememberedStep(self.pid.wrap(direction))

    def init(self, terms, t0, t1, y0, dt0, args, func, error_order):
        tnext, state = self.pid.init(terms, t0, t1, y0, dt0, args, func, error_order)
        return tnext, (state, jnp.asarray(tnext - t0))

    def adapt_step_size(self, t0, t1, y0, y1_candidate, args, y_error, error_order, controller_state):
        state, _ = controller_state
        keep, next_t0, next_t1, jump, state, result = self.pid.adapt_step_size(
            t0, t1, y0, y1_candidate, args, y_error, error_order, state
        )
        return keep, next_t0, next_t1, jump, (state, jnp.asarray(next_t1 - next_t0)), result


class _Problem(eqx.Module):
    """The continuous closed loop as diffrax integrates it: one flat state vector, its
    right-hand side, the stopping events, the solver and its step-size control."""

    x0: Array
    unravel: object = eqx.field(static=True)
    term: diffrax.ODETerm
    solver: diffrax.AbstractSolver
    controller: _RememberedStep
    event: diffrax.Event
    ts: Array
    stops: bool = eqx.field(static=True)


def _problem(scenario: Scenario, controller: AbstractController) -> _Problem:
    settings = scenario.solver

    def least_margin(t, y, args, **kwargs):
        # one real-valued event for the four margins: the least of them reaches 0 where
        # the first one does, and the root find linearises one function, not four. Which
        # margin it was is read at the event's state
        return jnp.min(_margin_vector(_margins_of(y, scenario, controller)))

    def thrust_reversed(t, y, args, **kwargs):
        # u_3 > 0 is the domain of the attitude extraction (57)-(59). A boolean event at the
        # end of the step in which one of the solver's stages saw u_3 <= 0 (it can swing
        # through 0 in microseconds): y.reversal, the integral of max(0, -u_3), leaves 0 there.
        # (It is != 0, not > 0: one of Tsit5's weights is negative.) Reading the detector,
        # not calling the controller at the step's end, keeps five more copies of the
        # controller out of the program: a third of its trace and compile time, and a tenth
        # of each step's cost
        return y.reversal != 0.0

    def nonfinite(t, y, args, **kwargs):
        return ~all_finite(y)

    stops = controller.terminates_on_violation
    conds = (least_margin, thrust_reversed) if stops else ()
    y0 = initial_state(scenario, controller)
    if stops:
        y0 = dataclasses.replace(y0, reversal=jnp.zeros(()))
    # diffrax integrates the closed loop's state as one flat vector, so that its stages,
    # its error estimate and its interpolant act on one array, not on each of the state's
    # few dozen leaves: a third less trace, and the 20-s paper run a fifth faster. The
    # right-hand side, the events and the error norm see the state itself (unravel)
    x0, unravel = jax.flatten_util.ravel_pytree(y0)

    def flat(fn):
        return lambda t, y, args, **kwargs: fn(t, unravel(y), args, **kwargs)

    def vector_field(t, x, args):
        return jax.flatten_util.ravel_pytree(closed_loop_vector_field(t, unravel(x), args))[0]

    return _Problem(
        x0=x0,
        unravel=unravel,
        term=diffrax.ODETerm(vector_field),
        solver=_solver(settings.solver),
        controller=_RememberedStep(diffrax.PIDController(
            rtol=settings.rtol, atol=settings.atol, dtmin=settings.dtmin, force_dtmin=False,
            norm=lambda e: _physics_norm(unravel(e)),
        )),
        event=diffrax.Event(
            cond_fn=tuple(flat(c) for c in conds + (nonfinite,)),
            root_finder=optx.Newton(rtol=1e-10, atol=1e-10),
        ),
        ts=jnp.asarray(scenario.save_times),
        stops=stops,
    )


def _diffeqsolve(problem: _Problem, scenario: Scenario, controller: AbstractController, **kwargs):
    return diffrax.diffeqsolve(
        problem.term,
        problem.solver,
        t1=scenario.duration,
        args=(scenario, controller),
        stepsize_controller=problem.controller,
        event=problem.event,
        throw=False,
        # nothing differentiates a run in reverse: ForwardMode's plain while loop, without
        # the checkpointing reverse mode would need, traces and lowers a quarter faster
        adjoint=diffrax.ForwardMode(),
        **kwargs,
    )


def _raw_solution(problem: _Problem, scenario, controller, sol_ts, sol_xs, result, event_mask, steps) -> RawSolution:
    """The :class:`RawSolution` of a solve's saves (``n`` grid slots and t1's)."""
    unravel = problem.unravel
    n = problem.ts.shape[0]
    ys = jax.vmap(unravel)(sol_xs[:n])
    # the end of the run is the last finite save: t1's slot, or, for a run an event ended,
    # the slot after the last saved time (where diffrax writes the event time)
    last = jnp.max(jnp.where(jnp.isfinite(sol_ts), jnp.arange(n + 1), -1))
    y_final = unravel(sol_xs[last])
    mask = tuple(event_mask)
    if problem.stops:
        # the margin event, as one flag per margin: the least margin at the event's state
        # is the one that reached 0
        which = jnp.argmin(_margin_vector(_margins_of(y_final, scenario, controller)))
        mask = tuple(mask[0] & (which == i) for i in range(len(MARGIN_NAMES))) + mask[1:]
    else:
        mask = (jnp.array(False),) * (len(MARGIN_NAMES) + 1) + mask
    return RawSolution(
        ts=sol_ts[:n],
        ys=ys,
        t_final=sol_ts[last],
        y_final=y_final,
        result=result,
        event_mask=mask,
        num_steps=steps[0],
        num_accepted_steps=steps[1],
        num_rejected_steps=steps[2],
    )


def _steps(sol) -> tuple:
    return tuple(sol.stats[k] for k in ("num_steps", "num_accepted_steps", "num_rejected_steps"))


def solve(scenario: Scenario, controller: AbstractController) -> RawSolution:
    """Integrate the closed loop over ``[0, scenario.duration]``. Pure and jittable.

    Continuous-time control (the default), or sampled-data control when
    ``scenario.control.rate_hz`` is set (:func:`solve_sampled`)."""
    check_control(scenario.control, scenario.duration, scenario.solver.save_dt, scenario.sensing, scenario.wind)  # static
    if scenario.control.rate_hz is not None:
        return solve_sampled(scenario, controller)
    settings = scenario.solver
    problem = _problem(scenario, controller)
    sol = _diffeqsolve(
        problem, scenario, controller, t0=0.0, dt0=settings.dt0, y0=problem.x0,
        saveat=diffrax.SaveAt(ts=problem.ts, t1=True), max_steps=settings.max_steps,
    )
    return _raw_solution(problem, scenario, controller, sol.ts, sol.ys, sol.result._value, sol.event_mask, _steps(sol))


# --- a run in segments: the same solve, paused every few hundred steps --------------------


class Segment(eqx.Module):
    """A continuous run in flight, between two calls of :func:`advance`: everything
    diffrax needs to go on as if it had never stopped (the state, the next step, the
    solver's first-same-as-last stage and the step-size controller's history), what it
    has saved so far, and its counts. Arrays only, so a batch of runs is one Segment
    with a leading axis, and a finished lane can be refilled with a new run
    (:mod:`quadguard.study.sweep.lanes`)."""

    t: Scalar  # where the run stands
    x: Array  # its flat state there
    solver_state: PyTree
    controller_state: PyTree  # (the PID controller's, the step it proposes next)
    ts: Array  # the saves so far, as solve's (n + 1,): +inf where not yet saved
    xs: Array
    saved: Array  # how many grid points are saved
    steps: Array  # (num_steps, num_accepted_steps, num_rejected_steps) so far
    result: Array  # diffrax's RESULTS code of the last segment
    event_mask: tuple
    done: Array


def start(scenario: Scenario, controller: AbstractController) -> Segment:
    """A run at t = 0, before its first step: what :func:`solve` starts from."""
    problem = _problem(scenario, controller)
    settings = scenario.solver
    terms = problem.term
    args = (scenario, controller)
    tnext, ctrl_state = problem.controller.init(terms, 0.0, scenario.duration, problem.x0, settings.dt0, args, None, None)
    tnext = jnp.minimum(tnext, scenario.duration)
    n = problem.ts.shape[0]
    dim = problem.x0.shape[0]
    n_events = len(problem.event.cond_fn)
    zero = jnp.zeros((), dtype=jnp.int64)
    return Segment(
        t=jnp.zeros(()),
        x=problem.x0,
        solver_state=problem.solver.init(terms, 0.0, tnext, problem.x0, args),
        controller_state=jax.tree_util.tree_map(jnp.asarray, ctrl_state),
        ts=jnp.full(n + 1, jnp.inf),
        xs=jnp.full((n + 1, dim), jnp.inf),
        saved=zero,
        steps=jnp.zeros(3, dtype=jnp.int64),
        result=jnp.asarray(diffrax.RESULTS.successful._value),
        event_mask=tuple(jnp.array(False) for _ in range(n_events)),
        done=jnp.array(False),
    )


def advance(scenario: Scenario, controller: AbstractController, seg: Segment, steps: int) -> Segment:
    """At most ``steps`` more solver steps of the run ``seg`` (a finished run stays as it
    is). ``start`` then ``advance`` until ``done`` takes the steps :func:`solve` takes and
    saves what it saves, to the bit; the run's step budget (``SolverSettings.max_steps``)
    must be a multiple of ``steps``."""
    settings = scenario.solver
    if settings.max_steps % steps:
        raise ValueError(f"the step budget {settings.max_steps} is not a multiple of the segment's {steps} steps")
    problem = _problem(scenario, controller)
    T = scenario.duration
    t0 = jnp.where(seg.done, T, seg.t)  # a finished run has nothing left to integrate
    # the grid points already saved are saved again at t0 (diffrax saves only within
    # [t0, t1]) and dropped below
    sol = _diffeqsolve(
        problem, scenario, controller, t0=t0, dt0=seg.controller_state[1], y0=seg.x,
        saveat=diffrax.SaveAt(ts=jnp.maximum(problem.ts, t0), t1=True, solver_state=True, controller_state=True),
        max_steps=steps, solver_state=seg.solver_state, controller_state=seg.controller_state, made_jump=False,
    )
    n = problem.ts.shape[0]
    slot = jnp.arange(n + 1)
    # the segment's end: t1's save, in the slot after its last grid point
    end = jnp.max(jnp.where(jnp.isfinite(sol.ts), slot, -1))
    total = seg.steps + jnp.stack(_steps(sol))
    paused = (sol.result == diffrax.RESULTS.max_steps_reached) & (total[0] < settings.max_steps)
    # grid points this segment saved: from seg.saved up to the end's slot (a paused
    # segment's end is not a grid point, the next segment saves that slot)
    fresh = (slot >= seg.saved) & (paused & (slot < end) | ~paused)
    ts = jnp.where(fresh, sol.ts, seg.ts)
    xs = jnp.where(fresh[:, None], sol.ys, seg.xs)
    nxt = Segment(
        t=sol.ts[end],
        x=sol.ys[end],
        solver_state=sol.solver_state,
        controller_state=sol.controller_state,
        ts=ts,
        xs=xs,
        saved=jnp.where(paused, end, n),
        steps=total,
        result=sol.result._value,
        event_mask=tuple(sol.event_mask),
        done=~paused,
    )
    return jax.tree_util.tree_map(lambda old, new: jnp.where(seg.done, old, new), seg, nxt)


def finish(scenario: Scenario, controller: AbstractController, seg: Segment) -> RawSolution:
    """The :class:`RawSolution` of a finished run, as :func:`solve` returns it."""
    problem = _problem(scenario, controller)
    return _raw_solution(problem, scenario, controller, seg.ts, seg.xs, seg.result, seg.event_mask, tuple(seg.steps))


def _event_flags(scenario: Scenario, controller: AbstractController, y: ClosedLoopState, u3: Scalar) -> Array:
    """The stopping conditions of :func:`solve`, checked at one state (sampled-data
    control): one flag per margin in MARGIN_NAMES (a margin at or below 0), thrust
    reversal, non-finite state."""
    nonfinite = ~all_finite(y)
    if controller.terminates_on_violation:
        marg = _margins_of(y, scenario, controller)
        flags = list(_margin_vector(marg) <= 0.0) + [u3 <= 0.0]
    else:
        flags = [jnp.array(False)] * (len(MARGIN_NAMES) + 1)
    return jnp.stack(flags + [nonfinite])


def control_sample(scenario: Scenario, controller: AbstractController, k, y: ClosedLoopState, line):
    """One sample of sampled-data control, at ``t_k = k T``: what the controller sees
    (the true state, or through ``[sensing]`` its noisy, delayed measurement, ``line``
    being the delay line), its output, the stopping flags of :func:`_event_flags` at the
    true state, and its own state advanced by one explicit Euler step.

    Returns:
        ``(out, flags, next controller state, line, (seen plant, seen p_a))``.
    """
    T = scenario.control.period
    sensing = scenario.sensing
    if sensing is None:
        seen_plant, seen_p_a = y.plant, y.p_a
    else:
        line, seen_plant, seen_p_a = sensing.observe(line, k, y.plant, y.p_a)
    out = law(controller, k * T, seen_plant, seen_p_a, y.controller, scenario.knowledge)
    flags = _event_flags(scenario, controller, y, out.u[2])
    state_dot = controller.state_dot_given(y.controller, out, scenario.knowledge, scenario.plant.allocated)
    ctrl = jax.tree_util.tree_map(lambda x, dx: x + T * dx, y.controller, state_dot)
    return out, flags, ctrl, line, (seen_plant, seen_p_a)


def solve_sampled(scenario: Scenario, controller: AbstractController) -> RawSolution:
    """Sampled-data control: the law is evaluated at ``t_k = k T``, ``T = 1/rate_hz``;
    its output ``(F, tau)`` is held over ``[t_k, t_k + T)`` (zero-order hold) and its own
    state advanced by one explicit Euler step, ``x_c <- x_c + T f_c(t_k, ...)``, as flight
    firmware does. Between samples the plant and the attacker are integrated with
    ``Tsit5`` at ``substeps`` fixed steps per period (their input is held, so the
    right-hand side is smooth there). Pure, jittable and ``jax.vmap``-able: a
    ``lax.scan`` over saved intervals of scans over samples.

    The stopping conditions of :func:`solve` (a margin at 0, the thrust turning over,
    a non-finite state) are checked at every sample, so a run ends at the first sample
    instant that sees one, and keeps that state. The saved grid falls on sample
    instants (``check_control``)."""
    control, settings = scenario.control, scenario.solver  # checked by solve (check_control)
    T = control.period
    per_save = int(round(settings.save_dt * control.rate_hz))
    ts = jnp.asarray(scenario.save_times)
    n_save = ts.shape[0]
    n_samples = per_save * (n_save - 1)  # K: the horizon's samples
    plant, attackers = scenario.plant, scenario.attackers
    n_flags = len(MARGIN_NAMES) + 2

    wind = scenario.wind
    if wind is not None:
        Phi_w, Lq_w, C_w = wind.discretise(T)

    def held(t, z, args):
        ps, p_a, thrusts = z  # plant, attacker, rotor thrusts (None without rotors)
        F_cmd, tau_cmd, gust = args  # the held command and the held gust
        N1 = plant.N1(t) if wind is None else plant.N1(t) + wind.drag_force(ps.v, gust)
        F, tau, thrusts_dot = plant.deliver(F_cmd, tau_cmd, thrusts)
        return (
            plant_vector_field(ps, F, tau, plant.m, plant.g, plant.J, N1, plant.N2(t)),
            attacker_velocities(attackers, ps.p, p_a),
            thrusts_dot,
        )

    term = diffrax.ODETerm(held)
    solver = diffrax.Tsit5()
    grid = jnp.linspace(0.0, T, control.substeps + 1)

    sensing = scenario.sensing

    def sample(carry, _):
        y, k, alive, mask, line, xw, j = carry
        t = k * T
        out, flags, ctrl, line, seen = control_sample(scenario, controller, k, y, line)
        # sample j = K is the end state's check, and the samples after it only fill the
        # last interval: they neither stop the run nor advance it
        stop = alive & jnp.any(flags) & (j <= n_samples)
        mask = jnp.where(stop, flags, mask)
        alive = alive & ~stop
        advance = alive & (j < n_samples)
        sol = diffrax.diffeqsolve(
            term, solver, t0=t, t1=t + T, dt0=None, y0=(y.plant, y.p_a, y.rotors),
            args=(out.F, out.tau, None if wind is None else C_w @ xw),
            stepsize_controller=diffrax.StepTo(t + grid), saveat=diffrax.SaveAt(t1=True),
            max_steps=control.substeps, adjoint=diffrax.ForwardMode(),
        )
        ps, p_a, rotors = jax.tree_util.tree_map(lambda x: x[-1], sol.ys)
        nxt = ClosedLoopState(plant=ps, p_a=p_a, controller=ctrl, rotors=rotors)
        y = jax.tree_util.tree_map(lambda a, b: jnp.where(advance, a, b), nxt, y)
        if wind is not None:  # the turbulence filters' exact step, driven by sample k's draw
            xw = wind.advance(xw, k, Phi_w, Lq_w)
        return (y, k + advance.astype(k.dtype), alive, mask, line, xw, j + 1), seen

    def interval(carry, _):
        carry, seen = jax.lax.scan(sample, carry, None, length=per_save)
        y, k, alive = carry[:3]
        # and what the controller saw at this interval's first sample (its saved start)
        return carry, (y, jnp.where(alive, k * T, jnp.inf), jax.tree_util.tree_map(lambda x: x[0], seen))

    y0 = initial_state(scenario, controller)
    k0 = jnp.array(0, dtype=jnp.int64)
    line = None if sensing is None else sensing.start(y0.plant, y0.p_a)
    xw0 = None if wind is None else wind.initial_state(T)  # turbulence at t = 0
    start = (y0, k0, jnp.array(True), jnp.zeros(n_flags, dtype=bool), line, xw0, k0)
    # the saved intervals, and one more whose first sample checks the end state: a run
    # that stops mid-interval keeps its state, and a stop found at the horizon's last
    # sample is seen there. One scan, so the law is compiled once, not twice
    (y_end, k_end, alive, mask, _, _, _), (ys, t_saved, seen_saved) = jax.lax.scan(
        interval, start, None, length=n_save
    )
    ys, t_saved = jax.tree_util.tree_map(lambda x: x[:-1], (ys, t_saved))
    seen_final = jax.tree_util.tree_map(lambda x: x[-1], seen_saved)  # the end state's measurement
    seen_saved = jax.tree_util.tree_map(lambda x: x[:-1], seen_saved)
    late = ~alive & (k_end == n_samples)  # stopped by the end state's check
    t_saved = jnp.where(late & (jnp.arange(n_save - 1) == n_save - 2), jnp.inf, t_saved)
    stopped = ~alive
    ys = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a[None], b]), y0, ys)
    t_all = jnp.concatenate([jnp.zeros(1), t_saved])
    steps = k_end * control.substeps
    return RawSolution(
        ts=t_all,
        ys=ys,
        t_final=k_end * T,
        y_final=y_end,
        result=jnp.where(stopped, diffrax.RESULTS.event_occurred._value, diffrax.RESULTS.successful._value),
        event_mask=tuple(mask[i] for i in range(n_flags)),
        num_steps=steps,
        num_accepted_steps=steps,
        num_rejected_steps=jnp.zeros_like(steps),
        measured=None if sensing is None else _measured_at_saves(seen_saved, seen_final),
    )


def _measured_at_saves(seen_saved, seen_final) -> tuple:
    """What the controller measured at each saved instant, aligned with ``ys``:
    ``seen_saved[j]`` is its measurement at the first sample of saved interval j (at
    save j), and the last slot is the end state's (``t_final``)."""
    return jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b[None]]), seen_saved, seen_final)


def outputs(
    scenario: Scenario, controller: AbstractController, t: Scalar, y: ClosedLoopState, measured: tuple | None = None,
    diagnostics: bool = True,
) -> dict:
    """Every signal of Figs 4-10 at one (t, y): the controller's outputs, the
    geometry and the margins. ``measured = (plant, p_a)``: what the controller saw
    (sampled-data control with sensing); its outputs are then computed from that, the
    geometry and margins from the true state. ``diagnostics``: the law as
    :meth:`~quadguard.control.base.AbstractController.with_diagnostics` gives it, which
    computes its diagnostic signals with its terms (``False``: for a caller that reads none
    of them, such as a sweep's metrics)."""
    seen_plant, seen_p_a = (y.plant, y.p_a) if measured is None else measured
    ctrl = controller.with_diagnostics() if diagnostics else controller
    out = law(ctrl, t, seen_plant, seen_p_a, y.controller, scenario.knowledge)
    geo = geometry(scenario.mission, out.s, y.plant.p, y.p_a)
    marg = margins(geo, scenario.mission.eps)
    rotors = scenario.plant.rotors
    F_delivered, tau_delivered, _ = scenario.plant.deliver(out.F, out.tau, y.rotors)
    sig = {
        "p": y.plant.p,
        "v": y.plant.v,
        "Theta": y.plant.Theta,
        "omega": y.plant.omega,
        "p_a": y.p_a,
        "p_d": geo.p_d,
        "Theta_d": out.Theta_d,
        "u": out.u,
        "F": out.F,
        "tau": out.tau,
        "F_delivered": F_delivered,
        "tau_delivered": tau_delivered,
        "s": out.s,
        "sdot": out.sdot,
        "v_d": out.v_d,
        "d_a": geo.d_a,
        "d_e": geo.d_e,
        "Omega_a": geo.Omega_a,
        "Omega_H": geo.Omega_H,
        "eps": jnp.broadcast_to(scenario.mission.eps, geo.d_e.shape),
        **{f"margin_{k}": v for k, v in marg.items()},
        "margin_safety_i": safety_margins(geo),
        **{f"ctrl_{k}": v for k, v in out.signals.items()},
    }
    if scenario.obstacles:
        sig["obstacle_clearance"] = jnp.stack([c.clearance(y.plant.p) for c in scenario.obstacles])
    if rotors is not None:
        sig["rotor_thrust"] = y.rotors
        sig["rotor_command"] = rotors.command(out.F, out.tau)
        sig["rotor_saturated"] = rotors.saturated(out.F, out.tau).astype(jnp.float64)
    if measured is not None:
        sig["p_measured"] = seen_plant.p
        sig["Theta_measured"] = seen_plant.Theta
        sig["p_a_measured"] = seen_p_a
    return sig


def trajectory_outputs(scenario: Scenario, controller: AbstractController, ts, ys, measured=None) -> dict:
    """:func:`outputs` over a saved trajectory (vmapped over time)."""
    return jax.vmap(lambda t, y, m: outputs(scenario, controller, t, y, m))(ts, ys, measured)


# --- host side ----------------------------------------------------------------------


_RESULT_NAMES = {
    int(diffrax.RESULTS.successful._value): "completed",
    int(diffrax.RESULTS.event_occurred._value): "event",
    int(diffrax.RESULTS.max_steps_reached._value): "max_steps_reached",
    int(diffrax.RESULTS.dt_min_reached._value): "step_size_collapsed",
}


@dataclasses.dataclass(frozen=True)
class Violation:
    constraint: str  # one of MARGIN_NAMES, or "non_finite"
    t: float
    description: str


@dataclasses.dataclass
class SimulationResult:
    """A finished (or stopped) run: the saved signals and how it ended.

    Attributes:
        t: saved times, s (up to the end of the run; the last one is the end time).
        signals: name -> array with leading axis ``len(t)`` (see :func:`outputs`).
        status: ``completed``, ``constraint_violated``, ``thrust_reversed`` (the demanded
            thrust turned over, u_3 <= 0, where (57)-(59) are undefined; a controller
            that stops at violations stops there), ``non_finite``,
            ``step_size_collapsed``, ``max_steps_reached`` or ``solver_failed``.
        violation: which constraint ended the run and when, if one did.
    """

    scenario: Scenario
    controller: AbstractController
    t: np.ndarray
    signals: dict[str, np.ndarray]
    status: str
    violation: Violation | None
    num_steps: int
    num_accepted_steps: int
    num_rejected_steps: int
    wall_time_s: float
    compile_time_s: float
    raw: RawSolution | None = None

    @property
    def ok(self) -> bool:
        return self.status == "completed"

    @property
    def message(self) -> str:
        if self.status == "completed":
            return f"completed {self.t[-1]:.3f} s"
        if self.status == "thrust_reversed":
            closest = min(MARGIN_NAMES, key=lambda k: float(self.signals[f"margin_{k}"][-1]))
            return (
                f"stopped at t = {self.violation.t:.4f} s: the demanded thrust turned over (u_3 <= 0), "
                "where the attitude extraction (57)-(59) is undefined (closest constraint: "
                f"{MARGIN_TEXT[closest]}, margin {float(self.signals[f'margin_{closest}'][-1]):.3g})"
            )
        if self.violation is not None:
            return f"{self.violation.description} violated at t = {self.violation.t:.4f} s"
        if self.status == "step_size_collapsed":
            closest = min(MARGIN_NAMES, key=lambda k: float(self.signals[f"margin_{k}"][-1]))
            return (
                f"stopped at t = {self.t[-1]:.4f} s: the step size fell below "
                f"{self.scenario.solver.dtmin:g} s, the loop became too stiff to integrate "
                f"(closest constraint: {MARGIN_TEXT[closest]}, margin "
                f"{float(self.signals[f'margin_{closest}'][-1]):.3g})"
            )
        if self.status == "max_steps_reached":
            return (
                f"stopped at t = {self.t[-1]:.4f} s: the solver used its {self.scenario.solver.max_steps} "
                "steps (raise SolverSettings.max_steps, or the loop has become too stiff)"
            )
        return f"stopped at t = {self.t[-1]:.4f} s: {self.status}"


def classify(raw: RawSolution, scenario: Scenario) -> tuple[str, Violation | None]:
    """Status and violation of one (unbatched) raw solution, on the host."""
    code = int(raw.result)
    t_final = float(raw.t_final)
    mask = [bool(m) for m in raw.event_mask]
    names = list(MARGIN_NAMES) + ["thrust_reversal", "non_finite"]
    kind = _RESULT_NAMES.get(code, "solver_failed")
    if kind == "event":
        hit = names[mask.index(True)] if any(mask) else "non_finite"
        if hit == "non_finite":
            return "non_finite", Violation("non_finite", t_final, "a state became non-finite")
        if hit == "thrust_reversal":
            return "thrust_reversed", Violation("thrust_reversal", t_final, "thrust direction u_3 > 0 of (57)-(59)")
        return "constraint_violated", Violation(hit, t_final, MARGIN_TEXT[hit])
    return kind, None


def to_result(
    raw: RawSolution,
    scenario: Scenario,
    controller: AbstractController,
    wall_time_s: float = float("nan"),
    compile_time_s: float = float("nan"),
) -> SimulationResult:
    """Host-side :class:`SimulationResult` from one (unbatched) raw solution."""
    status, violation = classify(raw, scenario)
    ts = np.asarray(raw.ts)
    t_final = float(raw.t_final)
    keep = np.isfinite(ts) & (ts <= t_final)
    ys = jax.tree_util.tree_map(lambda x: np.asarray(x)[keep], raw.ys)
    # what the controller measured (sampled-data sensing), aligned with ys; its last slot is the end state's
    measured = None if raw.measured is None else jax.tree_util.tree_map(np.asarray, raw.measured)
    seen = None if measured is None else jax.tree_util.tree_map(lambda x: x[: keep.size][keep], measured)
    ts = ts[keep]
    if not ts.size or t_final > ts[-1] + 1e-12:
        # append the end state (event time, or the last step of a failed run)
        ys = jax.tree_util.tree_map(
            lambda a, b: np.concatenate([a, np.asarray(b)[None]], axis=0), ys, raw.y_final
        )
        if seen is not None:
            seen = jax.tree_util.tree_map(lambda a, b: np.concatenate([a, b[-1:]], axis=0), seen, measured)
        ts = np.append(ts, t_final)
    finite_per_leaf = [
        np.all(np.isfinite(x), axis=tuple(range(1, x.ndim))) for x in jax.tree_util.tree_leaves(ys)
    ]
    finite = np.all(np.stack(finite_per_leaf), axis=0)
    if not finite.all():  # keep what was computed before the first non-finite state
        first_bad = int(np.argmin(finite))
        ts = ts[:first_bad]
        ys = jax.tree_util.tree_map(lambda x: x[:first_bad], ys)
        if seen is not None:
            seen = jax.tree_util.tree_map(lambda x: x[:first_bad], seen)
    signals = jax.tree_util.tree_map(
        np.asarray, _trajectory_outputs_jit(scenario, controller, jnp.asarray(ts), ys, seen)
    )
    if violation is not None and violation.constraint == "safety" and scenario.n_attackers > 1 and ts.size:
        who = int(np.argmin(signals["margin_safety_i"][-1]))  # the attacker whose margin closed
        violation = dataclasses.replace(violation, description=f"{violation.description} for attacker {who + 1}")
    return SimulationResult(
        scenario=scenario,
        controller=controller,
        t=ts,
        signals=signals,
        status=status,
        violation=violation,
        num_steps=int(raw.num_steps),
        num_accepted_steps=int(raw.num_accepted_steps),
        num_rejected_steps=int(raw.num_rejected_steps),
        wall_time_s=wall_time_s,
        compile_time_s=compile_time_s,
        raw=raw,
    )


_solve_jit = eqx.filter_jit(solve)
_trajectory_outputs_jit = eqx.filter_jit(trajectory_outputs)


def simulate(
    scenario: Scenario,
    controller: AbstractController,
    *,
    check: bool = True,
) -> SimulationResult:
    """Run one closed loop.

    Checks feasibility at t = 0 first (raising
    :class:`~quadguard.scenario.spec.InfeasibleScenarioError` with the numbers), then
    compiles (timed separately), integrates and evaluates every output signal.
    """
    if check:
        check_feasible(scenario)
        controller.check_initial(scenario)
    t0 = time.perf_counter()
    compiled = _solve_jit.lower(scenario, controller).compile()
    compile_time = time.perf_counter() - t0
    t0 = time.perf_counter()
    raw = compiled(scenario, controller)
    jax.block_until_ready(raw)
    wall = time.perf_counter() - t0
    return to_result(raw, scenario, controller, wall_time_s=wall, compile_time_s=compile_time)


def enable_compilation_cache() -> None:
    """JAX's persistent compilation cache, so a second run in a fresh process skips
    most of the compile. Location: ``$QUADGUARD_CACHE_DIR`` or ``~/.cache/quadguard/jax``;
    ``QUADGUARD_CACHE_DIR=off`` leaves it off (every process compiles afresh). The test
    suite runs with it off: in one long process that compiles some hundred closed loops,
    jaxlib 0.10.2 twice died with a segmentation fault inside the cache write
    (``compilation_cache.put_executable_and_time``), with a fresh cache folder too."""
    cache = os.environ.get("QUADGUARD_CACHE_DIR") or str(Path.home() / ".cache" / "quadguard" / "jax")
    if cache.strip().lower() in {"off", "none", "0"}:
        return
    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
