"""quadguard: attacker-resilient constrained path following of a quadrotor.

Implements Jin & Hu, "Attacker-Resilient Adaptive Path Following of a Quadrotor
with Environment-Aware Dynamic Constraints": the plant, the composite-barrier
controller (as printed and in a working variant), baselines, simulation, metrics
and figures. Importing quadguard turns on JAX float64 (``jax_enable_x64``): every
computation here is double precision. It also defaults ``EQX_ON_ERROR`` to ``nan``
(see below) so that the compiled closed loop can be served from JAX's persistent
compilation cache.
"""

import os

# equinox's runtime checks (used inside diffrax and optimistix) are host callbacks by
# default, and JAX never writes a program with host callbacks to its persistent
# compilation cache, so every process would recompile the closed loop from scratch.
# With EQX_ON_ERROR=nan a failed check yields NaN instead of raising; quadguard already
# treats a non-finite state as an ending of its own ("non_finite") and integrates with
# throw=False. A value set by the user wins.
os.environ.setdefault("EQX_ON_ERROR", "nan")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

from quadguard import scenario  # noqa: E402
from quadguard.control import CompositeBarrier  # noqa: E402
from quadguard.errors import InfeasibleScenarioError, QuadguardError, ScenarioError  # noqa: E402
from quadguard.scenario import (  # noqa: E402
    Scenario,
    check_feasible,
    feasibility,
)
from quadguard.simulate import SimulationResult, simulate, solve  # noqa: E402

#: quadguard 0.1's name for :mod:`quadguard.scenario` (``load``, ``paper``, the built-ins)
scenarios = scenario

__all__ = [
    "CompositeBarrier",
    "InfeasibleScenarioError",
    "QuadguardError",
    "ScenarioError",
    "Scenario",
    "SimulationResult",
    "check_feasible",
    "feasibility",
    "scenario",
    "scenarios",
    "simulate",
    "solve",
]
__version__ = "0.1.0"
