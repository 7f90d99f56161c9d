"""The CBF-QP safety filter M_3: its QP solver (the dual active-set method and its
fallback), its HOCBF rows (one per attacker, upper, lower), its reports, its closed loop."""

from __future__ import annotations

import dataclasses
import itertools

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
from quadguard.control.cbf_qp import CBFQPState, project_box_halfspace, solve_thrust_qp
from quadguard.control.observer import AttackerObserver
from quadguard.control.qp import INFEASIBLE, OPTIMAL, project_halfspaces
from quadguard.model.rigid_body import PlantState
from quadguard.errors import QuadguardError
from quadguard.metrics import summary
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


# --- the filter's QP: every row and the box -------------------------------------------

_solve = jax.jit(solve_thrust_qp)
BOX_LO = np.array([-49.05, -49.05, 3.924])  # the paper vehicle's box (thrust_box of CBFQP())
BOX_HI = np.array([49.05, 49.05, 69.367])


def _random_problem(rng, R, offset=0.0):
    u0 = rng.normal(size=3) * 30.0 + np.array([0.0, 0.0, 39.0])
    A = rng.normal(size=(R, 3)) * rng.uniform(0.2, 3.0, size=(R, 1))
    b = rng.normal(size=R) * 30.0 + offset
    return u0, A, b


def _enumerate(u0, A, b, lo, hi):
    """An independent reference: every active set of at most 3 of the rows and bounds
    (in R^3 no more are independent), the feasible KKT point of least cost; None
    when no point of the box satisfies every row."""
    G = np.vstack([A, np.eye(3), -np.eye(3)])
    h = np.concatenate([b, hi, -lo])
    best = None
    for k in range(4):
        for S in itertools.combinations(range(G.shape[0]), k):
            GS = G[list(S)]
            if k and np.linalg.matrix_rank(GS) < k:
                continue
            lam = np.linalg.solve(GS @ GS.T, GS @ u0 - h[list(S)]) if k else np.zeros(0)
            if np.any(lam < -1e-9):
                continue
            u = u0 - GS.T @ lam if k else u0
            if np.all(G @ u - h <= 1e-9 * (1.0 + np.abs(h))):
                cost = np.sum((u - u0) ** 2)
                if best is None or cost < best[0]:
                    best = (cost, u)
    return None if best is None else best[1]


def _least_worst_violation(A, b, lo, hi):
    """min over the box of max_j (a_j^T u - b_j)/|a_j|, by scipy's LP solver."""
    An = A / np.linalg.norm(A, axis=1)[:, None]
    bn = b / np.linalg.norm(A, axis=1)
    res = scipy.optimize.linprog(
        c=[0.0, 0.0, 0.0, 1.0],
        A_ub=np.hstack([An, -np.ones((len(b), 1))]),
        b_ub=bn,
        bounds=[*zip(lo, hi), (None, None)],
        method="highs",
    )
    assert res.status == 0
    return res.x[3]


@pytest.mark.parametrize("R", [1, 2, 3, 4, 7])
def test_thrust_qp_meets_the_kkt_conditions_or_reports_infeasibility(R):
    """On random problems: a feasible QP's answer satisfies stationarity, primal and
    dual feasibility and complementary slackness (which characterise the unique
    minimiser), matches the active-set enumeration, and infeasibility is reported
    exactly when the enumeration finds no feasible point."""
    rng = np.random.default_rng(R)
    n_feasible = n_infeasible = 0
    for _ in range(60):
        u0, A, b = _random_problem(rng, R)
        sol = _solve(u0, A, b, BOX_LO, BOX_HI)
        ref = _enumerate(u0, A, b, BOX_LO, BOX_HI)
        u = np.asarray(sol.u)
        assert np.all(u >= BOX_LO) and np.all(u <= BOX_HI)  # the box holds either way
        assert bool(sol.infeasible) == (ref is None)
        if ref is None:
            n_infeasible += 1
            assert float(np.max(sol.residual)) > 0.0 and np.any(np.asarray(sol.violated))
            # the certificate: the rows (and bounds) it names have no common point in the box
            rows = np.asarray(sol.conflict)
            assert np.any(rows)
            assert _enumerate(u0, A[rows], b[rows], BOX_LO, BOX_HI) is None
            continue
        n_feasible += 1
        lam, lam_hi, lam_lo = (np.asarray(x) for x in (sol.lam, sol.lam_upper, sol.lam_lower))
        scale = 1.0 + np.abs(b) + np.linalg.norm(A, axis=1) * np.linalg.norm(u)
        row = A @ u - b
        np.testing.assert_allclose(u - u0 + A.T @ lam + lam_hi - lam_lo, 0.0, atol=1e-9)  # stationarity
        assert np.all(row <= 1e-10 * scale)  # every row holds
        assert np.all(lam >= 0.0) and np.all(lam_hi >= 0.0) and np.all(lam_lo >= 0.0)
        np.testing.assert_allclose(lam * row, 0.0, atol=1e-8)  # complementary slackness
        np.testing.assert_allclose(lam_hi * (u - BOX_HI), 0.0, atol=1e-8)
        np.testing.assert_allclose(lam_lo * (BOX_LO - u), 0.0, atol=1e-8)
        np.testing.assert_allclose(u, ref, atol=1e-9)
        assert not np.any(np.asarray(sol.violated)) and float(sol.worst) == 0.0
        assert int(sol.iterations) <= 12
    assert n_feasible >= 10 and (R == 1 or n_infeasible >= 5)


