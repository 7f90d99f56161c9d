"""The stopping events of the continuous-time loop (quadguard.simulate.solve): a run that
leaves the admissible set stops where the first margin reaches 0, and says which one.

The four margins are one real-valued event, their least; which margin ended the run is
read at the event's state. These tests fly a law that ignores the constraints, so the
crossing is the geometry's alone: the vehicle hovers where it starts while its path
parameter runs on, and the path point leaves it."""

import dataclasses
from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

from quadguard.control.base import AbstractController, ControlOutput
from quadguard.scenario import paper
from quadguard.scenario.builtin import paper_Omega_a
from quadguard.simulate import MARGIN_NAMES, simulate


class _HoverState(eqx.Module):
    s: jnp.ndarray


class _Hover(AbstractController):
    """Hover thrust, no torque, and s' = rate: blind to every constraint, and stops on a
    violation as the barrier controllers do."""

    name: ClassVar[str] = "hover (test)"
    terminates_on_violation: ClassVar[bool] = True
    rate: float = 1.0

    def init(self, scenario):
        return _HoverState(s=jnp.zeros(()))

    def __call__(self, t, plant, p_a, state, knowledge):
        F = knowledge.m * knowledge.g
        zero = jnp.zeros(3)
        return ControlOutput(
            F=F, tau=zero, u=jnp.array([0.0, 0.0, 1.0]) * F, Theta_d=zero, s=state.s,
            sdot=jnp.asarray(self.rate), v_d=jnp.asarray(self.rate),
            state_dot=_HoverState(s=jnp.asarray(self.rate)), signals={},
        )


def _margins(result) -> dict[str, np.ndarray]:
    return {k: np.asarray(result.signals[f"margin_{k}"]) for k in MARGIN_NAMES}


@pytest.mark.parametrize(
    "case, expected",
    [
        ("paper", "upper"),  # the path leaves the hovering vehicle: d_e reaches Omega_H
        ("safety bound grows", "safety"),  # Omega_a outgrows d_a first
    ],
)
def test_a_run_stops_where_the_first_margin_reaches_zero_and_names_it(case, expected):
    sc = paper(duration=20.0)
    if case == "safety bound grows":
        sc = dataclasses.replace(sc, mission=dataclasses.replace(sc.mission, Omega_a=lambda s: paper_Omega_a(s) + 4.0 * s))
    result = simulate(sc, _Hover(), check=False)
    assert result.status == "constraint_violated"
    assert result.violation.constraint == expected
    marg = _margins(result)
    # the event's root: the named margin is 0 at the run's last instant, to the root
    # finder's tolerance, and every margin was positive at every saved instant before it
    assert abs(marg[expected][-1]) < 1e-8
    for k in MARGIN_NAMES:
        assert np.all(marg[k][:-1] > 0.0), k
        if k != expected:
            assert marg[k][-1] > 0.0, k
    assert result.t[-1] == pytest.approx(result.violation.t)
    assert 0.0 < result.t[-1] < sc.duration
