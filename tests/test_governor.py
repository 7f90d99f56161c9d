"""D10, the path-speed governor (quadguard.control.governor): its room never grows with
the inflation, and inflating is moving the attacker nearer along the ray; its factor g falls where the predicted room is short and rises where
it is not, and stays in [0, 1]; it scales the path-speed reference and nothing else; and
on a start-perturbed paper run that the ungoverned default loses at the tube's wall, it
holds s back and the run completes (docs/deviations.md, D10)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from quadguard import scenarios
from quadguard.control import CompositeBarrier
from quadguard.control.barrier import admissible_margin
from quadguard.control.governor import GovernorState, PathSpeedGovernor, smoothstep

SC = scenarios.paper()
MISSION = SC.mission


def test_inflation_zero_is_the_room_and_more_inflation_never_leaves_more_room():
    p_a = jnp.array([[1.0, -1.0, 4.0]])
    for s in (0.0, 5.0, 12.0):
        base = admissible_margin(MISSION, s, p_a, 10.0, 101)
        assert float(admissible_margin(MISSION, s, p_a, 10.0, 101, 0.0)) == float(base)
        rooms = [float(admissible_margin(MISSION, s, p_a, 10.0, 101, rho)) for rho in (0.0, 0.3, 0.8, 1.5)]
        assert all(a >= b for a, b in zip(rooms, rooms[1:])), rooms


def test_inflated_room_is_the_room_of_an_attacker_that_near_on_the_ray():
    """With one attacker, inflating by rho is moving the attacker rho nearer along the ray
    from it through p_d, for a path that does not depend on d_a (there the fixed point
    is exact): the two rooms agree to the grid's resolution."""
    mission = dataclasses.replace(MISSION, p_d=lambda s, d_a: jnp.array([0.25 * s, 0.0 * s, -0.4 * s]))
    s, p_a, rho = jnp.asarray(4.0), jnp.array([[3.0, 1.0, 2.0]]), 0.5
    p_d = mission.path(s, jnp.array([1.0]))
    u = (p_d - p_a[0]) / jnp.linalg.norm(p_d - p_a[0])
    inflated = float(admissible_margin(mission, s, p_a, 10.0, 1001, rho))
    moved = float(admissible_margin(mission, s, p_a + rho * u, 10.0, 1001))
    assert inflated == pytest.approx(moved, abs=0.011)


def test_smoothstep_is_a_c1_ramp():
    x = jnp.linspace(-0.5, 1.5, 201)
    y = jax.vmap(smoothstep)(x)
    assert float(y[0]) == 0.0 and float(y[-1]) == 1.0
    assert np.all(np.diff(np.asarray(y)) >= 0)
    dy = jax.vmap(jax.grad(smoothstep))(jnp.array([0.0, 1.0, 0.5]))
    np.testing.assert_allclose(np.asarray(dy), [0.0, 0.0, 1.5])


def _rate(gov, g, p_a, v_a, s=2.0):
    state = GovernorState(g=jnp.asarray(g), v_a_f=jnp.asarray(v_a))
    rate, room, rho = gov(state, MISSION, jnp.asarray(s), jnp.asarray(1.0), jnp.asarray(p_a), jnp.asarray(v_a))
    assert float(rho) == 0.0  # without the vehicle's position the pursuit gate is off
    return float(rate.g), float(room), rate.v_a_f


def test_g_rises_with_room_to_spare_and_falls_towards_zero_without():
    gov = PathSpeedGovernor()
    far = [[40.0, 40.0, 40.0]]  # an attacker far away, receding: the room is the mission's own
    g_dot, room, _ = _rate(gov, 0.5, far, [[1.0, 1.0, 1.0]])
    assert room >= gov.reserve + gov.width
    assert g_dot == pytest.approx((1.0 - 0.5) / gov.recovery)
    # an attacker half a metre from the path point where the tube is narrow (s = 20):
    # no room; g decays at 1/T_g
    p_d = MISSION.path(jnp.asarray(20.0 + gov.time_constant), jnp.array([1.0]))
    g_dot, room, _ = _rate(gov, 0.8, np.asarray(p_d)[None] + 0.3, [[0.0, 0.0, 0.0]], s=20.0)
    assert room <= gov.reserve
    assert g_dot == pytest.approx(-0.8 / gov.time_constant)


