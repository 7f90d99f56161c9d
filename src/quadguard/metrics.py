"""Summary metrics of a run (``summary.json``) and constraint-violation intervals."""

from __future__ import annotations

import math
from typing import Any

import equinox as eqx
import jax
import numpy as np

from quadguard.control.barrier import admissible_margin, critical_point
from quadguard.simulate import MARGIN_NAMES, MARGIN_TEXT, SimulationResult


def violation_intervals(t: np.ndarray, margin: np.ndarray) -> list[dict[str, float]]:
    """Maximal intervals of the saved grid where ``margin < 0``, with their depth
    (the most negative margin) and duration (between the first and last saved
    violating samples, plus one sample spacing)."""
    bad = margin < 0
    out = []
    if not bad.any():
        return out
    idx = np.flatnonzero(np.diff(np.concatenate([[0], bad.astype(int), [0]])))
    dt = float(np.median(np.diff(t))) if t.size > 1 else 0.0
    for start, stop in zip(idx[::2], idx[1::2]):
        seg = slice(start, stop)
        out.append(
            {
                "t_start": float(t[start]),
                "t_end": float(t[stop - 1]),
                "duration_s": float(t[stop - 1] - t[start] + dt),
                "depth": float(margin[seg].min()),
            }
        )
    return out


def saturation(result: SimulationResult) -> dict[str, Any]:
    """Actuator saturation over the saved grid: for the thrust and for each torque axis,
    the limit, the time the command lay outside it (saved samples times their
    spacing), the peak demanded and the peak delivered."""
    S, t = result.signals, result.t
    plant = result.scenario.plant
    dt = float(np.median(np.diff(t))) if t.size > 1 else 0.0
    F, F_del = S["F"], S["F_delivered"]
    F_max = float(plant.F_max)
    out: dict[str, Any] = {
        "thrust": {
            "limit": _f(F_max),
            "time_saturated_s": float(np.count_nonzero(F != F_del) * dt),
            "peak_demanded": _f(F.max()),
            "peak_delivered": _f(F_del.max()),
            "min_demanded": _f(F.min()),
        }
    }
    if plant.rotors is not None:
        # with a rotor model the delivered wrench also lags the command: saturation is
        # a rotor command outside [0, T_max], and F_max, tau_max are not used
        out["thrust"]["limit"] = None
        out["thrust"]["time_saturated_s"] = None
        out["rotors"] = {
            "layout": plant.rotors.layout,
            "mixer": plant.rotors.mixer,
            "T_max": _f(float(plant.rotors.T_max)),
            "time_constant_s": _f(float(plant.rotors.time_constant)),
            "time_saturated_s": float(np.count_nonzero(S["rotor_saturated"] > 0) * dt),
            "peak_rotor_thrust": _f(S["rotor_thrust"].max()),
            "min_rotor_thrust": _f(S["rotor_thrust"].min()),
        }
    tau, tau_del = np.abs(S["tau"]), np.abs(S["tau_delivered"])
    limits = np.broadcast_to(np.asarray(plant.tau_max, dtype=float), (3,))
    out["torque"] = {
        axis: {
            "limit": None if plant.rotors is not None else _f(limits[i]),
            "time_saturated_s": None
            if plant.rotors is not None
            else float(np.count_nonzero(tau[:, i] != tau_del[:, i]) * dt),
            "peak_demanded": _f(tau[:, i].max()),
            "peak_delivered": _f(tau_del[:, i].max()),
        }
        for i, axis in enumerate(("roll", "pitch", "yaw"))
    }
    return out


@eqx.filter_jit
def _room_along(mission, s, p_a, r_max: float):
    """:func:`quadguard.control.barrier.admissible_margin` at each ``(s, p_a)`` sample (one
    compilation per mission structure and r_max, reused across runs)."""
    return jax.vmap(lambda s_, pa_: admissible_margin(mission, s_, pa_, r_max=r_max))(s, p_a)


def admissible_room(result: SimulationResult) -> dict[str, Any]:
    """The room the constraints leave along the run, whatever the vehicle does
    (:func:`quadguard.control.barrier.admissible_margin` at each saved ``(s, p_a)``): its minimum,
    when, and the first time it was negative (no admissible position: the scenario asks
    the impossible there, for any controller)."""
    import jax.numpy as jnp

    S, t = result.signals, result.t
    r_max = float(min(50.0, np.nanmax(S["Omega_H"]) + 1.0))
    room = np.asarray(_room_along(result.scenario.mission, jnp.asarray(S["s"]), jnp.asarray(S["p_a"]), r_max))
    i = int(np.nanargmin(room))
    negative = np.flatnonzero(room < 0)
    return {
        "min_margin": _f(room[i]),
        "t_min_margin": float(t[i]),
        "first_infeasible_t": float(t[negative[0]]) if negative.size else None,
    }


