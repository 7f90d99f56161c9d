"""quadguard: attacker-resilient constrained path following of a quadrotor.

Implements Jin & Hu, "Attacker-Resilient Adaptive Path Following of a Quadrotor
with Environment-Aware Dynamic Constraints": the plant, the composite-barrier
controller (as printed and in a working variant), baselines, simulation, metrics
and figures. Importing quadguard turns on JAX float64 (``jax_enable_x64``): every
computation here is double precision.
"""

import jax

jax.config.update("jax_enable_x64", True)

from quadguard import scenarios  # noqa: E402
from quadguard.controllers import CompositeBarrier  # noqa: E402
from quadguard.errors import InfeasibleScenarioError, QuadguardError, ScenarioError  # noqa: E402
from quadguard.scenario import (  # noqa: E402
    Scenario,
    check_feasible,
    feasibility,
)
from quadguard.simulate import SimulationResult, simulate, solve  # noqa: E402

__all__ = [
    "CompositeBarrier",
    "InfeasibleScenarioError",
    "QuadguardError",
    "ScenarioError",
    "Scenario",
    "SimulationResult",
    "check_feasible",
    "feasibility",
    "scenarios",
    "simulate",
    "solve",
]
__version__ = "0.1.0"