def test_g_stays_in_the_unit_interval():
    """g' = (phi - g)/T with phi in [0, 1]: at g = 0 it cannot fall, at g = 1 it cannot rise."""
    gov = PathSpeedGovernor()
    p_d = np.asarray(MISSION.path(jnp.asarray(20.0 + gov.time_constant), jnp.array([1.0])))
    for p_a, s in (([[40.0, 40.0, 40.0]], 2.0), (p_d[None] + 0.3, 20.0)):
        assert _rate(gov, 0.0, p_a, [[0.0, 0.0, 0.0]], s)[0] >= 0.0
        assert _rate(gov, 1.0, p_a, [[0.0, 0.0, 0.0]], s)[0] <= 0.0


def test_the_prediction_filter_is_first_order_at_its_bandwidth():
    gov = PathSpeedGovernor()
    v_hat = jnp.array([[1.0, -2.0, 0.5]])
    state = GovernorState(g=jnp.asarray(1.0), v_a_f=jnp.zeros((1, 3)))
    rate, _, _ = gov(state, MISSION, jnp.asarray(1.0), jnp.asarray(1.0), jnp.array([[30.0, 0.0, 0.0]]), v_hat)
    np.testing.assert_allclose(np.asarray(rate.v_a_f), gov.bandwidth * np.asarray(v_hat))


def test_the_misalignment_filter_converges_to_one_minus_the_cosine_of_the_pursuit_angle():
    """e' = lambda_e w ((1 - cos theta) - e), w = |vhat|^2/(|vhat|^2 + v_0^2): its fixed point
    is 1 - cos theta, for an attacker flying at the vehicle (theta = 0) and one at 60
    degrees; an attacker whose velocity is not yet known (vhat = 0) gives no evidence."""
    gov = PathSpeedGovernor()
    p, p_a = jnp.array([0.0, 0.0, 0.0]), jnp.array([[4.0, 0.0, 0.0]])
    los = -np.array([1.0, 0.0, 0.0])
    for theta in (0.0, 60.0):
        th = np.deg2rad(theta)
        v = 2.0 * (np.cos(th) * los + np.sin(th) * np.array([0.0, 1.0, 0.0]))
        e_star = 1.0 - np.cos(th)
        rate = gov.misalignment_rate(jnp.array([e_star]), p, p_a, jnp.asarray(v)[None])
        assert float(rate[0]) == pytest.approx(0.0, abs=1e-14)
        rate = gov.misalignment_rate(jnp.array([e_star + 0.1]), p, p_a, jnp.asarray(v)[None])
        w = 4.0 / (4.0 + gov.speed_floor**2)
        assert float(rate[0]) == pytest.approx(-gov.evidence_rate * w * 0.1, rel=1e-12)
    assert float(gov.misalignment_rate(jnp.array([0.3]), p, p_a, jnp.zeros((1, 3)))[0]) == 0.0


