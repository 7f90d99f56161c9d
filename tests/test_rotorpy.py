"""RotorPy as the plant: the frame conversion, the vehicle it builds, and the
cross-check against quadguard's own rigid body (issue 10, item 5)."""

from __future__ import annotations

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

pytest.importorskip("rotorpy")

from quadguard import cli  # noqa: E402
from quadguard.control import CompositeBarrier  # noqa: E402
from quadguard.cosimulate import simulate_rotorpy, with_rotorpy_rotors  # noqa: E402
from quadguard.errors import QuadguardError  # noqa: E402
from quadguard.model import rotorpy_plant as rp  # noqa: E402
from quadguard.model.rotors import Rotors  # noqa: E402
from quadguard.model.rigid_body import PlantState, plant_vector_field, rotation  # noqa: E402
from quadguard.scenario import load  # noqa: E402
from quadguard.simulate import simulate  # noqa: E402

from conftest import ISSUE10_NOISE  # noqa: E402

PAPER_VEHICLE = "examples/paper-vehicle.toml"


def _full_case(seed=None, mixer=None):
    """Issue 10's full case: examples/paper-vehicle.toml with ISSUE10_NOISE; ``seed``, if
    given, is the seed of both the noise and the turbulence; ``mixer``, if given, replaces
    the file's (``"clip"`` for the studies measured before the desaturating mixers)."""
    import dataclasses

    sc = load(PAPER_VEHICLE)
    if mixer is not None:
        sc = dataclasses.replace(sc, plant=dataclasses.replace(sc.plant, rotors=dataclasses.replace(sc.plant.rotors, mixer=mixer)))
    noise = {k: jnp.asarray(v) for k, v in ISSUE10_NOISE.items()}
    if seed is None:
        return dataclasses.replace(sc, sensing=dataclasses.replace(sc.sensing, **noise))
    sc = dataclasses.replace(sc, sensing=dataclasses.replace(sc.sensing, **noise, seed=seed))
    return eqx.tree_at(lambda s: s.wind.seed, sc, jnp.asarray(seed, dtype=jnp.uint32))


def _quiet(sc):
    """The paper vehicle without wind and sensing noise."""
    sc = eqx.tree_at(lambda s: s.wind, sc, None)
    return eqx.tree_at(lambda s: s.sensing, sc, None)


@pytest.fixture(scope="module")
def vehicle_scenario():
    return _quiet(load(PAPER_VEHICLE, duration=0.5))


def test_frames_round_trip():
    rng = np.random.default_rng(3)
    for _ in range(20):
        p, v, om = rng.normal(size=(3, 3))
        Theta = rng.uniform([-1.2, -1.2, -3.0], [1.2, 1.2, 3.0])
        back = rp.from_rotorpy(rp.to_rotorpy(p, v, Theta, om))
        for a, b in zip((p, v, Theta, om), back):
            np.testing.assert_allclose(b, a, atol=1e-12)
        # and RotorPy's rotation is the paper's conjugated by C
        R_r = Rotation.from_quat(rp.to_rotorpy(p, v, Theta, om)["q"]).as_matrix()
        np.testing.assert_allclose(R_r, rp.C @ np.asarray(rotation(jnp.asarray(Theta))) @ rp.C, atol=1e-14)
        assert np.isclose(np.linalg.det(R_r), 1.0)


def test_rotorpy_allocation_is_quadguards(vehicle_scenario):
    """RotorPy's own allocation of a (thrust, moment) command, in its frame, gives
    quadguard's rotor thrusts, rotor by rotor, for both layouts."""
    for layout in ("x", "+"):
        r = vehicle_scenario.plant.rotors  # layout is a static field: a new Rotors
        new = Rotors(layout=layout, arm=r.arm, k_tau=r.k_tau, time_constant=r.time_constant, T_max=r.T_max)
        sc = eqx.tree_at(lambda s: s.plant.rotors, vehicle_scenario, new)
        vehicle, params = rp.make_vehicle(sc.plant, aero=False)
        rotors = sc.plant.rotors
        rng = np.random.default_rng(0)
        for _ in range(10):
            F = rng.uniform(10.0, 60.0)
            tau = rng.normal(scale=[1.0, 1.0, 0.2])
            cmd = rp.wrench_to_rotorpy(F, tau)
            theirs = vehicle.TM_to_f @ np.concatenate([[cmd["cmd_thrust"]], cmd["cmd_moment"]])
            ours = np.asarray(rotors.allocate(jnp.asarray(F), jnp.asarray(tau)))
            np.testing.assert_allclose(theirs, ours, rtol=1e-12, atol=1e-12)
        assert np.isclose(params["k_eta"] * params["rotor_speed_max"] ** 2, float(rotors.T_max))


