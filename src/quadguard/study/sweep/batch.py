"""The batched computation of a sweep: many closed loops as one XLA program.

:func:`run_metrics` is one run reduced to its summary numbers - the same numbers
``quadguard run`` puts in ``summary.json`` (:func:`quadguard.metrics.summary`) and
the control effort (:func:`quadguard.metrics.control_effort`), computed on the same
points: the saved grid up to the end of the run, plus the end state when the run
stopped between grid points, cut before the first non-finite state (as
:func:`quadguard.simulate.to_result` does). Only these scalars leave the device, so a
run costs a few hundred bytes of results however long it is.

:func:`batched_metrics` vmaps it over the drawn parameter values: the base scenario
and the controller are closed over (static for the vmap), only the drawn values have
a batch axis, so one compilation serves every chunk of the same size.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from quadguard.control.barrier import geometry
from quadguard.control.base import AbstractController
from quadguard.scenario.spec import Scenario
from quadguard.simulate import MARGIN_NAMES, all_finite, outputs, solve
from quadguard.study.sweep.params import VarySpec, apply_all, with_run_noise

#: metric name -> meaning (the columns of runs.parquet after the drawn parameters)
METRICS = {
    "duration_s": "simulated time reached, s",
    "min_safety_margin": "min over the run of d_a - Omega_a(s), m (eq 8)",
    "min_upper_margin": "min of Omega_H(s, d_a) - d_e, m (eq 10)",
    "min_lower_margin": "min of d_e - eps, m (eq 11)",
    "min_bound_margin": "min of Omega_H - 2 eps, m (barrier domain)",
    "final_safety_margin": "d_a - Omega_a at the end of the run, m",
    "final_upper_margin": "Omega_H - d_e at the end of the run, m",
    "final_lower_margin": "d_e - eps at the end of the run, m",
    "final_bound_margin": "Omega_H - 2 eps at the end of the run, m",
    "min_d_a": "min distance to the attacker, m",
    "t_min_d_a": "time of min d_a, s",
    "final_tracking_error": "d_e at the end of the run, m",
    "final_speed_error": "|sdot - v_d| at the end of the run",
    "final_thrust": "F at the end of the run, N",
    "peak_thrust": "max F, N",
    "peak_torque": "max |tau_i|, N m",
    "max_attitude_error_last_half": "max |Theta - Theta_d| over the second half of the run, rad",
    "path_progress": "s at the end of the run",
    "effort_u": "integral of |u|^2 dt, N^2 s",
    "effort_tau": "integral of |tau|^2 dt, N^2 m^2 s",
    "num_steps": "solver steps",
    "num_accepted_steps": "accepted solver steps",
    "num_rejected_steps": "rejected solver steps",
    "d0_a": "d_a at t = 0 (the nearest attacker's), m",
    "d0_e": "d_e at t = 0, m",
}


#: the series of :func:`reduce_solution` keep every 5th saved point (0.05 s on the default grid)
SERIES_STRIDE = 5
#: the columns of a chunk that hold each run's series (``series_d_a`` and
#: ``series_Omega_a`` flattened time-major, one value per attacker); runs.parquet leaves them out
SERIES_COLUMNS = ("series_t", "series_d_a", "series_Omega_a")


def initial_margins(scenario: Scenario, controller: AbstractController) -> dict[str, jax.Array]:
    """The t = 0 constraint figures of :func:`quadguard.scenario.spec.feasibility`, and
    the controller's own barriers at t = 0 (``initial_barrier_margins``, the check
    ``simulate`` makes with ``check_initial``), traceable (so a batch can flag infeasible
    draws instead of raising)."""
    ic, mission = scenario.initial, scenario.mission
    geo = geometry(mission, ic.s0, ic.p0, scenario.p_a0)
    feasible = (
        jnp.all(geo.d_a > geo.Omega_a)
        & (geo.d_e > mission.eps)
        & (geo.Omega_H > 2 * mission.eps)
        & (geo.d_e < geo.Omega_H)
    )
    own = controller.initial_barrier_margins(scenario)
    if own is not None:
        feasible = feasible & jnp.all(own > 0)
    return {"d0_a": jnp.min(geo.d_a), "d0_e": geo.d_e, "feasible": feasible}


def _trapezoid(y, t):
    return jnp.sum(0.5 * (y[1:] + y[:-1]) * (t[1:] - t[:-1]))


def point_metrics(scenario: Scenario, controller: AbstractController, t, y, measured=None) -> dict[str, jax.Array]:
    """The few per-instant numbers the summary needs (a subset of
    :func:`quadguard.simulate.outputs`), so a batch never holds every signal."""
    S = outputs(scenario, controller, t, y, measured, diagnostics=False)  # reads no diagnostic signal
    out = {
        **{f"margin_{k}": S[f"margin_{k}"] for k in MARGIN_NAMES},
        "d_a": jnp.min(S["d_a"]),  # the nearest attacker's
        "d_a_each": jnp.atleast_1d(S["d_a"]),  # every attacker's, for the series
        "Omega_a_each": jnp.atleast_1d(S["Omega_a"]),
        "d_e": S["d_e"],
        "speed_error": jnp.abs(S["sdot"] - S["v_d"]),
        "F": S["F"],
        "abs_tau_max": jnp.max(jnp.abs(S["tau"])),
        "u2": jnp.sum(S["u"] ** 2),
        "tau2": jnp.sum(S["tau"] ** 2),
        "att_err": jnp.abs(S["Theta"] - S["Theta_d"]),
        "s": S["s"],
    }
    if "ctrl_u3" in S:
        out["u3"] = S["ctrl_u3"]
    if "obstacle_clearance" in S:
        out["obstacle_clearance"] = S["obstacle_clearance"]
    return out


def reduce_solution(scenario: Scenario, controller: AbstractController, raw) -> dict[str, jax.Array]:
    """Summary metrics of one raw solution (see the module docstring).

    The per-instant numbers are evaluated with ``lax.map`` over the saved points, so
    the controller's intermediates exist for one instant at a time.
    """
    n = raw.ts.shape[0]
    ts = jnp.concatenate([raw.ts, raw.t_final[None]])
    on_grid = jnp.isfinite(raw.ts) & (raw.ts <= raw.t_final)
    last_grid = jnp.max(jnp.where(on_grid, raw.ts, -jnp.inf))
    append_final = ~jnp.any(on_grid) | (raw.t_final > last_grid + 1e-12)
    keep0 = jnp.concatenate([on_grid, append_final[None]])

    def at(t, y, m):
        return all_finite(y), point_metrics(scenario, controller, t, y, m)

    # what the controller measured under sampled-data sensing (None: the true state),
    # aligned with ys; its last slot is the end state's
    # the grid and the end state in one lax.map: one copy of the controller in the program
    m_all = jax.tree_util.tree_map(lambda x: jnp.concatenate([x[:n], x[-1:]]), raw.measured)
    ys_all = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b[None]]), raw.ys, raw.y_final)
    finite, P = jax.lax.map(lambda tym: at(*tym), (ts, ys_all, m_all))
    # kept points: the grid up to the end (+ the end state), cut at the first non-finite
    keep = keep0 & (jnp.cumsum(keep0 & ~finite) == 0)
    # move the kept points to the front, in order; the rest repeat the last kept one
    order = jnp.argsort(~keep, stable=True)
    count = jnp.sum(keep)
    last = jnp.maximum(count - 1, 0)
    idx = order[jnp.minimum(jnp.arange(n + 1), last)]
    ts_k = ts[idx]
    S = jax.tree_util.tree_map(lambda x: x[idx], P)
    t_end = ts_k[last]
    half = ts_k >= 0.5 * t_end
    nan = jnp.nan

    def at_end(x):
        return jnp.where(count > 0, x[last], nan)

    def lowest(x):
        return jnp.where(count > 0, jnp.min(x, axis=0), nan)

    def highest(x):
        return jnp.where(count > 0, jnp.max(x, axis=0), nan)

    out = {
        "duration_s": jnp.where(count > 0, t_end, nan),
        **{f"min_{k}_margin": lowest(S[f"margin_{k}"]) for k in MARGIN_NAMES},
        **{f"final_{k}_margin": at_end(S[f"margin_{k}"]) for k in MARGIN_NAMES},
        "min_d_a": lowest(S["d_a"]),
        "t_min_d_a": ts_k[jnp.argmin(S["d_a"])],
        "final_tracking_error": at_end(S["d_e"]),
        "final_speed_error": at_end(S["speed_error"]),
        "final_thrust": at_end(S["F"]),
        "peak_thrust": highest(S["F"]),
        "peak_torque": highest(S["abs_tau_max"]),
        "max_attitude_error_last_half": jnp.max(jnp.where(half[:, None], S["att_err"], -jnp.inf)),
        "path_progress": at_end(S["s"]),
        "effort_u": _trapezoid(S["u2"], ts_k),
        "effort_tau": _trapezoid(S["tau2"], ts_k),
        "num_steps": raw.num_steps,
        "num_accepted_steps": raw.num_accepted_steps,
        "num_rejected_steps": raw.num_rejected_steps,
        "result_code": raw.result,
        "event_mask": jnp.stack([jnp.asarray(m) for m in raw.event_mask]),
        "t_final": raw.t_final,
    }
    # every SERIES_STRIDE-th kept point and the end: the worst-runs figure's d_a(t) and
    # Omega_a(t), so the report draws it without simulating those runs again
    sidx = jnp.minimum(jnp.arange(n // SERIES_STRIDE + 2) * SERIES_STRIDE, last)
    out["series_t"] = jnp.where(count > 0, ts_k[sidx], nan)
    out["series_d_a"] = jnp.where(count > 0, S["d_a_each"][sidx], nan)
    out["series_Omega_a"] = jnp.where(count > 0, S["Omega_a_each"][sidx], nan)
    if "u3" in S:
        out["min_u3"] = lowest(S["u3"])
    if "obstacle_clearance" in S:
        out["min_obstacle_clearance"] = lowest(S["obstacle_clearance"])
    return out


def run_metrics(values, base: Scenario, controller: AbstractController, specs: tuple[VarySpec, ...], run_index=0):
    """One run: apply the drawn ``values`` to ``base`` (and its own sensor noise), integrate, reduce."""
    scenario = with_run_noise(apply_all(base, specs, values), run_index)
    raw = solve(scenario, controller)
    out = reduce_solution(scenario, controller, raw)
    out.update(initial_margins(scenario, controller))
    return out


def make_batch_fn(base: Scenario, controller: AbstractController, specs: tuple[VarySpec, ...]):
    """The jitted, vmapped :func:`run_metrics` of one sweep configuration.

    ``fn(run_index, values)``: ``run_index`` (shape ``(B,)``) fixes the batch size (a
    sweep with nothing varied still has one) and each run's sensor noise; ``values`` holds one array per spec
    with leading axis ``B``. The base scenario and the controller are closed over, so
    jit's cache serves every chunk of the same size with one compilation; keep the
    returned function (see :func:`quadguard.study.sweep.runner.batch_fn`) to reuse it.
    """

    def batch(run_index, values):
        return jax.vmap(lambda i, v: run_metrics(v, base, controller, specs, i))(run_index, values)

    return eqx.filter_jit(batch)


def batched_metrics(fn, run_index: np.ndarray, values: list[np.ndarray]) -> dict[str, np.ndarray]:
    """Call a :func:`make_batch_fn` function and bring the metrics to the host."""
    out = fn(jnp.asarray(run_index), [jnp.asarray(v) for v in values])
    return jax.tree_util.tree_map(np.asarray, out)


__all__ = ["METRICS", "SERIES_COLUMNS", "SERIES_STRIDE", "batched_metrics", "make_batch_fn", "initial_margins", "point_metrics", "reduce_solution", "run_metrics"]
