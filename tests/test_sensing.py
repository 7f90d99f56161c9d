"""Sensing under sampled-data control: Gaussian noise with explicit keys and a delay
of whole samples. Checks: the noise has its statistics (zero mean, the given standard
deviation, white from sample to sample), a run is reproducible from its seed, zero
noise is the noiseless run (to rounding), the delay line returns the measurement of
``delay`` samples before, the saved signals are what the controller saw, and the
scenario file refuses sensing without a rate on one line."""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import quadguard  # noqa: F401  (x64)
from quadguard import cli, scenarios
from quadguard.control import CompositeBarrier
from quadguard.control.observer import POSITION_NOISE_GAIN, AttackerObserver, AttackerPositionFilter, PositionFilter
from quadguard.errors import ScenarioError
from quadguard.model.rigid_body import PlantState
from quadguard.model.sensing import DelayLine, Sensing
from quadguard.scenario.file import dump_scenario, load_scenario
from quadguard.scenario.spec import ControlSettings
from quadguard.simulate import simulate, solve, to_result

from conftest import ISSUE10_NOISE  # noqa: E402


def noisy(sc, rate=200.0, **kw):
    return dataclasses.replace(sc, control=ControlSettings(rate_hz=rate), sensing=Sensing(**kw))


def test_noise_is_white_gaussian_with_the_given_deviations():
    se = Sensing(sigma_p=0.01, sigma_v=0.02, sigma_Theta=0.003, sigma_omega=0.04, sigma_p_a=0.05, seed=7)
    zero = PlantState(p=jnp.zeros(3), v=jnp.zeros(3), Theta=jnp.zeros(3), omega=jnp.zeros(3))
    k = jnp.arange(20_000)
    m, pa = jax.vmap(lambda k_: se.measure(k_, zero, jnp.zeros(3)))(k)
    for x, sigma in ((m.p, 0.01), (m.v, 0.02), (m.Theta, 0.003), (m.omega, 0.04), (pa, 0.05)):
        x = np.asarray(x)
        np.testing.assert_allclose(x.std(axis=0), sigma, rtol=0.03)
        assert np.all(np.abs(x.mean(axis=0)) < 4 * sigma / np.sqrt(len(k)))
        lag1 = np.mean(x[1:] * x[:-1], axis=0) / x.var(axis=0)
        assert np.all(np.abs(lag1) < 0.03), lag1  # white: no correlation between samples
    # the channels are independent of each other
    assert abs(np.corrcoef(np.asarray(m.p[:, 0]), np.asarray(pa[:, 0]))[0, 1]) < 0.03
    # same key, same draw; another seed, another draw
    a = se.measure(jnp.array(3), zero, jnp.zeros(3))
    b = se.measure(jnp.array(3), zero, jnp.zeros(3))
    c = dataclasses.replace(se, seed=8).measure(jnp.array(3), zero, jnp.zeros(3))
    assert np.array_equal(np.asarray(a[1]), np.asarray(b[1])) and not np.allclose(np.asarray(a[1]), np.asarray(c[1]))


def test_delay_line_returns_the_measurement_of_d_samples_before():
    d = 3
    st = lambda x: PlantState(p=jnp.full(3, x), v=jnp.zeros(3), Theta=jnp.zeros(3), omega=jnp.zeros(3))  # noqa: E731
    line = DelayLine.filled(d + 1, st(0.0), jnp.zeros(3))
    seen = []
    for k in range(10):
        line, plant, p_a = line.push_and_read(jnp.array(k), st(float(k)), jnp.full(3, float(k)))
        seen.append(float(plant.p[0]))
        assert float(p_a[0]) == float(plant.p[0])
    assert seen == [0.0, 0.0, 0.0, 0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0]
    # no delay: the current measurement
    line = DelayLine.filled(1, st(0.0), jnp.zeros(3))
    assert float(line.push_and_read(jnp.array(5), st(5.0), jnp.zeros(3))[1].p[0]) == 5.0


@pytest.fixture(scope="module")
def run():
    """One jitted closed loop for the module's runs, so that runs of one structure (a
    controller, a [sensing] table of any values and seed) share one compilation."""
    return eqx.filter_jit(solve)


