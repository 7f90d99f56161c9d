"""The CBF-QP safety filter M_3: its QP, its CBF row, its reports, its closed loop."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.optimize
from hypothesis import example, given, settings
from hypothesis import strategies as st

import quadguard  # noqa: F401  (x64)
from quadguard import scenarios
from quadguard.control import CBFQP, CONTROLLERS
from quadguard.control.cbf_qp import CBFQPState, project_box_halfspace
from quadguard.model.rigid_body import PlantState
from quadguard.errors import QuadguardError
from quadguard.simulate import simulate, solve

# --- the QP -------------------------------------------------------------------------------

_project = jax.jit(project_box_halfspace)

LO = np.array([-40.0, -40.0, 4.0])
HI = np.array([40.0, 40.0, 60.0])


def _ref_qp(u0, a, b, lo, hi):
    """An independent solver: SLSQP from scipy on the same QP."""
    cons = [{"type": "ineq", "fun": lambda u: b - a @ u, "jac": lambda u: -a}]
    x0 = np.clip(u0, lo, hi)
    res = scipy.optimize.minimize(
        lambda u: 0.5 * np.sum((u - u0) ** 2),
        x0,
        jac=lambda u: u - u0,
        bounds=list(zip(lo, hi)),
        constraints=cons,
        method="SLSQP",
        options={"ftol": 1e-14, "maxiter": 500},
    )
    return res


def test_inactive_constraint_returns_the_nominal_input_exactly():
    u0 = jnp.array([1.0, -2.0, 39.0])
    a = jnp.array([0.1, 0.2, -0.97])
    sol = _project(u0, a, 100.0, LO, HI)
    np.testing.assert_array_equal(np.asarray(sol.u), np.asarray(u0))
    assert float(sol.lam) == 0.0
    assert not bool(sol.cbf_active) and not bool(sol.bounds_active) and not bool(sol.infeasible)


def test_single_active_row_is_the_closed_form():
    u0 = np.array([1.0, -2.0, 30.0])
    a = np.array([0.3, -0.1, -0.9])
    a = a / np.linalg.norm(a)
    b = a @ u0 - 5.0  # violated by 5
    sol = _project(u0, a, b, LO, HI)
    expected = u0 - a * (a @ u0 - b) / (a @ a)
    np.testing.assert_allclose(np.asarray(sol.u), expected, atol=1e-12)
    assert bool(sol.cbf_active) and not bool(sol.bounds_active)
    assert abs(float(sol.residual)) < 1e-12


_vec = st.tuples(*[st.floats(-80.0, 80.0, allow_nan=False)] * 3)


@settings(max_examples=150, deadline=None)
@given(u0=_vec, a=_vec, b=st.floats(-150.0, 150.0), width=st.floats(1.0, 60.0))
@example(u0=(0.0, -3.0, 0.0), a=(0.0, -2.2250738585072014e-308, 1.0), b=0.0, width=1.0)  # a subnormal row entry gave NaN
def test_qp_solution_is_optimal_and_feasible_or_reported_infeasible(u0, a, b, width):
    u0, a = np.array(u0), np.array(a)
    if np.linalg.norm(a) < 1e-3:
        a = np.array([0.0, 0.0, -1.0])
    lo = np.array([-width, -width, 2.0])
    hi = np.array([width, width, 2.0 + width])
    sol = _project(u0, a, b, lo, hi)
    u = np.asarray(sol.u)
    min_box = np.sum(np.where(a > 0, a * lo, a * hi))
    # the fallback stays inside the thrust bounds either way
    assert np.all(u >= lo - 1e-12) and np.all(u <= hi + 1e-12)
    if min_box > b + 1e-9:
        assert bool(sol.infeasible)
        assert float(sol.residual) > 0.0  # the report: the CBF inequality is not met
        np.testing.assert_allclose(a @ u, min_box, rtol=1e-12, atol=1e-9)  # the documented fallback
        return
    if min_box < b - 1e-9:
        assert not bool(sol.infeasible)
    if bool(sol.infeasible):
        return  # within 1e-9 of the boundary of feasibility
    scale = 1.0 + np.abs(b) + np.linalg.norm(a) * np.linalg.norm(u)
    assert a @ u <= b + 1e-10 * scale  # the CBF inequality holds
    ref = _ref_qp(u0, a, b, lo, hi)
    ours = 0.5 * np.sum((u - u0) ** 2)
    theirs = 0.5 * np.sum((ref.x - u0) ** 2)
    ref_feasible = a @ ref.x <= b + 1e-7 * scale and np.all(ref.x >= lo - 1e-7) and np.all(ref.x <= hi + 1e-7)
    if ref.success and ref_feasible:
        assert ours <= theirs + 1e-6 * (1.0 + theirs)


def test_infeasible_qp_is_reported_not_silent():
    u0 = np.array([0.0, 0.0, 40.0])
    a = np.array([0.0, 0.0, -1.0])  # require u_3 >= 100 N, above the 60 N bound
    sol = _project(u0, a, -100.0, LO, HI)
    assert bool(sol.infeasible) and not bool(sol.cbf_active)
    np.testing.assert_allclose(np.asarray(sol.u), [0.0, 0.0, 60.0])  # the closest thrust in bounds
    assert float(sol.residual) == pytest.approx(40.0)


# --- the controller -------------------------------------------------------------------------


@pytest.fixture(scope="module")
def paper():
    return scenarios.paper(duration=2.0)


def _state(ctrl, scenario, *, s, sdot, p_a_hat, v_a_hat, a_a_hat):
    ic = scenario.initial
    return CBFQPState(
        s=jnp.asarray(s),
        sdot=jnp.asarray(sdot),
        p_a_hat=jnp.asarray(p_a_hat),
        v_a_hat=jnp.asarray(v_a_hat),
        a_a_hat=jnp.asarray(a_a_hat),
        attitude=ctrl.attitude.init(ic.Theta0, ic.rho_J_hat0, ic.mu_J_hat0),
    )


@eqx.filter_jit
def _call(ctrl, scenario, p, v, p_a, state):
    plant = PlantState(p=p, v=v, Theta=jnp.array([0.02, -0.03, 0.1]), omega=jnp.zeros(3))
    return ctrl(jnp.asarray(0.5), plant, p_a, state, scenario.knowledge)


def test_registered_and_runs_past_violations():
    assert CONTROLLERS["cbf_qp"] is CBFQP
    assert CBFQP.terminates_on_violation is False
    assert CBFQP.name == "cbf_qp"


def test_bad_gains_are_rejected_with_a_fix():
    with pytest.raises(QuadguardError, match="alpha_1 must be positive"):
        CBFQP(alpha_1=0.0)
    with pytest.raises(QuadguardError, match="min_thrust_ratio"):
        CBFQP(thrust_to_weight=1.0, min_thrust_ratio=0.9)


def test_filter_leaves_nominal_input_unchanged_when_constraint_far(paper):
    ctrl = CBFQP()
    p = jnp.array([0.3, -0.2, -0.5])
    p_a = jnp.array([30.0, 20.0, 25.0])  # d_a ~ 44 m, Omega_a < 2 m
    state = _state(ctrl, paper, s=1.0, sdot=1.2, p_a_hat=p_a, v_a_hat=[0.3, 0.5, -1.2], a_a_hat=[0.0, 0.0, 0.0])
    out = _call(ctrl, paper, p, jnp.array([0.2, 0.1, -0.4]), p_a, state)
    np.testing.assert_array_equal(np.asarray(out.u), np.asarray(out.signals["u_nom"]))
    assert float(out.signals["qp_active"]) == 0.0
    assert float(out.signals["qp_infeasible"]) == 0.0
    assert float(out.signals["cbf_residual"]) < 0.0


def _hddot_by_hand(scenario, ctrl, s, sdot, p, v, p_a, v_a, a_a, u):
    """h'' of h = |p - p_a| - Omega_a(s) for the paper's Omega_a = 2 - exp(-0.1 s),
    written out (independent of the controller's jax.jvp)."""
    m, g = float(scenario.plant.m), float(scenario.plant.g)
    E = p - p_a
    d = np.linalg.norm(E)
    e = E / d
    w = v - v_a
    pddot = g * np.array([0.0, 0.0, 1.0]) - u / m
    d_a = d
    v_d = 1.5 - np.exp(-0.5 * s) + 2.0 / d_a
    sddot = -float(scenario.design.position.K_s) * (sdot - v_d)
    dOm, ddOm = 0.1 * np.exp(-0.1 * s), -0.01 * np.exp(-0.1 * s)
    h = d - (2.0 - np.exp(-0.1 * s))
    hdot = e @ w - dOm * sdot
    hddot = e @ (pddot - a_a) + (w @ w - (e @ w) ** 2) / d - ddOm * sdot**2 - dOm * sddot
    return h, hdot, hddot


@settings(max_examples=60, deadline=None)
@given(
    direction=st.tuples(*[st.floats(-1.0, 1.0)] * 3),
    gap=st.floats(0.05, 6.0),
    v=st.tuples(*[st.floats(-3.0, 3.0)] * 3),
    v_a=st.tuples(*[st.floats(-4.0, 4.0)] * 3),
    a_a=st.tuples(*[st.floats(-3.0, 3.0)] * 3),
    s=st.floats(0.0, 30.0),
    sdot=st.floats(0.3, 3.0),
)
def test_output_satisfies_the_cbf_inequality_whenever_feasible(paper, direction, gap, v, v_a, a_a, s, sdot):
    ctrl = CBFQP()
    direction = np.array(direction)
    if np.linalg.norm(direction) < 1e-2:
        direction = np.array([0.0, 0.0, -1.0])
    direction /= np.linalg.norm(direction)
    Om = 2.0 - np.exp(-0.1 * s)
    p = np.array([2.0, 1.0, -3.0])
    p_a = p - (Om + gap) * direction
    v, v_a, a_a = np.array(v), np.array(v_a), np.array(a_a)
    state = _state(ctrl, paper, s=s, sdot=sdot, p_a_hat=p_a, v_a_hat=v_a, a_a_hat=a_a)
    out = _call(ctrl, paper, jnp.asarray(p), jnp.asarray(v), jnp.asarray(p_a), state)
    u = np.asarray(out.u)
    h, hdot, hddot = _hddot_by_hand(paper, ctrl, s, sdot, p, v, p_a, v_a, a_a, u)
    assert float(out.signals["h"]) == pytest.approx(h, abs=1e-12)
    assert float(out.signals["hdot"]) == pytest.approx(hdot, abs=1e-10)
    condition = hddot + (ctrl.alpha_1 + ctrl.alpha_2) * hdot + ctrl.alpha_1 * ctrl.alpha_2 * h
    if float(out.signals["qp_infeasible"]) == 0.0:
        assert condition >= -1e-9
    else:
        assert condition < 0.0 and float(out.signals["cbf_residual"]) > 0.0
    # thrust bounds hold in either case
    lo, hi = ctrl.thrust_box(paper.plant.m, paper.plant.g)
    assert np.all(u >= np.asarray(lo) - 1e-12) and np.all(u <= np.asarray(hi) + 1e-12)


def test_controller_reports_infeasibility(paper):
    ctrl = CBFQP()
    p = jnp.array([0.0, 0.0, -2.0])
    p_a = p + jnp.array([0.0, 0.0, 2.0])  # attacker 2 m below, Omega_a(0) = 1: h = 1
    state = _state(ctrl, paper, s=0.0, sdot=1.0, p_a_hat=p_a, v_a_hat=[0.0, 0.0, -25.0], a_a_hat=[0.0, 0.0, 0.0])
    out = _call(ctrl, paper, p, jnp.zeros(3), p_a, state)
    assert float(out.signals["qp_infeasible"]) == 1.0
    assert float(out.signals["cbf_residual"]) > 0.0
    lo, hi = ctrl.thrust_box(paper.plant.m, paper.plant.g)
    # the documented fallback: full vertical thrust (the box point minimising e_a^T u)
    assert float(out.u[2]) == pytest.approx(float(hi[2]))


# --- closed loop ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def short_run(paper):
    return simulate(paper, CBFQP())


def test_short_closed_loop_runs_and_the_observer_converges(short_run, paper):
    r = short_run
    assert r.status == "completed" and r.t[-1] == pytest.approx(2.0)
    S = r.signals
    for key in ("ctrl_h", "ctrl_psi1", "ctrl_qp_active", "ctrl_qp_infeasible", "ctrl_u3", "ctrl_cbf_residual"):
        assert key in S and np.all(np.isfinite(S[key]))
    np.testing.assert_allclose(S["ctrl_h"], S["margin_safety"], atol=1e-12)
    # the attacker velocity estimated from positions matches the true law by t = 2 s
    v_a_true = np.asarray(paper.attacker.law(jnp.asarray(S["p"][-1] - S["p_a"][-1])))
    np.testing.assert_allclose(S["ctrl_v_a_hat"][-1], v_a_true, atol=2e-2)
    # s advances at v_d
    assert np.max(np.abs(S["sdot"][10:] - S["v_d"][10:])) < 0.05
    # the commanded thrust satisfies the CBF row on every saved sample (the QP stayed feasible)
    assert np.all(S["ctrl_qp_infeasible"] == 0.0)
    assert np.max(S["ctrl_cbf_residual"]) < 1e-9


def test_batches_under_vmap_like_m1(paper, short_run):
    sc2 = eqx.tree_at(lambda s: s.attacker.p_a0, paper, jnp.array([1.5, -0.5, 8.0]))
    arrays1, static = eqx.partition(paper, eqx.is_array)
    arrays2, _ = eqx.partition(sc2, eqx.is_array)
    batch = eqx.combine(jax.tree_util.tree_map(lambda x, y: jnp.stack([x, y]), arrays1, arrays2), static)
    ctrl = CBFQP()
    raw = eqx.filter_jit(eqx.filter_vmap(solve, in_axes=(eqx.if_array(0), None)))(batch, ctrl)
    assert np.all(np.asarray(raw.t_final) == 2.0)
    assert np.all(np.isfinite(np.asarray(raw.y_final.plant.p)))
    # element 0 is the unbatched run, to the integration tolerance
    np.testing.assert_allclose(
        np.asarray(raw.y_final.plant.p[0]), np.asarray(short_run.raw.y_final.plant.p), atol=1e-6
    )
    # element 1 saw a different attacker
    assert not np.allclose(np.asarray(raw.ys.p_a[0]), np.asarray(raw.ys.p_a[1]))
