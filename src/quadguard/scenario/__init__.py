"""What a user specifies: the mission, the vehicle, the attacker, the design.

* :mod:`~quadguard.scenario.spec` - the :class:`Scenario` pytree and its parts
  (Mission, Plant, Attacker, Design, InitialConditions), the t = 0 feasibility check;
* :mod:`~quadguard.scenario.rbf` - the RBF network of the design (its centres and widths);
* :mod:`~quadguard.scenario.expr` - the expression language of scenario files;
* :mod:`~quadguard.scenario.builtin` - the built-in scenarios (the paper's Section VI);
* :mod:`~quadguard.scenario.file` - the TOML file format, and :func:`load` for a name
  or a file.

The modules import in that order and never back (docs/architecture.md).
"""

from quadguard.scenario.builtin import BUILTIN, get, paper, paper_actuator_limits, paper_design, paper_mission
from quadguard.scenario.file import load, load_scenario, load_scenario_file
from quadguard.scenario.spec import (
    Attacker,
    AttitudeGains,
    Cylinder,
    Design,
    Feasibility,
    InitialConditions,
    Knowledge,
    Mission,
    Plant,
    PositionGains,
    Scenario,
    SolverSettings,
    check_feasible,
    feasibility,
    initial_path_speed,
    replace,
)

__all__ = [
    "BUILTIN",
    "Attacker",
    "AttitudeGains",
    "Cylinder",
    "Design",
    "Feasibility",
    "InitialConditions",
    "Knowledge",
    "Mission",
    "Plant",
    "PositionGains",
    "Scenario",
    "SolverSettings",
    "check_feasible",
    "feasibility",
    "get",
    "initial_path_speed",
    "load",
    "load_scenario",
    "load_scenario_file",
    "paper",
    "paper_actuator_limits",
    "paper_design",
    "paper_mission",
    "replace",
]