def test_thrust_qp_leaves_a_feasible_nominal_input_bit_for_bit():
    rng = np.random.default_rng(7)
    u0 = np.array([1.0, -2.0, 39.0])
    A = rng.normal(size=(5, 3))
    b = A @ u0 + rng.uniform(0.5, 3.0, size=5)  # every row holds with room
    sol = _solve(u0, A, b, BOX_LO, BOX_HI)
    np.testing.assert_array_equal(np.asarray(sol.u), u0)
    assert not np.any(np.asarray(sol.active)) and not bool(sol.bounds_active) and int(sol.iterations) == 1


@settings(max_examples=150, deadline=None)
@given(u0=_vec, a=_vec, b=st.floats(-150.0, 150.0), width=st.floats(1.0, 60.0))
# found by the CI run: a row within 1.2e-7 of the span of two box faces, infeasible over
# the box; the normal equations (condition number squared, 1e14) called it feasible
@example(u0=(0.0, 0.0, 2.0), a=(0.25, 1.192092896e-07, 1.0), b=0.0, width=1.0)
def test_one_row_agrees_with_the_closed_form(u0, a, b, width):
    """With one row the QP is project_box_halfspace's: the same minimiser when feasible,
    the same fallback (the box point minimising a^T u, closest to u0) when not."""
    u0, a = np.array(u0), np.array(a)
    if np.linalg.norm(a) < 1e-3:
        a = np.array([0.0, 0.0, -1.0])
    lo = np.array([-width, -width, 2.0])
    hi = np.array([width, width, 2.0 + width])
    ours = _solve(u0, a[None, :], np.array([b]), lo, hi)
    ref = _project(u0, a, b, lo, hi)
    assert bool(ours.infeasible) == bool(ref.infeasible) or abs(float(ref.residual)) < 1e-9 * (1.0 + abs(b))
    if bool(ref.infeasible) and bool(ours.infeasible):
        # the least violation is the closed form's (the box point minimising a^T u, closest
        # to u0), to the fallback's weight w: t - t* <= |u* - u0|^2 / (2 w t*)
        na = np.linalg.norm(a)
        t_ours, t_ref = float(ours.residual[0]) / na, float(ref.residual) / na
        bound = np.sum((np.asarray(ref.u) - u0) ** 2) / (2.0 * 1e6 * t_ref)
        assert -1e-12 * (1.0 + abs(b)) <= t_ours - t_ref <= bound + 1e-12 * (1.0 + abs(b))
        assert float(ours.worst) == pytest.approx(t_ours, rel=1e-9, abs=1e-12)
        assert bool(ours.violated[0])
    elif not bool(ref.infeasible) and not bool(ours.infeasible):
        np.testing.assert_allclose(np.asarray(ours.u), np.asarray(ref.u), atol=1e-10 * (1.0 + np.abs(u0).max()))
        assert float(ours.lam[0]) == pytest.approx(float(ref.lam) , rel=1e-8, abs=1e-10)


@pytest.mark.parametrize("R", [2, 3, 5])
def test_infeasible_fallback_minimises_the_worst_violation(R):
    """Infeasible random problems: the fallback's worst violation is the least any box
    point achieves (scipy's LP), and u is within the box; each violated row is violated
    by at most that much."""
    rng = np.random.default_rng(100 + R)
    checked = 0
    for _ in range(200):
        u0, A, b = _random_problem(rng, R, offset=-40.0)
        sol = _solve(u0, A, b, BOX_LO, BOX_HI)
        if not bool(sol.infeasible):
            continue
        checked += 1
        t_star = _least_worst_violation(A, b, BOX_LO, BOX_HI)
        assert t_star > 0.0
        norms = np.linalg.norm(A, axis=1)
        worst = np.max((A @ np.asarray(sol.u) - b) / norms)
        assert worst == pytest.approx(t_star, rel=1e-6, abs=1e-6)
        assert float(sol.worst) == pytest.approx(worst, rel=1e-6, abs=1e-6)
        violated = np.asarray(sol.violated)
        np.testing.assert_array_equal(violated, (A @ np.asarray(sol.u) - b) > 1e-12 * (np.abs(b) + norms * np.linalg.norm(np.asarray(sol.u))))
        if checked >= 25:
            break
    assert checked >= 10