#: the horizon of the module's closed-loop runs (one horizon, so that they share programs)
HORIZON = 0.5


@pytest.mark.slow
def test_zero_noise_is_the_noiseless_run_and_a_seed_reproduces_a_run(run):
    sc = scenarios.paper(duration=HORIZON)
    ctrl = CompositeBarrier()
    plain = run(dataclasses.replace(sc, control=ControlSettings(rate_hz=200.0)), ctrl)
    zero = run(noisy(sc), ctrl)
    # the same flight and controller state, but for the filters' own estimates (D15, D16),
    # to rounding: D16's filter runs beside the law, and XLA fuses the program otherwise
    # (before D16 this held to the bit; it does for every run without a [sensing] table)
    same = dataclasses.replace(zero.ys.controller, p_hat=None, p_a_filter=None)
    for a, b in zip(jax.tree_util.tree_leaves((plain.ys.plant, plain.ys.controller)),
                    jax.tree_util.tree_leaves((zero.ys.plant, same)), strict=True):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-13, atol=1e-15)
    # the seed is an array leaf: one compiled loop serves every seed
    raws = [run(noisy(sc, **ISSUE10_NOISE, seed=s), ctrl) for s in (1, 1, 2)]
    np.testing.assert_array_equal(np.asarray(raws[0].ys.plant.p), np.asarray(raws[1].ys.plant.p))
    assert not np.allclose(np.asarray(raws[0].ys.plant.p), np.asarray(raws[2].ys.plant.p))
    a = to_result(raws[0], noisy(sc, **ISSUE10_NOISE, seed=1), ctrl)
    # the saved signals are what the controller saw: measured minus true has the noise's spread
    err = a.signals["p_a_measured"] - a.signals["p_a"]
    assert 0.8 * 0.05 < err.std() < 1.2 * 0.05
    assert np.abs(a.signals["p_measured"] - a.signals["p"]).max() < 6 * 0.01


def test_the_observer_bandwidth_follows_the_declared_attacker_noise():
    """omega_o = min(omega_max, (B^2 / r)^(1/5)), r = sigma_p_a^2 T_s: omega_max without
    noise or continuous control, 1 rad/s at issue 10's 5 cm and 200 Hz (B = 0.0035),
    falling as sigma^(-2/5); and the scenario hands the controller r from its [sensing]
    and rate."""
    obs = CompositeBarrier().observer
    assert obs.noise_budget == 0.0035
    assert float(obs.bandwidth_for(0.0)) == obs.bandwidth
    assert float(obs.bandwidth_for(0.05**2 / 200.0)) == pytest.approx(1.0, abs=0.005)
    assert float(obs.bandwidth_for(0.05**2 / 200.0)) == pytest.approx((0.0035**2 * 200.0 / 0.05**2) ** 0.2, rel=1e-12)
    w1, w2 = (float(obs.bandwidth_for(s**2 / 200.0)) for s in (0.01, 0.04))
    assert np.log(w2 / w1) / np.log(4.0) == pytest.approx(-0.4, rel=1e-12)
    assert float(obs.bandwidth_for(1e-14)) == obs.bandwidth  # a tiny noise: capped at omega_max
    assert AttackerObserver(bandwidth=2.0, noise_budget=None).bandwidth_for(1.0) == 2.0
    sc = noisy(scenarios.paper(duration=1.0), **ISSUE10_NOISE, seed=0)
    assert float(sc.knowledge.attacker_noise_density) == pytest.approx(0.05**2 * sc.control.period, rel=1e-12)
    assert float(scenarios.paper(duration=1.0).knowledge.attacker_noise_density) == 0.0


