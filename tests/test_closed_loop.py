"""The paper's claims for its controller, checked over the closed loop of the
default `make run` (Section VI scenario, default composite-barrier variant, actuator
limits on); its accuracy against a 100 times tighter integration; D8's disturbance
estimate along it; and the documented failure of the law as printed."""

import dataclasses

import numpy as np
import pytest

import quadguard as qg
from quadguard import metrics
from quadguard.control import CompositeBarrier
from quadguard.simulate import MARGIN_NAMES

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def paper_run():
    return qg.simulate(qg.scenarios.paper(), CompositeBarrier())


@pytest.fixture(scope="module")
def paper_summary(paper_run):
    return metrics.summary(paper_run)


@pytest.mark.study  # moved out of the default suite to keep it under 15 min (README, make test-studies)
def test_default_tolerances_match_a_100x_tighter_run(paper_run):
    """Speed never comes from accuracy: the default solver settings (the ones every
    benchmark uses) reproduce the paper run of a 100 times tighter integration to 1e-3 m
    in position and 1e-3 in every constraint margin."""
    default = paper_run.scenario
    settings = default.solver
    tight = dataclasses.replace(
        default, solver=dataclasses.replace(settings, rtol=settings.rtol / 100, atol=settings.atol / 100)
    )
    a, b = paper_run, qg.simulate(tight, CompositeBarrier())
    assert a.status == b.status == "completed"
    assert b.num_steps > a.num_steps  # the tight run really is a different integration
    np.testing.assert_allclose(a.t, b.t)
    dp = np.max(np.linalg.norm(a.signals["p"] - b.signals["p"], axis=-1))
    assert dp <= 1e-3, f"position differs by {dp:.3g} m"
    for name in MARGIN_NAMES:
        key = f"margin_{name}"
        dm = np.max(np.abs(a.signals[key] - b.signals[key]))
        assert dm <= 1e-3, f"{key} differs by {dm:.3g}"


def test_disturbance_estimate_is_the_first_order_filter_of_N1(paper_run, paper_summary):
    """D8 along the paper run: the thrust is delivered as commanded (never saturated), so
    the external acceleration is exactly N_1(t)/m, A_i cos(w_i t)/m, and the estimate is its
    first-order filter from 0, in closed form
    dhat_i = (A_i/m) L/(L^2 + w_i^2) (L cos w_i t + w_i sin w_i t - L e^{-L t})."""
    assert paper_summary["saturation"]["thrust"]["time_saturated_s"] == 0.0
    L = CompositeBarrier().disturbance.bandwidth
    t = paper_run.t[:, None]
    A, w, m = np.array([0.05, 0.05, 0.15]), np.array([0.1, 0.2, 0.2]), 4.0  # the paper's N_1, Section VI
    expected = A / m * L / (L**2 + w**2) * (L * np.cos(w * t) + w * np.sin(w * t) - L * np.exp(-L * t))
    np.testing.assert_allclose(paper_run.signals["ctrl_d_hat"], expected, rtol=0, atol=2e-5)


def test_run_completes_and_every_signal_is_finite(paper_run, paper_summary):
    assert paper_run.status == "completed", paper_run.message
    assert paper_run.t[-1] == pytest.approx(20.0)
    assert paper_summary["finite"]


def test_safety_constraint_holds_throughout(paper_run):
    """Theorem 5.1(i): d_a > Omega_a(s) for all t."""
    S = paper_run.signals
    assert np.all(S["d_a"] > S["Omega_a"])


def test_performance_constraint_holds_throughout(paper_run):
    """Theorem 5.1(i): eps < d_e < Omega_H(s, d_a) for all t."""
    S = paper_run.signals
    assert np.all(S["d_e"] > S["eps"])
    assert np.all(S["d_e"] < S["Omega_H"])


def test_tracking_error_settles_near_twice_eps(paper_summary):
    """Theorem 5.1(ii): d_e converges to a neighbourhood of 2 eps = 0.1 m."""
    assert 0.05 < paper_summary["final_tracking_error"] < 0.20


def test_path_speed_converges(paper_summary):
    """Theorem 5.1(iii): |sdot - v_d| small at the end."""
    assert paper_summary["final_speed_error"] < 0.05