def test_hover_is_an_equilibrium_of_the_rotorpy_vehicle(vehicle_scenario):
    plant = vehicle_scenario.plant
    vehicle, params = rp.make_vehicle(plant, aero=True)
    F = float(plant.m * plant.g)
    speeds = np.sqrt(np.asarray(plant.rotors.allocate(jnp.asarray(F), jnp.zeros(3))) / params["k_eta"])
    state = rp.to_rotorpy(np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3))
    state.update(wind=np.zeros(3), rotor_speeds=speeds)
    cmd = vehicle.get_cmd_motor_speeds(state, rp.wrench_to_rotorpy(F, np.zeros(3)))
    s_dot = vehicle._s_dot_fn(0.0, vehicle._pack_state(state), cmd)
    np.testing.assert_allclose(s_dot[3:6], 0.0, atol=1e-12)  # no acceleration (aero: no airspeed)
    np.testing.assert_allclose(s_dot[10:13], 0.0, atol=1e-12)
    np.testing.assert_allclose(s_dot[16:], 0.0, atol=1e-9)  # rotors at their command


def test_open_loop_agrees_with_quadguards_rigid_body(vehicle_scenario):
    """A held wrench, rotors at its speeds (so the two lag models agree: both at rest),
    aerodynamics off: RotorPy's trajectory over 0.5 s is quadguard's eqs (1)-(3) with
    N_1, N_2 held, to the integrators' tolerance."""
    plant = vehicle_scenario.plant
    vehicle, params = rp.make_vehicle(plant, aero=False, rtol=1e-11, atol=1e-11)
    F, tau = 41.0, np.array([0.05, -0.03, 0.01])
    N1, N2 = np.array([0.05, -0.02, 0.15]), np.array([0.02, 0.01, -0.03])
    p0, v0, Theta0, om0 = np.array([0.1, 0.2, -0.3]), np.array([0.5, -0.2, 0.1]), np.array([0.1, -0.05, 0.5]), np.array([0.1, 0.0, -0.2])
    speeds = np.sqrt(np.asarray(plant.rotors.allocate(jnp.asarray(F), jnp.asarray(tau))) / params["k_eta"])
    state = rp.to_rotorpy(p0, v0, Theta0, om0)
    state.update(wind=np.zeros(3), rotor_speeds=speeds)
    vehicle.hold_disturbance(N1, N2)
    for _ in range(50):
        state = vehicle.step(state, rp.wrench_to_rotorpy(F, tau), 0.01)
    theirs = rp.from_rotorpy(state)

    def f(t, y, args):
        return plant_vector_field(y, jnp.asarray(F), jnp.asarray(tau), plant.m, plant.g, plant.J, jnp.asarray(N1), jnp.asarray(N2))

    y0 = PlantState(p=jnp.asarray(p0), v=jnp.asarray(v0), Theta=jnp.asarray(Theta0), omega=jnp.asarray(om0))
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(f), diffrax.Dopri8(), 0.0, 0.5, 1e-3, y0,
        stepsize_controller=diffrax.PIDController(rtol=1e-12, atol=1e-12), max_steps=100_000,
    )
    ours = jax.tree_util.tree_map(lambda x: np.asarray(x[-1]), sol.ys)
    for a, b in zip((ours.p, ours.v, ours.Theta, ours.omega), theirs):
        np.testing.assert_allclose(b, a, atol=1e-8)


def test_closed_loop_cross_check(vehicle_scenario):
    """The controller at 200 Hz on both plants, aerodynamics off: the same vehicle and
    command stream. With a 2-ms motor lag the lag models (on thrust in quadguard, on
    rotor speed in RotorPy) nearly coincide and the trajectories agree to 1 mm; with
    the scenario's 30 ms they differ by a few cm in the first second, while the 0.5-rad
    initial yaw error saturates rotors (docs/deviations.md, section 7)."""
    sc = eqx.tree_at(lambda s: s.plant.rotors.time_constant, vehicle_scenario, 0.002)
    ctrl = CompositeBarrier()
    ours = simulate(sc, ctrl)
    theirs = simulate_rotorpy(sc, ctrl, aero=False)
    assert ours.status == theirs.status == "completed"
    np.testing.assert_allclose(theirs.t, ours.t)
    dp = np.linalg.norm(theirs.signals["p"] - ours.signals["p"], axis=1)
    assert dp.max() < 1e-3
    # the delivered thrust is RotorPy's rotors' (k_eta w^2 through the allocation)
    # (to 0.2 N, 0.5% of hover: the two lag models part most in the first 0.1 s)
    np.testing.assert_allclose(theirs.signals["F_delivered"], ours.signals["F_delivered"], atol=0.2)