def test_the_pursuit_gate_releases_the_hold_against_a_pursuer_only():
    """Where the governor slows s (g falls: the hold-only target, with no room where s
    would stop), the gate leaves it so against an attacker whose velocity lies 30 degrees
    off the line of sight (rho = 0), and releases it (g' = (1 - g)/T_r, rho = 1) against
    one that flies at the vehicle; rho is the smoothstep between theta_0 and theta_1 of the
    filtered misalignment."""
    gov = PathSpeedGovernor(go_or_wait=False)
    lo, hi = (1.0 - np.cos(np.deg2rad(a)) for a in gov.pursuit_angles)
    assert float(gov.pursuit(jnp.array([0.0]))) == 1.0 and float(gov.pursuit(jnp.array([hi]))) == 0.0
    assert float(gov.pursuit(jnp.array([0.5 * (lo + hi)]))) == pytest.approx(0.5)
    assert float(gov.pursuit(jnp.array([hi, 0.0]))) == 1.0  # any pursuer among several
    s = jnp.asarray(20.0)
    p_d = MISSION.path(s + gov.time_constant, jnp.array([1.0]))
    p_a = jnp.asarray(p_d)[None] + 0.3  # no room where s would stop
    p = jnp.asarray(p_d) - 3.0
    args = (MISSION, s, jnp.asarray(1.0), p_a, jnp.zeros((1, 3)), jnp.asarray(2.0), p)
    held = GovernorState(g=jnp.asarray(0.8), v_a_f=jnp.zeros((1, 3)), misalignment=jnp.array([1.0 - np.cos(np.deg2rad(30.0))]))
    rate, _, rho = gov(held, *args)
    assert float(rho) == 0.0
    ungated, _, _ = PathSpeedGovernor(go_or_wait=False, pursuit_gate=False)(held, *args)
    assert float(rate.g) == float(ungated.g) < 0.0
    pursued = dataclasses.replace(held, misalignment=jnp.array([0.0]))
    rate, _, rho = gov(pursued, *args)
    assert float(rho) == 1.0
    assert float(rate.g) == pytest.approx((1.0 - 0.8) / gov.recovery)


def test_the_governor_scales_the_path_speed_reference_and_nothing_else():
    """With g = 1 the governed stabilising function is the ungoverned one exactly; with
    g < 1 the path speed in it is g v_d."""
    plain, governed = CompositeBarrier(), CompositeBarrier(governor=PathSpeedGovernor())
    kn = SC.knowledge
    s, p, p_a = jnp.asarray(3.0), jnp.array([0.8, 1.9, 0.9]), jnp.array([[1.0, -1.0, 8.0]])
    W, dh, vo = jnp.zeros((1, 3, 3)), jnp.zeros(1), jnp.array([[0.3, 0.5, -1.2]])
    a = plain.stabilising_function(kn, s, p, p_a, W, dh, vo)
    b = governed.stabilising_function(kn, s, p, p_a, W, dh, vo, None, jnp.asarray(1.0))
    for x, y in zip(a, b):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    c = governed.stabilising_function(kn, s, p, p_a, W, dh, vo, None, jnp.asarray(0.25))
    v_d = MISSION.speed(s, jnp.linalg.norm(p - p_a, axis=-1))
    assert float(c.sigma) == pytest.approx(0.25 * float(v_d), rel=1e-14)


def test_governed_needs_the_observer():
    with pytest.raises(ValueError, match="governor"):
        CompositeBarrier(attacker_velocity="rbf", step1="composite", disturbance=None, governor=PathSpeedGovernor())