def test_final_thrust_near_hover(paper_summary):
    """Fig. 8: F converges near m g."""
    mg = paper_summary["hover_thrust"]
    assert abs(paper_summary["final_thrust"] - mg) < 0.1 * mg


def test_attitude_error_small_over_second_half(paper_summary):
    """Theorem 5.2: |Theta - Theta_d| below 0.05 rad over the second half, in each axis
    (D4 removes the d_e bounce that reversed the thrust, D5 the yaw floor)."""
    assert paper_summary["max_attitude_error_last_half"] < 0.05
    assert max(paper_summary["max_attitude_error_last_half_per_axis"]) < 0.05


def test_thrust_stays_near_hover_and_upright(paper_run, paper_summary):
    """No thrust spike: F <= 1.5 m g demanded and delivered, and u_3 > 0 throughout, so
    (57)-(59) are always defined."""
    mg = paper_summary["hover_thrust"]
    assert paper_summary["peak_thrust"] <= 1.5 * mg
    assert paper_summary["peak_thrust_delivered"] <= 1.5 * mg
    assert paper_summary["min_u3"] > 0
    assert np.all(paper_run.signals["ctrl_u3"] > 0)


def test_thrust_limit_never_acts_on_the_paper_run(paper_summary):
    thrust = paper_summary["saturation"]["thrust"]
    assert thrust["limit"] == pytest.approx(2 * paper_summary["hover_thrust"])
    assert thrust["time_saturated_s"] == 0.0
    assert thrust["peak_demanded"] == pytest.approx(thrust["peak_delivered"])


def test_the_run_costs_what_the_physics_asks(paper_run):
    """Without the bounce the solver needs no microsecond steps: under 10,000 steps."""
    assert paper_run.num_steps < 10_000


def test_a_completed_run_needs_no_diagnosis(paper_summary):
    assert paper_summary["diagnosis"] is None
    assert paper_summary["admissible_room"]["min_margin"] > 0


def test_summary_reports_the_solver(paper_summary):
    solver = paper_summary["solver"]
    assert solver["name"] == "Tsit5" and solver["num_steps"] > 0
    assert paper_summary["violation"] is None


@pytest.mark.study
def test_law_as_printed_fails_on_the_paper_scenario():
    """The consistent reading of the printed law does not survive Section VI: the
    attitude lag makes the position loop demand a thrust that turns over (u_3 <= 0, where
    (57)-(59) are undefined) at t = 2.38 s, with or without the actuator limits
    (docs/deviations.md). The run ends there, keeps what it computed, and says why."""
    from quadguard.scenario.spec import replace

    unlimited = replace(qg.scenarios.paper(duration=6.0), lambda s: s.plant.F_max, float("inf"))
    unlimited = replace(unlimited, lambda s: s.plant.tau_max, np.full(3, np.inf))
    for sc in (unlimited, qg.scenarios.paper(duration=6.0)):
        r = qg.simulate(sc, CompositeBarrier.printed())
        assert r.status == "thrust_reversed", r.message
        assert 2.0 < r.t[-1] < 3.0, r.message
        assert r.t.size > 100 and np.all(np.isfinite(r.signals["p"]))
        assert r.signals["ctrl_u3"][-1] <= 0 < r.signals["ctrl_u3"][0]
        assert f"t = {r.t[-1]:.4f} s" in r.message and "turned over" in r.message
        # summary.json says what the signals show: where the thrust turned over, how stiff
        # the stabilising function had grown, and that the constraints still left room
        s = metrics.summary(r)
        diag = s["diagnosis"]
        assert diag is not None and diag["H_p_norm_max"] > 0 and np.isfinite(diag["H_p_norm_max"])
        assert diag["t_H_p_norm_max"] <= r.t[-1]
        cp = diag["critical_point"]  # the printed law's bounce is not a critical point of V_p
        assert len(cp["hessian_eigenvalues"]) == 3 and 0 <= cp["balance"] <= 1
        assert (cp["kind"] is None) == (cp["balance"] >= 0.25)
        assert s["admissible_room"]["first_infeasible_t"] is None