def test_the_position_filter_holds_its_estimate_to_the_budget_and_passes_a_clean_measurement():
    """D15: phat_k = z_k + (1 - kappa)(phat_k^- - z_k), phat_(k+1)^- = phat_k + T v_k. On a
    moving vehicle (velocity measured exactly) with white position noise sigma, the
    estimate's error has the standard deviation sigma sqrt(kappa / (2 - kappa)), which
    the gain law sets to B = eps / (3 (1 + c_e)) (1.5 mm for the paper's tube); at or
    below B, kappa = 1 and the estimate is the measurement itself, bit for bit."""
    f = PositionFilter()
    eps, c_e = 0.05, 10.0
    B = f.budget(eps, c_e)
    assert B == pytest.approx(0.05 / 33.0, rel=1e-12)
    assert float(f.gain(0.0, eps, c_e)) == 1.0 and float(f.gain(B, eps, c_e)) == 1.0
    sigma, T, n = 0.01, 0.005, 40_000
    kappa = float(f.gain(sigma, eps, c_e))
    assert kappa == pytest.approx(2 * B**2 / (sigma**2 + B**2), rel=1e-12)
    t = np.arange(n) * T
    p = np.stack([np.sin(0.7 * t), np.cos(0.4 * t), 0.3 * t], axis=1)  # a smooth flight
    v = np.stack([0.7 * np.cos(0.7 * t), -0.4 * np.sin(0.4 * t), 0.3 + 0 * t], axis=1)
    z = p + sigma * np.random.default_rng(5).normal(size=p.shape)

    def step(prior, zv):
        est = f.update(zv[0], prior, kappa)
        return est + T * zv[1], est

    _, est = jax.lax.scan(step, jnp.asarray(p[0]), jnp.stack([jnp.asarray(z), jnp.asarray(v)], axis=1))
    err = np.asarray(est)[2000:] - p[2000:]
    assert err.std(axis=0) == pytest.approx(np.full(3, B), rel=0.06)  # the budget, not sigma
    assert np.abs(err.mean(axis=0)).max() < 0.2 * B  # unbiased on a smooth flight
    clean = f.update(jnp.asarray(z[3]), jnp.asarray(p[0]), 1.0)
    np.testing.assert_array_equal(np.asarray(clean), z[3])
    with pytest.raises(ValueError, match="reserve_share"):
        PositionFilter(reserve_share=0.0)


def test_the_attacker_filter_has_the_noise_and_lag_its_bandwidth_law_is_sized_by():
    """D16: the attacker-position filter is the third-order observer at
    omega = (6 J^2 / (c r))^(1/7), which minimises c r omega + (J / omega^3)^2: c = 33/16 is
    the noise gain of (3 s^2 + 3 s + 1) / (s + 1)^3, and stepped by Euler at the sample
    period, as the sampled loop steps it, its estimate has the noise sqrt(c r omega) per
    axis and the lag J / omega^3 behind an attacker of constant jerk J."""
    from scipy.integrate import quad

    H2 = lambda x: abs((3 * (1j * x) ** 2 + 3j * x + 1) / (1j * x + 1) ** 3) ** 2  # noqa: E731
    assert quad(H2, -np.inf, np.inf, limit=200)[0] / (2 * np.pi) == pytest.approx(POSITION_NOISE_GAIN, rel=1e-9)
    f = AttackerPositionFilter()
    sigma, T, J = 0.05, 0.005, f.jerk
    r = sigma**2 * T
    w = float(f.bandwidth_for(r))
    assert w == pytest.approx((6 * J**2 / (POSITION_NOISE_GAIN * r)) ** (1 / 7), rel=1e-12)
    assert w == pytest.approx(5.84, abs=0.01)  # issue 10's 5 cm at 200 Hz
    assert float(f.bandwidth_for(0.0)) == f.bandwidth and float(f.bandwidth_for(1e-30)) == f.bandwidth
    cost = lambda w_: POSITION_NOISE_GAIN * r * w_ + (J / w_**3) ** 2  # noqa: E731
    assert cost(w) < min(cost(0.9 * w), cost(1.1 * w))  # the least squared error
    n = 200_000
    t = np.arange(n) * T
    p_a = np.stack([J * t**3 / 6, 1.5 * t, 0 * t], axis=1)  # constant jerk in x, constant speed in y
    z = p_a + sigma * np.random.default_rng(11).normal(size=p_a.shape)

    def step(state, zk):
        return jax.tree_util.tree_map(lambda x, dx: x + T * dx, state, f(zk, state, w)), state.p_a_hat

    _, est = jax.lax.scan(step, f.init(jnp.asarray(p_a[0])), jnp.asarray(z))
    err = np.asarray(est)[20_000:] - p_a[20_000:]
    np.testing.assert_allclose(err.std(axis=0), np.sqrt(POSITION_NOISE_GAIN * r * w), rtol=0.05)
    assert np.mean(-err[:, 0]) == pytest.approx(J / w**3, rel=0.1)  # the lag behind the jerk
    assert abs(np.mean(err[:, 1])) < 0.1 * J / w**3  # none behind a constant velocity
    with pytest.raises(ValueError, match="jerk"):
        AttackerPositionFilter(jerk=0.0)