def diagnosis(result: SimulationResult) -> dict[str, Any] | None:
    """For a run that ended early: what the signals say about why (``None`` otherwise).

    * ``first_thrust_reversal_t``: the first saved time with ``u_3 <= 0``, where the
      extraction (57)-(59) is undefined and the thrust direction turns over;
    * ``first_thrust_saturation_t``: the first saved time the demanded thrust exceeds F_max;
    * ``H_p_norm_max`` (1/s) and ``G_2_norm_there``: for the composite barrier, the largest
      Jacobian of the stabilising function before the thrust turned over, and the barrier
      gradient at that sample; a large H_p with a small G_2 marks a critical point of V_p
      (docs/zoo.md);
    * ``critical_point``: at that sample, :func:`quadguard.control.barrier.critical_point`:
      ``V_p``, ``balance`` (how far the tracking and safety pulls cancel, 0 = exactly),
      the Hessian's eigenvalues, ``alignment`` (cos of the angle between p_d - p and
      p_a - p) and ``kind``: ``"local minimum"`` (all eigenvalues positive, the pulls
      cancelling, Step 1's decrease out of reach of any velocity), ``"saddle"``, or
      ``None`` where the pulls do not cancel (``balance`` >= 0.25);
    * ``tube_given_up``: under D7, when the tracking row first yielded to the safety row
      (``tracking_slack`` > 0) in the episode that ran into the stop, and the largest
      slack (m/s), or ``None`` where it never yielded;
    * ``admissible_room_at_end``: the room the constraints left at the last saved time.
    """
    if result.status == "completed":
        return None
    S, t = result.signals, result.t

    def first(mask):
        idx = np.flatnonzero(mask)
        return float(t[idx[0]]) if idx.size else None

    out: dict[str, Any] = {
        "first_thrust_reversal_t": first(S["ctrl_u3"] <= 0) if "ctrl_u3" in S else None,
        "first_thrust_saturation_t": first(S["F"] > float(result.scenario.plant.F_max)),
    }
    if "ctrl_H_p_norm" in S and t.size:
        # before the thrust turns over: the onset, not the divergence that follows it
        before = t < (out["first_thrust_reversal_t"] if out["first_thrust_reversal_t"] is not None else np.inf)
        before[0] = True
        Hp = np.where(np.isfinite(S["ctrl_H_p_norm"]) & before, S["ctrl_H_p_norm"], -np.inf)
        i = int(np.argmax(Hp))
        out["H_p_norm_max"] = _f(Hp[i])
        out["t_H_p_norm_max"] = float(t[i])
        out["G_2_norm_there"] = _f(S["ctrl_G_2_norm"][i])
        out["critical_point"] = _critical_point_at(result, i)
    if "ctrl_tracking_slack" in S and t.size:
        slack = np.nan_to_num(S["ctrl_tracking_slack"], nan=np.inf)
        yielding = slack > 0.0
        out["tube_given_up"] = None
        if yielding.any():
            last = np.flatnonzero(yielding)[-1]
            start = last
            while start > 0 and yielding[start - 1]:
                start -= 1
            finite = slack[start : last + 1][np.isfinite(slack[start : last + 1])]
            out["tube_given_up"] = {
                "from_t": float(t[start]),
                "to_t": float(t[last]),
                "max_slack": _f(finite.max()) if finite.size else None,
            }
    return out


def _critical_point_at(result: SimulationResult, i: int) -> dict[str, Any]:
    import jax.numpy as jnp

    S = result.signals
    cp = critical_point(result.scenario.mission, jnp.asarray(S["s"][i]), jnp.asarray(S["p"][i]), jnp.asarray(S["p_a"][i]))  # p_a[i]: (N, 3)
    eig = [float(x) for x in np.asarray(cp.hessian_eigenvalues)]
    balance = float(cp.balance)
    kind = None
    if balance < 0.25:
        kind = "local minimum" if min(eig) > 0 else "saddle"
    return {
        "V_p": _f(cp.V_p),
        "balance": _f(balance),
        "hessian_eigenvalues": [_f(x) for x in eig],
        "alignment": _f(cp.alignment),
        "kind": kind,
    }