def test_constructed_infeasible_case_names_the_rows():
    """u_3 >= 50 and u_3 <= 20 cannot both hold; a third row holds with room. The
    fallback splits the difference (each of the two is violated by 15 N), the third
    row is left satisfied, and the report names rows 0 and 1."""
    A = np.array([[0.0, 0.0, -1.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    b = np.array([-50.0, 20.0, 30.0])
    sol = _solve(np.array([2.0, -1.0, 39.0]), A, b, BOX_LO, BOX_HI)
    assert bool(sol.infeasible)
    np.testing.assert_array_equal(np.asarray(sol.violated), [True, True, False])
    np.testing.assert_array_equal(np.asarray(sol.conflict), [True, True, False])
    assert not bool(sol.bounds_conflict)
    np.testing.assert_allclose(np.asarray(sol.u), [2.0, -1.0, 35.0], atol=1e-9)
    assert float(sol.worst) == pytest.approx(15.0, rel=1e-9)
    assert float(np.max(sol.residual)) == pytest.approx(15.0, rel=1e-9)
    # the hard solver's certificate: the two rows that exclude each other
    G = np.vstack([A, np.eye(3), -np.eye(3)])
    h = np.concatenate([b, BOX_HI, -BOX_LO])
    hard = project_halfspaces(np.array([2.0, -1.0, 39.0]), G, h)
    assert int(hard.status) == INFEASIBLE
    np.testing.assert_array_equal(np.asarray(hard.conflict)[:3], [True, True, False])
    # a row no box point satisfies by itself: u_3 >= 100 against u_3 <= 69.4
    sol = _solve(np.array([0.0, 0.0, 40.0]), A[:1], np.array([-100.0]), BOX_LO, BOX_HI)
    assert bool(sol.infeasible) and float(sol.u[2]) == pytest.approx(BOX_HI[2])
    assert float(sol.residual[0]) == pytest.approx(100.0 - BOX_HI[2])
    assert bool(sol.conflict[0]) and bool(sol.bounds_conflict)  # the row against u_3 <= hi_3


def test_project_halfspaces_batches_and_jits_like_one_call():
    rng = np.random.default_rng(11)
    problems = [_random_problem(rng, 4) for _ in range(16)]
    U0, A, B = (jnp.asarray(np.stack(x)) for x in zip(*problems))
    batch = jax.jit(jax.vmap(solve_thrust_qp, in_axes=(0, 0, 0, None, None)))(U0, A, B, BOX_LO, BOX_HI)
    for i in range(len(problems)):
        one = _solve(U0[i], A[i], B[i], BOX_LO, BOX_HI)
        np.testing.assert_allclose(np.asarray(batch.u[i]), np.asarray(one.u), atol=1e-12)
        assert bool(batch.infeasible[i]) == bool(one.infeasible)
        assert int(batch.iterations[i]) == int(one.iterations)  # a finished lane takes no more steps
    assert 0 < int(np.sum(np.asarray(batch.infeasible))) < len(problems)  # both kinds in the batch


def test_cost_is_linear_in_the_number_of_rows():
    """Many rows far from binding: one pass and no step; the steps grow with the rows
    that bind, not with the rows there are."""
    rng = np.random.default_rng(5)
    u0 = np.array([1.0, 2.0, 30.0])
    for R in (3, 30, 300):
        A = rng.normal(size=(R, 3))
        b = A @ u0 + 10.0
        b[0] = A[0] @ u0 - 1.0  # one row binds
        sol = _solve(u0, A, b, BOX_LO, BOX_HI)
        assert not bool(sol.infeasible) and int(sol.iterations) == 2
        assert float(sol.residual[0]) == pytest.approx(0.0, abs=1e-10)


def test_zero_and_nan_rows_end_the_solver():
    # a zero row 0 <= b: holds for b >= 0, is infeasible by itself for b < 0
    A = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    sol = _solve(np.array([0.0, 0.0, 30.0]), A, np.array([1.0, 20.0]), BOX_LO, BOX_HI)
    assert not bool(sol.infeasible) and float(sol.u[2]) == pytest.approx(20.0)
    sol = _solve(np.array([0.0, 0.0, 30.0]), A, np.array([-1.0, 20.0]), BOX_LO, BOX_HI)
    assert bool(sol.infeasible) and bool(sol.violated[0])
    hard = project_halfspaces(jnp.zeros(3), jnp.eye(3), jnp.array([jnp.nan, 1.0, 1.0]))
    assert int(hard.status) == INFEASIBLE  # not a loop without end
    ok = project_halfspaces(jnp.zeros(3), jnp.eye(3), jnp.array([-1.0, 1.0, 1.0]))
    assert int(ok.status) == OPTIMAL and float(ok.x[0]) == -1.0


# --- the controller -------------------------------------------------------------------------


@pytest.fixture(scope="module")
def paper():
    return scenarios.paper(duration=2.0)


def _two_attackers(sc, second=(4.0, 3.0, -2.0)):
    a0 = sc.attackers[0]
    return dataclasses.replace(sc, attackers=(a0, dataclasses.replace(a0, p_a0=jnp.asarray(second))))


def _state(ctrl, scenario, *, s, sdot, p_a_hat, v_a_hat, a_a_hat):
    ic = scenario.initial
    as_rows = lambda x: jnp.reshape(jnp.asarray(x, dtype=jnp.float64), (-1, 3))  # noqa: E731
    return CBFQPState(
        s=jnp.asarray(s),
        sdot=jnp.asarray(sdot),
        p_a_hat=as_rows(p_a_hat),
        v_a_hat=as_rows(v_a_hat),
        a_a_hat=as_rows(a_a_hat),
        attitude=ctrl.attitude.init(ic.Theta0, ic.rho_J_hat0, ic.mu_J_hat0),
    )


@eqx.filter_jit
def _call(ctrl, scenario, p, v, p_a, state):
    plant = PlantState(p=p, v=v, Theta=jnp.array([0.02, -0.03, 0.1]), omega=jnp.zeros(3))
    return ctrl(jnp.asarray(0.5), plant, jnp.reshape(p_a, (-1, 3)), state, scenario.knowledge)


def test_registered_and_runs_past_violations():
    assert CONTROLLERS["cbf_qp"] is CBFQP
    assert CBFQP.terminates_on_violation is False
    assert CBFQP.name == "cbf_qp"


def test_bad_gains_are_rejected_with_a_fix():
    with pytest.raises(QuadguardError, match="alpha_1 must be positive"):
        CBFQP(alpha_1=0.0)
    with pytest.raises(QuadguardError, match="min_thrust_ratio"):
        CBFQP(thrust_to_weight=1.0, min_thrust_ratio=0.9)
    with pytest.raises(QuadguardError, match="fallback_weight must be positive"):
        CBFQP(fallback_weight=0.0)
    with pytest.raises(QuadguardError, match="disturbance_bound must be >= 0"):
        CBFQP(disturbance_bound=-0.1)
    assert CBFQP().variant == "default" and CBFQP(disturbance_bound=0.0).variant == "nominal"
    assert CBFQP(disturbance_bound=0.3).variant == "custom"


def test_filter_leaves_nominal_input_unchanged_when_constraints_far(paper):
    ctrl = CBFQP()
    s = 1.0
    p_a = jnp.array([30.0, 20.0, 25.0])  # d_a ~ 44 m, Omega_a < 2 m
    d_a = jnp.linalg.norm(jnp.array([0.3, -0.2, -0.5]) - p_a)
    p = paper.mission.path(jnp.asarray(s), d_a[None]) + jnp.array([0.8, -0.6, 0.5])  # d_e ~ 1.1 m: eps < d_e < Omega_H
    sdot = paper.mission.speed(jnp.asarray(s), d_a[None])  # s at its speed: the path does not brake
    state = _state(ctrl, paper, s=s, sdot=sdot, p_a_hat=p_a, v_a_hat=[0.3, 0.5, -1.2], a_a_hat=[0.0, 0.0, 0.0])
    out = _call(ctrl, paper, p, jnp.array([0.2, 0.1, -0.4]), p_a, state)
    np.testing.assert_array_equal(np.asarray(out.u), np.asarray(out.signals["u_nom"]))
    assert float(out.signals["qp_active"]) == 0.0
    assert float(out.signals["qp_infeasible"]) == 0.0
    assert float(out.signals["cbf_residual"]) < 0.0
    assert out.signals["h_rows"].shape == (3,) and np.all(np.asarray(out.signals["h_rows"]) > 0.0)
    np.testing.assert_array_equal(np.asarray(out.signals["qp_rows_violated"]), [0.0, 0.0, 0.0])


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


def _rows_by_differences(scenario, ctrl, s, sdot, p, v, p_a, v_a, a_a, u, step=1e-3, d=np.zeros(3)):
    """(h, h', h'') of every row along the quadratic motion with the commanded u (and an
    unmodelled acceleration d), by central differences of the barrier values alone (no
    jvp): an independent check of the rows' derivatives, of the performance rows' especially."""
    kn = scenario.knowledge
    m, g = float(kn.m), float(kn.g)
    v_d = float(kn.mission.speed(jnp.asarray(s), jnp.linalg.norm(p - p_a, axis=-1)))
    sddot = -float(kn.design.position.K_s) * (sdot - v_d)
    pddot = g * np.array([0.0, 0.0, 1.0]) - u / m + d

    def h_at(tau):
        return np.asarray(
            CBFQP.barriers(
                kn,
                jnp.asarray(s + sdot * tau + 0.5 * sddot * tau**2),
                jnp.asarray(p + v * tau + 0.5 * pddot * tau**2),
                jnp.asarray(p_a + v_a * tau + 0.5 * a_a * tau**2),
            )
        )

    hm, h0, hp = h_at(-step), h_at(0.0), h_at(step)
    hm2, hp2 = h_at(-2 * step), h_at(2 * step)
    hdot = (8 * (hp - hm) - (hp2 - hm2)) / (12 * step)
    hddot = (-hp2 + 16 * hp - 30 * h0 + 16 * hm - hm2) / (12 * step**2)
    return h0, hdot, hddot


@settings(max_examples=40, deadline=None)
@given(
    direction=st.tuples(*[st.floats(-1.0, 1.0)] * 3),
    gap=st.floats(0.05, 6.0),
    offset=st.tuples(*[st.floats(-2.0, 2.0)] * 3),
    v=st.tuples(*[st.floats(-3.0, 3.0)] * 3),
    v_a=st.tuples(*[st.floats(-4.0, 4.0)] * 3),
    a_a=st.tuples(*[st.floats(-3.0, 3.0)] * 3),
    s=st.floats(0.0, 30.0),
    sdot=st.floats(0.3, 3.0),
)
def test_output_satisfies_every_hocbf_inequality_whenever_feasible(paper, direction, gap, offset, v, v_a, a_a, s, sdot):
    """The safety row against h'' written out by hand; every row (the performance rows
    too) against h'' by finite differences along the motion the command causes: each
    HOCBF inequality holds whenever the QP is feasible, and when it is not, the rows
    reported violated are those whose inequality fails."""
    ctrl = CBFQP()
    direction = np.array(direction)
    if np.linalg.norm(direction) < 1e-2:
        direction = np.array([0.0, 0.0, -1.0])
    direction /= np.linalg.norm(direction)
    Om = 2.0 - np.exp(-0.1 * s)
    p_d0 = np.asarray(paper.mission.path(jnp.asarray(s), jnp.array([10.0])))
    p = p_d0 + np.array(offset)
    p_a = p - (Om + gap) * direction
    v, v_a, a_a = np.array(v), np.array(v_a), np.array(a_a)
    state = _state(ctrl, paper, s=s, sdot=sdot, p_a_hat=p_a, v_a_hat=v_a, a_a_hat=a_a)
    out = _call(ctrl, paper, jnp.asarray(p), jnp.asarray(v), jnp.asarray(p_a), state)
    u = np.asarray(out.u)
    h, hdot, hddot = _hddot_by_hand(paper, ctrl, s, sdot, p, v, p_a, v_a, a_a, u)
    assert float(out.signals["h"]) == pytest.approx(h, abs=1e-12)
    assert float(out.signals["hdot"]) == pytest.approx(hdot, abs=1e-10)
    a1, a2 = ctrl.alpha_1, ctrl.alpha_2
    condition = hddot + (a1 + a2) * hdot + a1 * a2 * h
    H, Hdot, Hddot = _rows_by_differences(paper, ctrl, s, sdot, p, v, p_a[None], v_a[None], a_a[None], u)
    np.testing.assert_allclose(np.asarray(out.signals["h_rows"]), H, atol=1e-12)
    np.testing.assert_allclose(np.asarray(out.signals["hdot_rows"]), Hdot, rtol=1e-6, atol=1e-6)
    conditions = Hddot + (a1 + a2) * Hdot + a1 * a2 * H
    assert conditions[0] == pytest.approx(condition, rel=1e-5, abs=1e-4 * (1.0 + abs(hddot)))
    tol = 1e-4 * (1.0 + np.abs(Hddot))  # the finite differences' error
    m = float(paper.plant.m)
    # the robust rows ask each condition to exceed rho |grad_p h_j|, so that it holds for
    # every unmodelled acceleration d with |d| <= rho (h'' gains grad_p h_j^T d)
    kn = paper.knowledge
    grad = jax.jacfwd(CBFQP.barriers, argnums=2)(kn, jnp.asarray(s), jnp.asarray(p), jnp.asarray(p_a)[None])
    margin = ctrl.disturbance_bound * np.linalg.norm(np.asarray(grad), axis=1)
    assert ctrl.disturbance_bound == 0.1 and np.all(margin > 0.0)
    # the row residual is -m times the condition less its margin (a_j^T u - b_j = -m (h'' + ... - rho |a_j|))
    np.testing.assert_allclose(
        np.asarray(out.signals["qp_row_residual"]), -m * (conditions - margin), rtol=1e-4, atol=m * tol.max()
    )
    if float(out.signals["qp_infeasible"]) == 0.0:
        assert condition >= margin[0] - 1e-9
        assert np.all(conditions >= margin - tol)
        assert float(out.signals["cbf_residual"]) < 1e-9
    else:
        assert float(out.signals["cbf_residual"]) > 0.0
        violated = np.asarray(out.signals["qp_rows_violated"]) > 0.5
        assert np.any(violated) and np.all(conditions[violated] < margin[violated] + tol[violated])
    # thrust bounds hold in either case
    lo, hi = ctrl.thrust_box(paper.plant.m, paper.plant.g)
    assert np.all(u >= np.asarray(lo)) and np.all(u <= np.asarray(hi))


@pytest.mark.parametrize("row", [1, 2])  # the upper and the lower wall
def test_robust_rows_hold_under_the_worst_unmodelled_acceleration_and_nominal_rows_do_not(paper, row):
    """A binding tube row, with the realised motion carrying the unmodelled acceleration
    d = -rho grad_p h_j / |grad_p h_j| (the worst |d| <= rho for that row): the default's
    robust row keeps its HOCBF condition along that motion, the nominal row (rho = 0)
    breaks it by about rho |grad_p h_j|."""
    s = 20.0
    p_a = np.array([40.0, 40.0, 40.0])  # far: the tube is the only constraint near
    kn = paper.knowledge
    n = np.array([0.6, 0.0, 0.8])  # the offset's direction from the path point
    gap = -0.02 if row == 1 else 0.02  # 2 cm inside the wall
    p = np.zeros(3)
    for _ in range(50):  # p_d and Omega_H depend on d_a, so on p: a fixed point
        d_a = jnp.linalg.norm(jnp.asarray(p - p_a))[None]
        width = float(kn.mission.bound_H(jnp.asarray(s), d_a)) if row == 1 else float(kn.mission.eps)
        p = np.asarray(kn.mission.path(jnp.asarray(s), d_a)) + (width + gap) * n
    assert float(CBFQP.barriers(kn, jnp.asarray(s), jnp.asarray(p), jnp.asarray(p_a)[None])[row]) == pytest.approx(0.02, abs=1e-9)
    sdot = float(kn.mission.speed(jnp.asarray(s), d_a))  # s at its speed
    # moving with the path point, and at 0.3 m/s towards the wall
    v = np.asarray(jax.jacfwd(kn.mission.path)(jnp.asarray(s), d_a)) * sdot + (0.3 if row == 1 else -0.3) * n
    v_a, a_a = np.zeros(3), np.zeros(3)
    results = {}
    for name, ctrl in CBFQP.variants().items():
        state = _state(ctrl, paper, s=s, sdot=sdot, p_a_hat=p_a, v_a_hat=v_a, a_a_hat=a_a)
        out = _call(ctrl, paper, jnp.asarray(p), jnp.asarray(v), jnp.asarray(p_a), state)
        assert float(out.signals["qp_infeasible"]) == 0.0
        assert float(out.signals["qp_rows_active"][row]) == 1.0  # the wall's row binds
        grad = np.asarray(jax.jacfwd(CBFQP.barriers, argnums=2)(kn, jnp.asarray(s), jnp.asarray(p), jnp.asarray(p_a)[None]))[row]
        rho = 0.1  # the default's bound, the same worst case for both
        d = -rho * grad / np.linalg.norm(grad)
        H, Hdot, Hddot = _rows_by_differences(paper, ctrl, s, sdot, p, v, p_a[None], v_a[None], a_a[None], np.asarray(out.u), d=d)
        a1, a2 = ctrl.alpha_1, ctrl.alpha_2
        results[name] = (Hddot + (a1 + a2) * Hdot + a1 * a2 * H)[row], rho * np.linalg.norm(grad), 1e-4 * (1.0 + abs(Hddot[row]))
    cond, loss, tol = results["default"]
    assert cond >= -tol
    cond, loss, tol = results["nominal"]
    assert cond == pytest.approx(-loss, abs=tol)  # on the row, less the worst d's share


def test_controller_reports_infeasibility(paper):
    """An attacker 2 m below rising at 25 m/s: no thrust in the box keeps h >= 0 with
    these gains. The report names the safety row, and the fallback is the box point
    with the least worst violation."""
    ctrl = CBFQP()
    p = jnp.array([0.0, 0.0, -2.0])
    p_a = p + jnp.array([0.0, 0.0, 2.0])  # attacker 2 m below, Omega_a(0) = 1: h = 1
    state = _state(ctrl, paper, s=0.0, sdot=1.0, p_a_hat=p_a, v_a_hat=[0.0, 0.0, -25.0], a_a_hat=[0.0, 0.0, 0.0])
    out = _call(ctrl, paper, p, jnp.zeros(3), p_a, state)
    assert float(out.signals["qp_infeasible"]) == 1.0
    assert float(out.signals["cbf_residual"]) > 0.0
    violated = np.asarray(out.signals["qp_rows_violated"])
    assert violated.shape == (3,) and violated[0] == 1.0
    assert out.signals["qp_rows_conflict"].shape == (3,) and float(np.max(out.signals["qp_rows_conflict"])) == 1.0
    lo, hi = ctrl.thrust_box(paper.plant.m, paper.plant.g)
    # the fallback: the least worst violation of the rows over the box (scipy's LP)
    kn = paper.knowledge
    v_d = kn.mission.speed(jnp.asarray(0.0), jnp.array([2.0]))
    sddot = -kn.design.position.K_s * (1.0 - v_d)
    rows = ctrl.rows(kn, jnp.asarray(0.0), jnp.asarray(1.0), sddot, p, jnp.zeros(3), p_a[None], jnp.array([[0.0, 0.0, -25.0]]), jnp.zeros((1, 3)))
    A, b = np.asarray(rows.A), np.asarray(rows.b)
    t_star = _least_worst_violation(A, b, np.asarray(lo), np.asarray(hi))
    assert float(out.signals["qp_worst_violation"]) == pytest.approx(t_star, rel=1e-6)
    # with the safety row alone the fallback is full vertical thrust, as the one-row filter's
    alone = solve_thrust_qp(out.signals["u_nom"], A[:1], b[:1], lo, hi)
    assert bool(alone.infeasible) and float(alone.u[2]) == pytest.approx(float(hi[2]))


@pytest.mark.parametrize("n_attackers", [1, 2])
def test_controller_jits_and_vmaps_with_one_and_two_attackers(paper, n_attackers):
    """N + 2 rows for N attackers; the law under jax.jit and jax.vmap over a batch of
    states gives what one call gives."""
    sc = paper if n_attackers == 1 else _two_attackers(paper)
    ctrl = CBFQP()
    p_a = sc.p_a0
    assert p_a.shape == (n_attackers, 3)
    rng = np.random.default_rng(n_attackers)
    ps = jnp.asarray(rng.normal(size=(6, 3)) * 2.0 + np.array([1.0, 1.0, 4.0]))
    vs = jnp.asarray(rng.normal(size=(6, 3)))
    state = _state(ctrl, sc, s=2.0, sdot=1.0, p_a_hat=p_a, v_a_hat=jnp.ones_like(p_a), a_a_hat=jnp.zeros_like(p_a))

    def law(p, v):
        plant = PlantState(p=p, v=v, Theta=jnp.array([0.02, -0.03, 0.1]), omega=jnp.zeros(3))
        out = ctrl(jnp.asarray(0.5), plant, p_a, state, sc.knowledge)
        return out.u, out.signals

    u_b, sig_b = jax.jit(jax.vmap(law))(ps, vs)
    R = n_attackers + 2
    for key in ("h_rows", "hdot_rows", "psi1_rows", "qp_row_residual", "qp_lambda_rows", "qp_rows_violated", "qp_rows_active"):
        assert sig_b[key].shape == (6, R), key
    for key in ("h", "cbf_residual", "qp_infeasible", "qp_active", "qp_lambda"):
        assert sig_b[key].shape == (6,), key
    assert sig_b["v_a_hat"].shape == (6, n_attackers, 3)
    for i in range(6):
        u_1, sig_1 = jax.jit(law)(ps[i], vs[i])
        np.testing.assert_allclose(np.asarray(u_b[i]), np.asarray(u_1), atol=1e-12)
        np.testing.assert_allclose(np.asarray(sig_b["h_rows"][i]), np.asarray(sig_1["h_rows"]), atol=1e-12)
        # h is the nearest threat's safety row
        assert float(sig_1["h"]) == pytest.approx(float(np.min(np.asarray(sig_1["h_rows"])[:n_attackers])))
        if float(sig_1["qp_infeasible"]) == 0.0:
            assert float(sig_1["cbf_residual"]) < 1e-9


def test_each_attacker_has_its_own_safety_row(paper):
    """Two attackers: row i is attacker i's alone (the same row as a one-attacker filter
    facing that attacker gives), the far one is inactive, and h is the near one's."""
    sc = _two_attackers(paper)
    ctrl = CBFQP()
    s = jnp.asarray(2.0)
    p = jnp.asarray(paper.mission.path(s, jnp.array([10.0]))) + jnp.array([0.3, 0.2, 0.1])
    p_a = jnp.stack([p + jnp.array([30.0, 0.0, 0.0]), p + jnp.array([0.0, 2.2, 0.0])])
    v_a = jnp.array([[0.0, 0.0, 0.0], [0.0, -2.0, 0.0]])  # the near one closes at 2 m/s
    a_a = jnp.array([[0.0, 0.1, 0.0], [0.2, 0.0, -0.3]])
    sdot = sc.mission.speed(s, jnp.linalg.norm(p - p_a, axis=-1))  # s at its speed
    v = jnp.array([0.1, -0.2, 0.3])
    sddot = jnp.asarray(0.7)
    rows = ctrl.rows(sc.knowledge, s, sdot, sddot, p, v, p_a, v_a, a_a)
    for i in range(2):
        alone = ctrl.rows(paper.knowledge, s, sdot, sddot, p, v, p_a[i : i + 1], v_a[i : i + 1], a_a[i : i + 1])
        np.testing.assert_allclose(np.asarray(rows.A[i]), np.asarray(alone.A[0]), rtol=1e-14, atol=1e-14)
        np.testing.assert_allclose(float(rows.b[i]), float(alone.b[0]), rtol=1e-13)
        np.testing.assert_allclose(float(rows.h[i]), float(alone.h[0]), rtol=1e-14)
    state = _state(ctrl, sc, s=s, sdot=sdot, p_a_hat=p_a, v_a_hat=v_a, a_a_hat=jnp.zeros((2, 3)))
    out = _call(ctrl, sc, p, jnp.zeros(3), p_a, state)
    h_rows = np.asarray(out.signals["h_rows"])
    assert h_rows.shape == (4,)
    assert float(out.signals["h"]) == pytest.approx(h_rows[1])
    lam = np.asarray(out.signals["qp_lambda_rows"])
    assert lam[0] == 0.0 and float(out.signals["qp_row_residual"][0]) < -50.0
    assert float(out.signals["qp_infeasible"]) == 0.0 and float(out.signals["cbf_residual"]) < 1e-9
    assert float(out.signals["qp_active"]) == 1.0


# --- closed loop ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def short_run(paper):
    return simulate(paper, CBFQP())


def test_short_closed_loop_runs_and_the_observer_converges(short_run, paper):
    r = short_run
    assert r.status == "completed" and r.t[-1] == pytest.approx(2.0)
    S = r.signals
    for key in ("ctrl_h", "ctrl_psi1", "ctrl_qp_active", "ctrl_qp_infeasible", "ctrl_u3", "ctrl_cbf_residual", "ctrl_h_rows", "ctrl_qp_rows_violated"):
        assert key in S and np.all(np.isfinite(S[key]))
    np.testing.assert_allclose(S["ctrl_h"], S["margin_safety"], atol=1e-12)
    np.testing.assert_allclose(S["ctrl_h_rows"][:, 1], S["margin_upper"], atol=1e-12)
    np.testing.assert_allclose(S["ctrl_h_rows"][:, 2], S["margin_lower"], atol=1e-12)
    # the attacker velocity estimated from positions matches the true law by t = 2 s
    v_a_true = np.asarray(paper.attacker.law(jnp.asarray(S["p"][-1] - S["p_a"][-1][0])))
    np.testing.assert_allclose(S["ctrl_v_a_hat"][-1][0], v_a_true, atol=2e-2)
    # s advances at v_d
    assert np.max(np.abs(S["sdot"][10:] - S["v_d"][10:])) < 0.05
    # the commanded thrust satisfies every row on every saved sample (the QP stayed feasible)
    assert np.all(S["ctrl_qp_infeasible"] == 0.0)
    assert np.max(S["ctrl_cbf_residual"]) < 1e-9


@pytest.mark.study  # moved out of the default suite to keep it under 15 min (README, make test-studies)
def test_batches_under_vmap_like_m1(paper, short_run):
    sc2 = eqx.tree_at(lambda s: s.attackers[0].p_a0, paper, jnp.array([1.5, -0.5, 8.0]))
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


def test_two_attacker_closed_loop_guards_every_row(paper):
    sc = _two_attackers(paper)
    r = simulate(sc, CBFQP())
    assert r.status == "completed"
    S = r.signals
    assert S["ctrl_h_rows"].shape == (len(r.t), 4)
    np.testing.assert_allclose(S["ctrl_h_rows"][:, :2], S["margin_safety_i"], atol=1e-12)
    feasible = S["ctrl_qp_infeasible"] == 0.0
    assert np.max(S["ctrl_cbf_residual"][feasible], initial=-np.inf) < 1e-9
    s = summary(r)
    assert s["min_safety_margin"] > 0.0 and s["min_upper_margin"] > 0.0 and s["min_lower_margin"] > 0.0


@pytest.mark.study  # two 20-s paper runs, about a minute (make test-studies)
def test_robust_rows_keep_the_tube_on_the_paper_run_where_the_nominal_rows_break_it():
    """Issue 11: on the paper run the nominal rows (rho = 0) let the realised d_e cross
    Omega_H by 7.3 mm with every row feasible (the attitude loop's lag); the default's
    rows, robust to 0.1 m/s^2 of unmodelled acceleration, keep every constraint."""
    sc = scenarios.paper()
    nominal = summary(simulate(sc, CBFQP.variants()["nominal"]))
    assert nominal["min_upper_margin"] == pytest.approx(-0.0073, abs=0.001)
    robust = simulate(sc, CBFQP())
    s = summary(robust)
    assert robust.status == "completed"
    assert s["min_safety_margin"] > 1.0 and s["min_upper_margin"] > 0.01 and s["min_lower_margin"] > 0.1
    assert np.all(robust.signals["ctrl_qp_infeasible"] == 0.0)


def test_nearly_dependent_rows_still_certify_infeasibility():
    """A row 1.2e-7 away from the span of two box faces, which no box point satisfies:
    the solver's step along that 1e-7 direction throws x 1.5e7 out, and the next box face
    is a combination of the active rows with non-positive coefficients, the certificate."""
    a = np.array([0.25, 1.192092896e-07, 1.0])
    G = np.concatenate([a[None, :], np.eye(3), -np.eye(3)])
    h = np.array([0.0, 1.0, 1.0, 3.0, 1.0, 1.0, -2.0])
    sol = project_halfspaces(np.array([0.0, 0.0, 2.0]), G, h)
    assert int(sol.status) == INFEASIBLE
    conflict = np.asarray(sol.conflict)
    assert conflict[0] and conflict.sum() >= 2  # the row and the faces that exclude it
    # and the same row relaxed so that the box corner meets it is solved, on the box
    h[0] = 1.75
    sol = project_halfspaces(np.array([0.0, 0.0, 2.0]), G, h)
    assert int(sol.status) == OPTIMAL
    x = np.asarray(sol.x)
    assert np.all(G @ x <= h + 1e-9) and np.all(np.isfinite(np.asarray(sol.multipliers)))


def test_the_observer_bandwidth_follows_the_declared_attacker_noise(paper):
    """The filter's observers take omega_o from the attacker sensor's declared noise by
    the composite barrier's law (h'' carries ahat_a into the rows as D6 carries it into
    u): 1 rad/s at 5 cm and 200 Hz, omega_max without noise, and fixed where the budget
    is None. The observer's jerk state integrates omega_o^3 e."""
    ctrl = CBFQP()
    p_a, e = jnp.array([2.0, -1.0, 10.0]), jnp.array([0.01, -0.02, 0.005])
    state = _state(ctrl, paper, s=1.0, sdot=1.0, p_a_hat=p_a - e, v_a_hat=[0.0, 0.0, 0.0], a_a_hat=[0.0, 0.0, 0.0])
    plant = PlantState(p=jnp.array([0.3, -0.2, -0.5]), v=jnp.zeros(3), Theta=jnp.zeros(3), omega=jnp.zeros(3))

    def omega(ctrl, r):
        knowledge = dataclasses.replace(paper.knowledge, attacker_noise_density=r)
        out = eqx.filter_jit(ctrl)(jnp.asarray(0.5), plant, p_a[None], state, knowledge)
        return float(np.cbrt(np.asarray(out.state_dot.a_a_hat)[0] / np.asarray(e)).mean())

    r = 0.05**2 / 200.0  # 5 cm at 200 Hz
    assert omega(ctrl, 0.0) == pytest.approx(20.0, rel=1e-12)
    w = omega(ctrl, r)
    assert w == pytest.approx(float(AttackerObserver().bandwidth_for(r)), rel=1e-12)
    assert w == pytest.approx(1.0, abs=0.005)
    assert omega(CBFQP(observer_noise_budget=None), r) == pytest.approx(20.0, rel=1e-12)
    with pytest.raises(QuadguardError, match="observer_noise_budget must be positive"):
        CBFQP(observer_noise_budget=0.0)