def test_rotorpy_needs_a_rate(vehicle_scenario, capsys):
    from quadguard.scenario.spec import ControlSettings

    sc = eqx.tree_at(lambda s: s.control, vehicle_scenario, ControlSettings())
    with pytest.raises(QuadguardError, match="rate_hz"):
        simulate_rotorpy(sc, CompositeBarrier())
    rc = cli.main(["run", "--scenario", "paper", "--plant", "rotorpy", "--duration", "0.1", "--no-figures", "--out", "/tmp/qg-rp-none"])
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "rate_hz" in err[0] and "--rate-hz" in err[0]


def test_default_rotors_for_a_plant_without_a_rotor_table():
    sc = load("paper", duration=0.1)
    assert sc.plant.rotors is None
    rotors = with_rotorpy_rotors(sc).plant.rotors
    assert rotors.layout == "x" and np.isclose(float(rotors.T_max), float(sc.plant.F_max) / 4)
    assert np.isclose(float(rotors.time_constant), rp.DEFAULT_TIME_CONSTANT)
    assert rotors.mixer == "uniform"  # as examples/paper-vehicle.toml's


@pytest.mark.slow
@pytest.mark.study
def test_the_attackers_noise_is_what_stops_issue_10s_full_case_on_rotorpy():
    """Issue 10's full case on RotorPy (aerodynamics, light turbulence, 30-ms rotors,
    200 Hz, 1 cm / 0.5 deg on the vehicle and 5 cm on the attacker), seed 0. With the
    observer's old noise budget (B = 0.02, 2 rad/s) the thrust turns over at the
    encounter, safety kept; without the attacker's noise (and the same 2 rad/s) the run
    completes, so the attacker's noise is the cause; with the default budget (1 rad/s)
    every constraint holds over the 20 s (docs/deviations.md, section 8), with D15's
    position filter as without it. All with the clip mixer, as measured."""
    import dataclasses

    from quadguard.control.observer import AttackerObserver

    sc = _full_case(mixer="clip")
    unfiltered = CompositeBarrier.variants()["unfiltered"]  # as measured, before D15
    old = dataclasses.replace(unfiltered, observer=AttackerObserver(noise_budget=0.02))
    stopped = simulate_rotorpy(sc, old, check=False)
    assert stopped.status == "thrust_reversed" and stopped.signals["margin_safety"].min() > 0
    assert 7.0 < stopped.t[-1] < 8.0
    quiet = dataclasses.replace(sc, sensing=dataclasses.replace(sc.sensing, sigma_p_a=jnp.asarray(0.0)))
    at_2 = dataclasses.replace(unfiltered, observer=AttackerObserver(bandwidth=2.0, noise_budget=None))
    assert simulate_rotorpy(quiet, at_2, check=False).ok
    held = simulate_rotorpy(sc, CompositeBarrier())
    assert held.ok, held.message
    for k in ("safety", "upper", "lower"):
        assert held.signals[f"margin_{k}"].min() > 0.03, k


@pytest.mark.study
def test_the_tube_row_slack_at_its_target_wins_back_rotorpy_seed_2():
    """Issue 10's full case on RotorPy, seed 2 (noise and turbulence seeds 2): the
    default's thrust turns over at the encounter (8.0 s), and the stop starts at a sample
    whose measured d_e sits at the tube barrier's target 2 eps, where D7's tube row
    turns its sign. With the tube row written as a CBF that is slack at the target (D13,
    ``tube_bound="cbf"``) the run completes, every constraint kept (docs/deviations.md).
    Both as measured before D15, which removes the noisy sample and completes it too,
    and before the desaturating mixers (clip)."""
    import dataclasses

    sc = _full_case(seed=2, mixer="clip")
    unfiltered = CompositeBarrier.variants()["unfiltered"]
    stopped = simulate_rotorpy(sc, unfiltered, check=False)
    assert stopped.status == "thrust_reversed" and 7.5 < stopped.t[-1] < 8.5
    held = simulate_rotorpy(sc, dataclasses.replace(unfiltered, tube_bound="cbf"), check=False)
    assert held.ok, held.message
    for k in ("safety", "upper", "lower"):
        assert held.signals[f"margin_{k}"].min() > 0.02, k


@pytest.mark.study
def test_the_position_filter_wins_back_rotorpy_seed_3_at_the_lower_wall():
    """Issue 10's full case on RotorPy, seed 3: without D15 the run stops at 12.2 s. It
    starts at 11.73 s, at a sample whose measured d_e is 0.0497 m, below eps, while the
    true one is 0.075 m: there the measured eta_e changes sign (+150) and the thrust
    demand is 2e5 N (1 cm of position noise against a lower reserve of 4.4 mm at the
    tube row's ceiling). The default,
    with D15's filter holding the estimate's noise to 1.5 mm, completes it with every
    constraint kept, the lower margin the least (14.8 mm) (docs/deviations.md, D15). Both
    with the clip mixer and without D16, as measured."""
    sc = _full_case(seed=3, mixer="clip")
    stopped = simulate_rotorpy(sc, CompositeBarrier.variants()["unfiltered"], check=False)
    assert not stopped.ok and stopped.signals["margin_safety"].min() > 0
    held = simulate_rotorpy(sc, CompositeBarrier.variants()["raw-attacker"], check=False)  # as measured, before D16
    assert held.ok, held.message
    for k in ("safety", "upper", "lower"):  # measured: the lower margin is the least, 0.0148 m
        assert held.signals[f"margin_{k}"].min() > 0.0, k