def test_the_position_filter_leaves_a_run_without_position_noise_to_the_bit(run):
    """D15 exists only with a [sensing] table, and with no declared position noise it
    passes the measurement through: the sampled run with sensing (attacker noise only)
    is the same with the filter as without, to the bit; with 1 cm of position noise the
    law runs on the estimate, and the scenario hands the controller sigma_p and T_s."""
    sc = scenarios.paper(duration=HORIZON)
    filt = CompositeBarrier()  # the default has D15 (and D16)
    assert CompositeBarrier.variants()["unfiltered"] == dataclasses.replace(filt, position_filter=None, attacker_filter=None)
    d16 = dataclasses.replace(filt, position_filter=None)  # D16 alone, so that D15 is compared on its own
    assert filt.position_filter == PositionFilter()
    quiet = noisy(sc, sigma_p_a=0.05, seed=3)
    a, b = run(quiet, d16), run(quiet, filt)
    assert b.ys.controller.p_hat is not None and a.ys.controller.p_hat is None
    np.testing.assert_array_equal(np.asarray(a.ys.plant.p), np.asarray(b.ys.plant.p))
    loud = noisy(sc, sigma_p=0.01, seed=3)
    assert float(loud.knowledge.position_noise) == 0.01 and float(loud.knowledge.sample_period) == 0.005
    c, d = run(loud, d16), run(loud, filt)
    assert not np.array_equal(np.asarray(c.ys.plant.p), np.asarray(d.ys.plant.p))
    assert filt.init(scenarios.paper(duration=HORIZON)).p_hat is None  # continuous: no filter


def test_the_law_runs_on_the_filtered_attacker_position_where_attacker_noise_is_declared():
    """D16 at one sample: with attacker noise declared, the law's thrust vector depends
    on the filter's estimate phat_a, the measurement reaching only the filters; with none,
    it is the measurement's and the estimate does not enter."""
    from quadguard.simulate import initial_state

    ctrl = CompositeBarrier()  # the default has D16
    assert ctrl.attacker_filter == AttackerPositionFilter()
    assert CompositeBarrier.variants()["raw-attacker"] == dataclasses.replace(ctrl, attacker_filter=None)
    assert ctrl.init(scenarios.paper(duration=HORIZON)).p_a_filter is None  # continuous: no filter
    loud, quiet = noisy(scenarios.paper(duration=HORIZON), sigma_p_a=0.05), noisy(scenarios.paper(duration=HORIZON))
    y = initial_state(loud, ctrl)
    shifted = eqx.tree_at(lambda st: st.p_a_filter.p_a_hat, y.controller, y.controller.p_a_filter.p_a_hat + 0.3)
    law = eqx.filter_jit(lambda sc, state: ctrl(jnp.array(0.0), y.plant, y.p_a, state, sc.knowledge).u)
    u, u_shifted = law(loud, y.controller), law(loud, shifted)
    assert np.abs(np.asarray(u - u_shifted)).max() > 1e-3
    np.testing.assert_array_equal(np.asarray(law(quiet, y.controller)), np.asarray(law(quiet, shifted)))
    assert float(loud.knowledge.attacker_noise_density) == pytest.approx(0.05**2 * 0.005, rel=1e-12)