def _finite_all(signals: dict[str, np.ndarray]) -> bool:
    return all(np.all(np.isfinite(v)) for v in signals.values())


def _f(x) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def summary(result: SimulationResult) -> dict[str, Any]:
    """The summary of ``quadguard run`` (see README, "Outputs")."""
    S, t = result.signals, result.t
    sc = result.scenario
    half = t >= 0.5 * t[-1]
    att_err = np.abs(S["Theta"] - S["Theta_d"])
    ctrl = result.controller
    out: dict[str, Any] = {
        "scenario": sc.name,
        "controller": ctrl.name,
        "variant": getattr(ctrl, "variant", "default"),
        "status": result.status,
        "message": result.message,
        "duration_s": float(t[-1]),
        "requested_duration_s": float(sc.duration),
        "finite": _finite_all(S),
        "min_safety_margin": _f(S["margin_safety"].min()),
        "min_upper_margin": _f(S["margin_upper"].min()),
        "min_lower_margin": _f(S["margin_lower"].min()),
        "min_d_a": _f(S["d_a"].min()),
        "t_min_d_a": float(t[np.argmin(S["d_a"].min(axis=1))]),
        "final_tracking_error": _f(S["d_e"][-1]),
        "final_speed_error": _f(abs(S["sdot"][-1] - S["v_d"][-1])),
        "final_thrust": _f(S["F"][-1]),
        "hover_thrust": float(sc.plant.m * sc.plant.g),
        "peak_thrust": _f(S["F"].max()),
        "peak_thrust_delivered": _f(S["F_delivered"].max()),
        "peak_torque": _f(np.abs(S["tau"]).max()),
        "saturation": saturation(result),
        "admissible_room": admissible_room(result),
        "diagnosis": diagnosis(result),
        "max_attitude_error_last_half": _f(att_err[half].max()),
        "max_attitude_error_last_half_per_axis": [_f(x) for x in att_err[half].max(axis=0)],
        "path_progress": _f(S["s"][-1]),
        "violation": None,
        "violation_intervals": {
            k: violation_intervals(t, S[f"margin_{k}"]) for k in MARGIN_NAMES
        },
        "wall_time_s": result.wall_time_s,
        "compile_time_s": result.compile_time_s,
        "solver": {
            "name": sc.solver.solver,
            "rtol": sc.solver.rtol,
            "atol": sc.solver.atol,
            "dtmin": sc.solver.dtmin,
            "max_steps": sc.solver.max_steps,
            "num_steps": result.num_steps,
            "num_accepted_steps": result.num_accepted_steps,
            "num_rejected_steps": result.num_rejected_steps,
        },
        # continuous-time control (rate_hz null), or sampled-data with its output held
        "control": {"rate_hz": sc.control.rate_hz, "substeps": sc.control.substeps if sc.control.rate_hz else None},
    }
    # each attacker's own figures (d_a,i - Omega_a,i, closest approach)
    out["attackers"] = [
        {
            "min_safety_margin": _f(S["margin_safety_i"][:, i].min()),
            "min_d_a": _f(S["d_a"][:, i].min()),
            "t_min_d_a": float(t[np.argmin(S["d_a"][:, i])]),
        }
        for i in range(S["d_a"].shape[1])
    ]
    if "ctrl_u3" in S:
        out["min_u3"] = _f(S["ctrl_u3"].min())
    if result.violation is not None:
        out["violation"] = {
            "constraint": result.violation.constraint,
            "description": result.violation.description,
            "t": result.violation.t,
        }
    if "obstacle_clearance" in S:
        out["min_obstacle_clearance"] = [_f(x) for x in S["obstacle_clearance"].min(axis=0)]
    return out


def control_effort(result: SimulationResult) -> dict[str, float]:
    """Integrals of |u|^2 (N^2 s) and |tau|^2 (N^2 m^2 s) over the run (trapezoid)."""
    t, S = result.t, result.signals
    return {
        "effort_u": float(np.trapezoid(np.sum(S["u"] ** 2, axis=-1), t)),
        "effort_tau": float(np.trapezoid(np.sum(S["tau"] ** 2, axis=-1), t)),
    }


__all__ = [
    "MARGIN_TEXT",
    "admissible_room",
    "control_effort",
    "diagnosis",
    "saturation",
    "summary",
    "violation_intervals",
]