@pytest.mark.slow
@pytest.mark.study
def test_the_uniform_mixer_wins_back_the_rotorpy_seeds_that_the_clip_mixer_loses():
    """Issue 10's full case on RotorPy, seeds 5, 8 and 11:
    with RotorPy's own allocation (the clip mixer) each stops near the encounter
    (8.66-8.77 s, safety kept), where a torque beyond the rotors' reach pins them and the
    delivered thrust falls below m g. With the file's uniform mixer (the thrust kept, the
    torque scaled as a whole) each completes with every constraint kept and the
    delivered thrust at most 1.5 m g (docs/deviations.md, sections 7 and 8). Without D16,
    as measured (with it, seed 11 stops at 9.07 s: D16's study below)."""
    ctrl = CompositeBarrier.variants()["raw-attacker"]
    stopped = simulate_rotorpy(_full_case(seed=5, mixer="clip"), ctrl, check=False)
    assert not stopped.ok and stopped.signals["margin_safety"].min() > 0
    assert 8.0 < stopped.t[-1] < 9.5
    for seed in (5, 8, 11):
        held = simulate_rotorpy(_full_case(seed=seed), ctrl, check=False)
        assert held.ok, (seed, held.message)
        S = held.signals
        for k in ("safety", "upper", "lower"):
            assert S[f"margin_{k}"].min() > 0.0, (seed, k)
        assert S["F_delivered"].max() < 1.5 * 4.0 * 9.81, seed


@pytest.mark.slow
@pytest.mark.study
def test_the_attacker_filter_wins_back_rotorpy_seed_32_at_the_encounter():
    """Issue 10's full case on RotorPy, seed 32. Without D16 (``raw-attacker``) the thrust
    turns over at 8.75 s, safety kept: 5 cm of attacker noise reaches d_e through the
    path's dependence on d_a (|dp_d/dd_a| = 0.24 at the encounter), the lower margin
    falls to 1.8 cm and rho_J_hat winds up from 0.54 to 16.6. The default, its law on
    D16's filtered attacker position, completes with every constraint kept and rho_J_hat
    within 1% of its start (docs/deviations.md, D16)."""
    sc = _full_case(seed=32)
    stopped = simulate_rotorpy(sc, CompositeBarrier.variants()["raw-attacker"], check=False)
    assert stopped.status == "thrust_reversed" and 8.5 < stopped.t[-1] < 9.0
    assert stopped.signals["margin_safety"].min() > 0
    held = simulate_rotorpy(sc, CompositeBarrier(), check=False)
    assert held.ok, held.message
    for k in ("safety", "upper", "lower"):  # measured: 0.828 / 0.249 / 0.0128 m
        assert held.signals[f"margin_{k}"].min() > 0.005, k
    assert held.signals["ctrl_rho_J_hat"].max() < 1.01  # measured: 1.0022, from its start 1.0


@pytest.mark.slow
@pytest.mark.study
def test_the_delivery_gate_stops_the_attitude_wind_up_that_loses_rotorpy_seed_11():
    """Issue 10's full case on RotorPy, seed 11. Under the default the rotors saturate
    at the encounter, (42)-(43) integrate the attitude error against the torque they do
    not deliver (rho_J_hat from 0.56 to 54), the torque demand reaches 1e3-1e5 N m, the
    attitude is lost and the vehicle crosses the tube until its thrust turns over at
    9.07 s, safety kept. With D17 the estimates integrate only the delivered share:
    rho_J_hat stays within 1.3 and the run completes (docs/deviations.md, D17)."""
    sc = _full_case(seed=11)
    stopped = simulate_rotorpy(sc, CompositeBarrier(), check=False)
    assert stopped.status == "thrust_reversed" and 8.8 < stopped.t[-1] < 9.3
    assert stopped.signals["margin_safety"].min() > 0
    assert stopped.signals["ctrl_rho_J_hat"].max() > 20.0  # measured: 54
    held = simulate_rotorpy(sc, CompositeBarrier.variants()["delivery-gated"], check=False)
    assert held.ok, held.message
    for k in ("safety", "upper", "lower"):  # measured: 0.907 / 0.208 / 0.0061 m
        assert held.signals[f"margin_{k}"].min() > 0.003, k
    assert held.signals["ctrl_rho_J_hat"].max() < 1.5  # measured: 1.24, from its start 1.0
