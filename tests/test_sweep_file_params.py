"""Sweeping a scenario file's named [params] (``params.NAME``)."""

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from quadguard import scenarios
from quadguard.study.sweep.params import SweepSpecError, apply_all, parse_vary, sample

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


@pytest.fixture(scope="module")
def helix():
    return scenarios.load(EXAMPLES / "helix.toml")


def test_params_path_reaches_every_expression_that_uses_the_name(helix):
    spec = parse_vary(helix, "params.standoff=uniform(4, 5)")
    values = sample([spec], seed=3, run_indices=np.arange(4))
    assert np.all((values[0] >= 4) & (values[0] < 5))
    Z = jnp.array([3.0, 1.0, -2.0])

    def attacker_velocity(v):
        return apply_all(helix, [spec], [v]).attacker.law(Z)

    batched = jax.vmap(attacker_velocity)(jnp.asarray(values[0]))
    for k in range(4):
        single = attacker_velocity(jnp.asarray(values[0][k]))
        np.testing.assert_allclose(batched[k], single, rtol=1e-14)
    assert not np.allclose(batched[0], batched[1])
    # the nominal value gives back the file's law
    np.testing.assert_allclose(attacker_velocity(jnp.asarray(4.5)), helix.attacker.law(Z), rtol=1e-14)


def test_params_path_scaling(helix):
    spec = parse_vary(helix, "params.R*=uniform(0.9, 1.1)")
    sc = apply_all(helix, [spec], [jnp.asarray(1.1)])
    p0 = np.asarray(helix.mission.p_d(jnp.asarray(0.0), jnp.asarray(1e6)))
    p1 = np.asarray(sc.mission.p_d(jnp.asarray(0.0), jnp.asarray(1e6)))
    assert p1[0] == pytest.approx(1.1 * p0[0], rel=1e-6)


def test_unknown_param_names_the_valid_ones(helix):
    with pytest.raises(SweepSpecError, match=r"did you mean 'standoff'.*valid names there: R, climb, standoff, w"):
        parse_vary(helix, "params.standof=uniform(4, 5)")


def test_builtin_scenario_has_no_named_params():
    with pytest.raises(SweepSpecError, match="no named parameters"):
        parse_vary(scenarios.paper(), "params.R=uniform(1, 2)")
