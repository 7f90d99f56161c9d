"""D8, the disturbance observer of the velocity loop: its estimate is a first-order
filter of the external acceleration (an identity), and with it the controller keeps every
constraint where a drag of RotorPy's size breaks the loop without it (docs/deviations.md,
D8). Along the paper run the estimate is the closed-form filter of N_1(t)/m
(tests/test_closed_loop.py)."""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import quadguard  # noqa: F401  (x64)
from quadguard.control import CompositeBarrier
from quadguard.control.disturbance import DisturbanceObserver
from quadguard.model.rigid_body import E_Z, rotation, translational_acceleration
from quadguard.scenario.file import load
from quadguard.simulate import simulate

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


@pytest.mark.parametrize("seed", range(4))
def test_estimate_is_a_first_order_filter_of_the_external_acceleration(seed):
    """dhat' = L (d - dhat) with d = pdot' - g e_z + (F/m) R(Theta) e_3, for any state and
    any acceleration pdot' (the observer never differentiates v)."""
    r = np.random.default_rng(seed)
    obs = DisturbanceObserver(bandwidth=float(r.uniform(0.5, 5.0)))
    zeta, v, vdot = (jnp.asarray(r.normal(size=3)) for _ in range(3))
    Theta = jnp.asarray(r.normal(size=3) * 0.3)
    F, m, g = jnp.asarray(r.uniform(10, 60)), jnp.asarray(r.uniform(1, 6)), jnp.asarray(9.81)
    zeta_dot = obs(zeta, v, Theta, F, m, g)
    d_hat, d_hat_dot = jax.jvp(obs.estimate, (zeta, v), (zeta_dot, vdot))
    d = vdot - g * E_Z + F * rotation(Theta)[:, 2] / m
    np.testing.assert_allclose(d_hat_dot, obs.bandwidth * (d - d_hat), rtol=1e-12, atol=1e-12)


def test_the_estimate_of_a_plant_acceleration_is_its_external_force():
    """On the rigid body of eqs (1)-(3) the external acceleration the observer sees is N_1/m."""
    r = np.random.default_rng(7)
    Theta, N1 = jnp.asarray(r.normal(size=3) * 0.3), jnp.asarray(r.normal(size=3))
    F, m, g = jnp.asarray(45.0), jnp.asarray(4.0), jnp.asarray(9.81)
    vdot = translational_acceleration(Theta, F, m, g, N1)
    np.testing.assert_allclose(vdot - g * E_Z + F * rotation(Theta)[:, 2] / m, N1 / m, atol=1e-14)


@pytest.mark.study
def test_with_a_drag_of_rotorpy_size_the_observer_keeps_what_the_loop_without_it_loses():
    """The paper vehicle (200 Hz, 30-ms rotors, light turbulence) with a drag of 1.8 N s/m
    instead of 0.25: D1-D7 break the upper constraint at the encounter, D8 keeps every one."""
    text = (EXAMPLES / "paper-vehicle.toml").read_text()
    assert 'intensity = "light"' in text
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "drag.toml"
        path.write_text(text.replace('intensity = "light"', 'intensity = "light"\ndrag = 1.8'))
        sc = load(path)
    without = simulate(sc, CompositeBarrier.rows())
    assert without.status == "constraint_violated"
    assert without.violation.constraint == "upper"
    with_d8 = simulate(sc, CompositeBarrier())
    assert with_d8.status == "completed"
    assert min(float(np.min(with_d8.signals[f"margin_{k}"])) for k in ("safety", "upper", "lower")) > 0.05