@pytest.mark.slow
@pytest.mark.study
def test_attacker_noise_needs_a_slower_observer():
    """Issue 10's noise at 200 Hz (1 cm, 0.5 deg, 5 cm on the attacker). With the
    observer fixed at 20 rad/s the velocity estimate's derivative, which the law feeds
    forward, is differentiated noise: the run stops with its thrust turned over, safety
    kept. The default sizes the observer by the declared noise (1 rad/s here), and every
    constraint holds over the 20 s (docs/deviations.md, section 8)."""
    sc = noisy(scenarios.paper(), **ISSUE10_NOISE, seed=0)
    fast = simulate(sc, dataclasses.replace(CompositeBarrier(), observer=AttackerObserver(bandwidth=20.0, noise_budget=None)))
    assert fast.status == "thrust_reversed" and fast.signals["margin_safety"].min() > 0
    slow = simulate(sc, CompositeBarrier())
    assert slow.ok, slow.message
    for k in ("safety", "upper", "lower"):
        assert slow.signals[f"margin_{k}"].min() > 0.05, k


def test_sensing_needs_a_rate_and_whole_sample_delays(tmp_path, capsys):
    sc = scenarios.paper(duration=1.0)
    with pytest.raises(ScenarioError, match="set \\[control\\] rate_hz"):
        simulate(dataclasses.replace(sc, sensing=Sensing(sigma_p=0.01)), CompositeBarrier())
    base = dump_scenario(sc)
    path = tmp_path / "s.toml"
    path.write_text(base.replace("[solver]", "[sensing]\nsigma_p = 0.01\n\n[solver]"))
    assert cli.main(["scenario", "check", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "rate_hz" in err
    path.write_text(base.replace("[solver]", "[control]\nrate_hz = 200.0\n\n[sensing]\ndelay_s = 0.0012\n\n[solver]"))
    assert cli.main(["scenario", "check", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "delay_s" in err and "0.005 s" in err
    path.write_text(base.replace("[solver]", "[control]\nrate_hz = 200.0\n\n[sensing]\nsigma_p = -1.0\n\n[solver]"))
    assert cli.main(["scenario", "check", str(path)]) == 2
    assert "sigma_p" in capsys.readouterr().err


def test_sensing_table_round_trips(tmp_path):
    sc = noisy(scenarios.paper(duration=1.0), **ISSUE10_NOISE, seed=11, delay_samples=2)
    text = dump_scenario(sc)
    assert "[sensing]" in text and "delay_s = 0.01" in text and "seed = 11" in text
    path = tmp_path / "s.toml"
    path.write_text(text)
    back = load_scenario(path)
    assert back.sensing.delay_samples == 2 and int(back.sensing.seed) == 11
    assert float(back.sensing.sigma_p_a) == 0.05
    assert dump_scenario(back) == text


def test_each_sweep_run_sees_its_own_noise():
    from quadguard.study.sweep.params import with_run_noise

    sc = noisy(scenarios.paper(duration=1.0), **ISSUE10_NOISE, seed=5)
    seeds = [int(with_run_noise(sc, i).sensing.seed) for i in range(50)]
    assert len(set(seeds)) == 50  # independent streams, one per run
    assert int(with_run_noise(sc, 7).sensing.seed) == seeds[7]  # reproducible from (seed, index)
    other = noisy(scenarios.paper(duration=1.0), **ISSUE10_NOISE, seed=6)
    assert int(with_run_noise(other, 7).sensing.seed) != seeds[7]
    plain = scenarios.paper(duration=1.0)
    assert with_run_noise(plain, 3) is plain
    # traceable: a batch folds its run indices in under vmap
    batch = jax.vmap(lambda i: with_run_noise(sc, i).sensing.seed)(jnp.arange(4))
    assert [int(x) for x in batch] == seeds[:4]


def test_the_observer_bandwidth_is_a_controller_option():
    from quadguard.control import make_controller
    from quadguard.errors import QuadguardError

    ctrl = make_controller("composite_barrier", "default", 2.0)
    assert ctrl.observer.bandwidth == 2.0 and ctrl.step1 == CompositeBarrier().step1
    assert make_controller("cbf_qp", observer_bandwidth=3.0).observer_bandwidth == 3.0
    for args, match in (
        (("composite_barrier", "weighted", 2.0), "RBF network"),
        (("potential_field", "default", 2.0), "no attacker observer"),
        (("composite_barrier", "default", -1.0), "positive"),
    ):
        with pytest.raises(QuadguardError, match=match):
            make_controller(*args)