@pytest.mark.study
def test_a_start_the_ungoverned_default_loses_completes_with_the_governor():
    """`make bench`'s draw 6 (the attacker started at another point, paper speed): the
    ungoverned default runs s to 12 by the encounter, where the room is 2 cm, and stops at
    the tube's wall; the governor holds s back and the run completes, every constraint kept."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    from bench import VARY

    from quadguard.simulate import simulate
    from quadguard.study.sweep.runner import SweepConfig, prepare, run_scenario

    prep = prepare(SweepConfig("paper", n=1000, seed=0, vary=VARY, duration=20.0))
    sc = run_scenario(prep, 6)
    sc = dataclasses.replace(sc, solver=dataclasses.replace(sc.solver, max_steps=20_000))
    plain = simulate(sc, CompositeBarrier(governor=None), check=False)
    assert plain.status != "completed"
    governed = simulate(sc, CompositeBarrier(governor=PathSpeedGovernor()), check=False)
    assert governed.status == "completed"
    g = governed.signals["ctrl_governor_g"]
    assert g.min() < 0.5  # it did hold s back
    assert min(float(governed.signals[f"margin_{k}"].min()) for k in ("safety", "upper", "lower")) > 0
    assert g[-1] > 0.9  # and lets it go once the attacker has passed


#: the robust-controller issue's draws of the paper scenario (docs/sweeps.md)
ISSUE_VARY = (
    "attacker.p_a0[0]=uniform(0, 2)",
    "attacker.p_a0[1]=uniform(-2, 0)",
    "attacker.p_a0[2]=uniform(9, 11)",
    "attacker.speed_scale=uniform(0.7, 1.3)",
    "plant.m*=uniform(0.8, 1.2)",
    "plant.J*=uniform(0.8, 1.2)",
    "plant.N1.amplitude=uniform(0, 0.2)",
)


@pytest.mark.study
def test_d11_removes_the_governed_loops_stop_while_the_attacker_passes_a_held_path_point():
    """The issue sweep's run 19 (docs/deviations.md, D11): D10 holds s while the attacker
    passes 0.53 m from the held path point. Without D11 the preference's compensation of
    the attacker's share of the tube turns the thrust over at 5.94 s with every margin
    above 0.5 m at the stop; with D11 the run completes with every constraint kept."""
    from quadguard.simulate import simulate
    from quadguard.study.sweep.runner import SweepConfig, prepare, run_scenario

    sc = run_scenario(prepare(SweepConfig("paper", n=64, seed=0, vary=ISSUE_VARY, max_steps=10_000)), 19)
    before = simulate(sc, CompositeBarrier(attacker_authority=0.0, governor=PathSpeedGovernor()), check=False)
    assert before.status == "thrust_reversed"
    assert min(float(before.signals[f"margin_{k}"][-1]) for k in ("safety", "upper", "lower")) > 0.5  # at the stop
    after = simulate(sc, CompositeBarrier(governor=PathSpeedGovernor()), check=False)
    assert after.status == "completed"
    assert after.signals["ctrl_governor_g"].min() < 0.1  # it held s, as before
    assert min(float(after.signals[f"margin_{k}"].min()) for k in ("safety", "upper", "lower")) > 0


@pytest.mark.study
def test_d12_bounds_the_tube_rows_pull_that_turns_the_thrust_over_in_run_148():
    """The issue sweep's run 148 (docs/deviations.md, D12), at 200 Hz with the output held:
    D10 holds s while the attacker passes between the vehicle and the held path point; the
    tube row's bound falls against a nearly opposite safety row, and with the quadratic
    penalty its pull moves alpha_v along the gap between them until the thrust turns over
    at 5.17 s, every margin above 0.8 m. With the tube row's pull capped at 1 m/s the run
    completes, every constraint kept."""
    import dataclasses

    from quadguard.scenario.spec import ControlSettings
    from quadguard.simulate import simulate
    from quadguard.study.sweep.runner import SweepConfig, prepare, run_scenario

    sc = run_scenario(prepare(SweepConfig("paper", n=256, seed=0, vary=ISSUE_VARY, max_steps=200_000)), 148)
    sc = dataclasses.replace(sc, control=ControlSettings(rate_hz=200.0))
    before = simulate(sc, CompositeBarrier(governor=PathSpeedGovernor()), check=False)
    assert before.status == "thrust_reversed" and 5.0 < before.t[-1] < 5.3
    assert min(float(before.signals[f"margin_{k}"][-1]) for k in ("safety", "upper", "lower")) > 0.8
    after = simulate(sc, CompositeBarrier(governor=PathSpeedGovernor(), tracking_cap=1.0), check=False)
    assert after.status == "completed", after.message
    assert after.signals["ctrl_tracking_slack"].max() > 1.0  # the cap bound: the row gave way
    assert min(float(after.signals[f"margin_{k}"].min()) for k in ("safety", "upper", "lower")) > 0
    assert after.signals["F"].max() < float(sc.plant.F_max)  # the demand within the vehicle's limit
