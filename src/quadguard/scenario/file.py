"""Scenario files: a scenario as TOML data, validated before anything runs.

A scenario file holds everything :class:`~quadguard.scenario.spec.Scenario` holds - the
mission functions ``p_d(s, d_a)``, ``v_d(s, d_a)``, ``Omega_a(s)``,
``Omega_H(s, d_a)``, ``psi_d(t)`` and ``eps``; the plant ``m, J, g, N_1(t), N_2(t)``;
the attacker law ``v_a`` and start; the design gains, adaptation rates and RBF
network; initial conditions and estimates; horizon, solver settings and obstacles.
Functions are expression text in the small language of :mod:`quadguard.scenario.expr`,
compiled to JAX functions (derivatives by autodiff); nothing from a file is ever
executed. The format reference is ``docs/scenario-files.md``.

Checks, in order, each ending in one :class:`~quadguard.errors.ScenarioError` line
``FILE: field a.b.c: what is wrong; allowed: ...``:

1. the file is readable UTF-8 TOML of bounded size;
2. the structure (pydantic v2, ``extra="forbid"``, strict types): unknown keys are
   rejected with the nearest valid name, physical ranges are checked (``m > 0``,
   ``J`` symmetric positive definite, ``eps > 0``, gains and rates ``> 0``, ...);
3. every expression against the whitelist and the variables of its field;
4. every function finite, with finite derivatives, at t = 0;
5. feasibility at t = 0 (``d_a > Omega_a``, ``eps < d_e < Omega_H``,
   ``Omega_H > 2 eps``) and the avoidability of Assumption 2.1 (an
   :class:`~quadguard.errors.InfeasibleScenarioError`; a :class:`ScenarioWarning`
   when it nearly fails).

Public functions: :func:`load_scenario`, :func:`load_scenario_file`,
:func:`build_scenario` (from an already parsed dict), :func:`dump_scenario`, and
:func:`add_parser` for ``quadguard scenario check|show``.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import re
import sys
import tomllib
import typing
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Annotated, Any, Literal, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, ValidationError, field_validator, model_validator
from pydantic_core import PydanticCustomError

from quadguard.model.attacker import PaperAttackerLaw, PursuitAttackerLaw
from quadguard.model.disturbances import CosineDisturbance, ZeroDisturbance
from quadguard.model.rotors import Layout, Mixer, Rotors
from quadguard.errors import InfeasibleScenarioError, ScenarioError
from quadguard.scenario import builtin
from quadguard.scenario.expr import (
    ATTACKER_VARIABLES,
    RESERVED_NAMES,
    Expression,
    ExpressionAttackerLaw,
    ExpressionError,
    VectorExpression,
    reads_variables,
    compile_expression,
    compile_vector,
    expression_params,
)
from quadguard.scenario.rbf import RBFNetwork
from quadguard.scenario.spec import (
    Attacker,
    attacker_velocities,
    AttitudeGains,
    ControlSettings,
    Cylinder,
    Design,
    Feasibility,
    InitialConditions,
    Mission,
    Plant,
    PositionGains,
    Scenario,
    Sensing,
    SolverName,
    Wind,
    SolverSettings,
    check_control,
    control_problem,
    feasibility,
)

#: largest scenario file read, bytes
MAX_FILE_BYTES = 1_000_000
#: most saved time points a file may ask for (duration / save_dt)
MAX_SAVE_POINTS = 2_000_000
#: most RBF nodes
MAX_RBF_NODES = 512
#: most named parameters, obstacles
MAX_PARAMS = 256
MAX_OBSTACLES = 64
#: most attackers in one scenario
MAX_ATTACKERS = 16
#: |sin| of the angle between E_a and E_d below which Assumption 2.1 fails outright
AVOIDABILITY_FAIL = 1e-6

#: the variables each expression field may use
FIELD_VARIABLES: dict[str, tuple[str, ...]] = {
    "mission.p_d": ("s", "d_a"),
    "mission.v_d": ("s", "d_a"),
    "mission.Omega_a": ("s",),
    "mission.Omega_H": ("s", "d_a"),
    "mission.psi_d": ("t",),
    "plant.N1": ("t",),
    "plant.N2": ("t",),
    "attacker.v_a": ATTACKER_VARIABLES,
}
_ALL_VARIABLES = frozenset(v for vs in FIELD_VARIABLES.values() for v in vs)


class ScenarioWarning(UserWarning):
    """A scenario is valid but close to an assumption's limit (e.g. Assumption 2.1)."""


# --- the schema -------------------------------------------------------------------


def _num(allowed: str, **constraints) -> Any:
    return Annotated[float, Field(allow_inf_nan=False, description=allowed, **constraints)]


Finite = _num("a finite number")
Positive = _num("a finite number > 0", gt=0)
NonNegative = _num("a finite number >= 0", ge=0)
Vec3 = Annotated[
    list[Finite], Field(min_length=3, max_length=3, description="a list of 3 finite numbers")
]


def _number_as_text(x):
    """A finite number where an expression is expected is the constant expression."""
    if isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x):
        return repr(x)
    return x


ExprText = Annotated[str, BeforeValidator(_number_as_text), Field(max_length=2000)]


def _expr(variables: tuple[str, ...]) -> Any:
    return Annotated[ExprText, Field(description=f"an expression (string) in {', '.join(variables)}")]


def _expr3(variables: tuple[str, ...]) -> Any:
    return Annotated[
        list[ExprText],
        Field(
            min_length=3,
            max_length=3,
            description=f"a list of 3 expressions (strings) in {', '.join(variables)}",
        ),
    ]


def _fail(problem: str, allowed: str):
    raise PydanticCustomError("quadguard", "{problem}; allowed: {allowed}", {"problem": problem, "allowed": allowed})


class _Table(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)


class MissionTable(_Table):
    """``[mission]``: the path-following task and its dynamic constraints."""

    p_d: _expr3(("s", "d_a"))
    v_d: _expr(("s", "d_a"))
    Omega_a: _expr(("s",)) | None = None  # every attacker's, unless each [[attackers]] gives its own
    Omega_H: _expr(("s", "d_a"))
    psi_d: _expr(("t",)) = "0"
    eps: Positive
    sharpness: Positive = 10.0  # k of the nearest-threat distance (several attackers), 1/m


class RotorsTable(_Table):
    """``[plant.rotors]``: four rotors with allocation, motor lag and per-rotor limits
    (replaces ``F_max`` and ``tau_max``)."""

    layout: Layout = "x"
    arm: Positive
    k_tau: Positive
    time_constant: Positive
    T_max: Positive
    mixer: Mixer = "clip"


class PlantTable(_Table):
    """``[plant]``: the true vehicle."""

    m: Positive
    J: Annotated[
        list[Vec3],
        Field(min_length=3, max_length=3, description="a symmetric positive definite 3 x 3 matrix (3 rows of 3)"),
    ]
    g: Positive = 9.81
    N1: _expr3(("t",)) = ["0", "0", "0"]
    N2: _expr3(("t",)) = ["0", "0", "0"]
    F_max: Annotated[
        float | None, Field(gt=0, allow_inf_nan=False, description="the thrust limit, a finite number of N > 0")
    ] = None
    tau_max: Annotated[
        float | list[Annotated[float, Field(gt=0, allow_inf_nan=False)]] | None,
        Field(description="the torque limit, N m: a finite number > 0, or a list of 3 (roll, pitch, yaw)"),
    ] = None
    rotors: RotorsTable | None = None

    @model_validator(mode="after")
    def _one_actuator_model(self):
        if self.rotors is not None and (self.F_max is not None or self.tau_max is not None):
            _fail(
                "plant has both [plant.rotors] and F_max / tau_max",
                "one actuator model: the rotors' T_max replaces F_max and tau_max (remove them)",
            )
        return self

    @field_validator("tau_max")
    @classmethod
    def _tau_max(cls, tau_max):
        if isinstance(tau_max, list) and len(tau_max) != 3:
            _fail(f"tau_max has {len(tau_max)} entries", "a number > 0 or a list of 3 numbers > 0, N m")
        if isinstance(tau_max, float) and not (math.isfinite(tau_max) and tau_max > 0):
            _fail(f"tau_max = {tau_max}", "a number > 0 or a list of 3 numbers > 0, N m")
        return tau_max

    @field_validator("J")
    @classmethod
    def _spd(cls, J):
        A = np.asarray(J, dtype=float)
        if not np.allclose(A, A.T, rtol=1e-12, atol=1e-15):
            _fail("J is not symmetric", "a symmetric positive definite 3 x 3 matrix, kg m^2")
        eig = np.linalg.eigvalsh(A)
        if not eig.min() > 0:
            _fail(
                f"J is not positive definite (smallest eigenvalue {eig.min():.4g})",
                "a symmetric positive definite 3 x 3 matrix, kg m^2",
            )
        return J


class AttackerTable(_Table):
    """``[attacker]``, or one entry of ``[[attackers]]``: an attacker law
    ``p_a' = v_a(Z_a)``, its start and (optionally) its own safety bound."""

    v_a: _expr3(ATTACKER_VARIABLES)
    p_a0: Vec3
    Omega_a: _expr(("s",)) | None = None  # d_a,i > Omega_a,i(s); default: [mission] Omega_a


class PositionGainsTable(_Table):
    """``[design.position]``: gains and adaptation rates of eqs 18, 24, 27, 29-31."""

    K_e: Positive
    K_a: Positive
    K_v: Positive
    K_s: Positive
    n_delta_a: Positive
    sigma_delta_a: Positive
    n_wa: Positive
    sigma_wa: Positive
    n_mu_m: Positive
    sigma_mu_m: Positive


class AttitudeGainsTable(_Table):
    """``[design.attitude]``: gains and adaptation rates of eqs 40-43, 60."""

    K_Theta: Positive
    nu: Positive
    K_omega: Positive
    n_rho_J: Positive
    sigma_rho_J: Positive
    n_mu_J: Positive
    sigma_mu_J: Positive


class RBFTable(_Table):
    """``[design.rbf]``: centres ``nu_k`` (rows) and widths ``zeta_k``."""

    nu: Annotated[
        list[Vec3],
        Field(min_length=1, max_length=MAX_RBF_NODES, description="a list of n centres, each 3 finite numbers"),
    ]
    zeta: Annotated[
        list[Positive],
        Field(min_length=1, max_length=MAX_RBF_NODES, description="a list of n widths > 0, one per centre"),
    ]

    @model_validator(mode="after")
    def _same_n(self):
        if len(self.zeta) != len(self.nu):
            _fail(
                f"{len(self.nu)} centres nu but {len(self.zeta)} widths zeta",
                "one width zeta_k per centre nu_k",
            )
        return self


class DesignTable(_Table):
    """``[design]``: controller constants."""

    eps_r: Positive
    position: PositionGainsTable
    attitude: AttitudeGainsTable
    rbf: RBFTable


class InitialTable(_Table):
    """``[initial]``: initial state and adaptive estimates."""

    p0: Vec3
    v0: Vec3 = [0.0, 0.0, 0.0]
    Theta0: Vec3 = [0.0, 0.0, 0.0]
    omega0: Vec3 = [0.0, 0.0, 0.0]
    s0: Finite = 0.0
    sdot0: Finite | None = None
    W_hat0: Annotated[
        list[Vec3] | None, Field(description="n rows of 3 finite numbers (n = number of RBF centres)")
    ] = None
    delta_hat0: NonNegative = 0.0
    mu_m_hat0: NonNegative = 0.0
    mu_J_hat0: NonNegative = 0.0
    rho_J_hat0: Positive = 1.0

    @field_validator("Theta0")
    @classmethod
    def _attitude_range(cls, Theta0):
        for i, name in enumerate(("roll phi", "pitch theta")):
            if not abs(Theta0[i]) < math.pi / 2:
                _fail(
                    f"initial {name} = {Theta0[i]:.4g} rad is outside the Euler-angle chart",
                    "|phi|, |theta| < pi/2 rad",
                )
        return Theta0


_SOLVER_DEFAULTS = SolverSettings()


class SolverTable(_Table):
    """``[solver]``: the ODE solver and its step-size control (defaults: ``SolverSettings()``)."""

    solver: SolverName = _SOLVER_DEFAULTS.solver
    rtol: Annotated[float, Field(gt=0, lt=1, allow_inf_nan=False, description="a number in (0, 1)")] = (
        _SOLVER_DEFAULTS.rtol
    )
    atol: Positive = _SOLVER_DEFAULTS.atol
    dt0: Positive = _SOLVER_DEFAULTS.dt0
    max_steps: Annotated[int, Field(gt=0, le=100_000_000, description="an integer in 1 .. 10^8")] = (
        _SOLVER_DEFAULTS.max_steps
    )
    dtmin: Positive = _SOLVER_DEFAULTS.dtmin
    save_dt: Positive = _SOLVER_DEFAULTS.save_dt

    @model_validator(mode="after")
    def _steps(self):
        if not self.dtmin <= self.dt0:
            _fail(f"dtmin = {self.dtmin:g} s exceeds dt0 = {self.dt0:g} s", "dtmin <= dt0")
        return self


#: a PRNG seed
Seed = Annotated[int, Field(ge=0, lt=2**32, description="an integer in 0 .. 2^32 - 1")]
#: the six parameters of Dryden turbulence
TURBULENCE = ("sigma_u", "sigma_v", "sigma_w", "L_u", "L_v", "L_w")


class ControlTable(_Table):
    """``[control]``: how the controller is executed (omit it for continuous control)."""

    rate_hz: Annotated[float, Field(gt=0, le=1e5, allow_inf_nan=False, description="a rate in Hz in (0, 1e5]")] | None = None
    substeps: Annotated[int, Field(ge=1, le=1000, description="an integer in 1 .. 1000")] = 1


class SensingTable(_Table):
    """``[sensing]``: measurement noise (standard deviations) and delay; needs ``[control] rate_hz``."""

    sigma_p: NonNegative = 0.0
    sigma_v: NonNegative = 0.0
    sigma_Theta: NonNegative = 0.0
    sigma_omega: NonNegative = 0.0
    sigma_p_a: NonNegative = 0.0
    delay_s: NonNegative = 0.0
    seed: Seed = 0


class WindTable(_Table):
    """``[wind]``: steady wind plus Dryden turbulence through a drag force; needs ``[control] rate_hz``.

    The turbulence is given by ``intensity`` (and ``altitude_m``), MIL-F-8785C, or by its
    six parameters; not both."""

    intensity: Literal["none", "light", "moderate", "severe"] | None = None
    altitude_m: Positive = 10.0
    sigma_u: NonNegative | None = None
    sigma_v: NonNegative | None = None
    sigma_w: NonNegative | None = None
    L_u: Positive | None = None
    L_v: Positive | None = None
    L_w: Positive | None = None
    steady: Annotated[list[Finite], Field(min_length=3, max_length=3, description="a list of 3 finite numbers, m/s")] = [0.0, 0.0, 0.0]
    airspeed: Positive = 2.0
    drag: NonNegative = 0.25
    gust_scale: NonNegative = 1.0
    seed: Seed = 0

    @model_validator(mode="after")
    def _one_turbulence(self):
        explicit = [k for k in TURBULENCE if getattr(self, k) is not None]
        if self.intensity is not None and explicit:
            _fail(f"wind has both intensity and {', '.join(explicit)}", "either intensity (with altitude_m) or the six sigma_*, L_*")
        if explicit and len(explicit) != 6:
            missing = [k for k in TURBULENCE if k not in explicit]
            _fail(f"wind gives {', '.join(explicit)} but not {', '.join(missing)}", "all six of sigma_u, sigma_v, sigma_w, L_u, L_v, L_w")
        return self

    def build(self) -> Wind:
        common = dict(steady=self.steady, airspeed=self.airspeed, drag=self.drag, gust_scale=self.gust_scale, seed=self.seed)
        if self.intensity not in (None, "none"):
            return Wind.dryden(self.intensity, self.altitude_m, **common)
        if self.sigma_u is not None:
            return Wind(**{k: getattr(self, k) for k in TURBULENCE}, **common)
        return Wind(**common)


class CylinderTable(_Table):
    """``[[obstacles]]``: a vertical cylinder (drawn in figures, reported as clearance)."""

    centre: Annotated[list[Finite], Field(min_length=2, max_length=2, description="a list of 2 finite numbers (x, y), m")]
    radius: Positive
    z_min: Finite
    z_max: Finite

    @model_validator(mode="after")
    def _z(self):
        if not self.z_min < self.z_max:
            _fail(f"z_min = {self.z_min:g} is not below z_max = {self.z_max:g}", "z_min < z_max")
        return self


class ScenarioTable(_Table):
    """The whole file."""

    name: Annotated[str, Field(min_length=1, max_length=100, pattern=r"^[A-Za-z0-9_.-]+$", description="a name of letters, digits, _ . -")] | None = None
    description: Annotated[str, Field(max_length=2000)] = ""
    duration: Annotated[float, Field(gt=0, allow_inf_nan=False, description="the horizon, a number of seconds > 0")]
    params: Annotated[dict[str, Finite], Field(max_length=MAX_PARAMS, description="a table of name = finite number")] = {}
    mission: MissionTable
    plant: PlantTable
    attacker: AttackerTable | None = None
    attackers: Annotated[list[AttackerTable], Field(max_length=MAX_ATTACKERS)] = []
    design: DesignTable
    initial: InitialTable
    solver: SolverTable = SolverTable()
    control: ControlTable = ControlTable()
    sensing: SensingTable | None = None
    wind: WindTable | None = None
    obstacles: Annotated[list[CylinderTable], Field(max_length=MAX_OBSTACLES)] = []
    sweep: Annotated[dict[str, Any] | None, Field(description="a table of PATH = distribution string")] = None

    @field_validator("params")
    @classmethod
    def _param_names(cls, params):
        for k in params:
            if not k.isidentifier() or not k.isascii() or k.startswith("_"):
                _fail(f"parameter name '{k}' is not a plain identifier", "names of letters, digits and _, not starting with _ or a digit")
            if k in RESERVED_NAMES or k in _ALL_VARIABLES:
                _fail(
                    f"parameter name '{k}' is taken by a function, constant or variable",
                    "names other than " + ", ".join(sorted(RESERVED_NAMES | _ALL_VARIABLES)),
                )
        return params

    @field_validator("sweep")
    @classmethod
    def _sweep(cls, sweep):
        if sweep is None:
            return None
        return _flatten_sweep(sweep, "")

    @model_validator(mode="after")
    def _attackers(self):
        if (self.attacker is None) == (not self.attackers):
            _fail(
                "the scenario has " + ("both [attacker] and [[attackers]]" if self.attacker is not None else "no attacker"),
                "one [attacker] table, or an [[attackers]] list of them",
            )
        missing = [i + 1 for i, a in enumerate(self.attacker_tables) if a.Omega_a is None]
        if self.mission.Omega_a is None and missing:
            _fail(
                f"no safety bound for attacker(s) {', '.join(map(str, missing))}: [mission] has no Omega_a",
                "Omega_a in [mission] (for every attacker), or in each attacker's table",
            )
        return self

    @property
    def attacker_tables(self) -> list[AttackerTable]:
        return [self.attacker] if self.attacker is not None else list(self.attackers)

    @model_validator(mode="after")
    def _horizon(self):
        n = self.duration / self.solver.save_dt
        if n > MAX_SAVE_POINTS:
            _fail(
                f"duration / solver.save_dt = {n:.3g} saved points",
                f"at most {MAX_SAVE_POINTS} saved points (raise solver.save_dt or shorten the run)",
            )
        sensing = None if self.sensing is None else Sensing()
        wind = None if self.wind is None else Wind()
        problem = control_problem(ControlSettings(**self.control.model_dump()), self.duration, self.solver.save_dt, sensing, wind)
        if problem is not None:
            _fail(*problem)
        if self.sensing is not None:
            k = self.sensing.delay_s * self.control.rate_hz
            if abs(k - round(k)) > 1e-9 * max(1.0, k):
                _fail(
                    f"sensing.delay_s = {self.sensing.delay_s:g} s is {k:.6g} sample periods at {self.control.rate_hz:g} Hz",
                    f"a whole number of periods (multiples of {1 / self.control.rate_hz:g} s)",
                )
        if self.initial.W_hat0 is not None and len(self.initial.W_hat0) != len(self.design.rbf.nu):
            _fail(
                f"initial.W_hat0 has {len(self.initial.W_hat0)} rows but there are {len(self.design.rbf.nu)} RBF centres",
                "initial.W_hat0 with one row of 3 per RBF centre, or omit it for zeros",
            )
        return self


def _flatten_sweep(table: Mapping, prefix: str, depth: int = 0) -> dict[str, str]:
    out: dict[str, str] = {}
    if depth > 8:
        _fail(f"sweep table nested too deep at '{prefix}'", "PATH = 'distribution' entries")
    for k, v in table.items():
        path = f"{prefix}.{k}" if prefix else k
        if isinstance(v, Mapping):
            out.update(_flatten_sweep(v, path, depth + 1))
        elif isinstance(v, str):
            out[path] = v
        else:
            _fail(
                f"sweep entry '{path}' is {_describe_input(v)}, not a string",
                "PATH = \"distribution\" strings, e.g. \"plant.m\" = \"uniform(3.5, 4.5)\"",
            )
    return out


# --- turning pydantic's errors into one line --------------------------------------


def _unwrap_model(annotation) -> type[BaseModel] | None:
    """The BaseModel class inside ``annotation`` (through Annotated, Optional, list)."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return annotation
    for arg in typing.get_args(annotation):
        found = _unwrap_model(arg)
        if found is not None:
            return found
    return None


def _walk(loc: tuple) -> tuple[type[BaseModel] | None, Any]:
    """(innermost model reached, FieldInfo of the last named field) along ``loc``."""
    model: type[BaseModel] | None = ScenarioTable
    info = None
    for part in loc:
        if isinstance(part, int):
            continue
        if model is None or part not in model.model_fields:
            break
        info = model.model_fields[part]
        model = _unwrap_model(info.annotation)
        if model is None:
            break
    return model, info


def _container(loc: tuple) -> type[BaseModel] | None:
    model: type[BaseModel] | None = ScenarioTable
    for part in loc:
        if isinstance(part, int):
            continue
        if model is None or part not in model.model_fields:
            return None
        model = _unwrap_model(model.model_fields[part].annotation)
    return model


def _path(loc: tuple) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += ("." if out else "") + str(part)
    return out or "(top level)"


def _describe_input(x) -> str:
    if isinstance(x, bool):
        return f"the boolean {str(x).lower()}"
    if isinstance(x, str):
        shown = x if len(x) <= 30 else x[:27] + "..."
        return f"the string {shown!r}"
    if isinstance(x, (int, float)):
        return f"the number {x!r}"
    if isinstance(x, Mapping):
        return "a table"
    if isinstance(x, list):
        return f"a list of {len(x)} item(s)"
    return f"a {type(x).__name__}"


def _allowed_for(loc: tuple, fallback: str) -> str:
    _, info = _walk(loc)
    if info is not None and info.description:
        return info.description
    return fallback


def _keys_of(model: type[BaseModel]) -> list[str]:
    return list(model.model_fields)


def _one_line(err: dict) -> str:
    """``field a.b.c: what is wrong; allowed: ...`` for one pydantic error."""
    loc = tuple(err["loc"])
    typ = err["type"]
    inp = err.get("input")
    ctx = err.get("ctx") or {}
    path = _path(loc)
    if typ == "quadguard":
        return f"field {path}: {err['msg']}"
    if typ == "extra_forbidden":
        parent = _container(loc[:-1])
        keys = _keys_of(parent) if parent is not None else []
        key = str(loc[-1])
        near = difflib.get_close_matches(key, keys, n=1, cutoff=0.6) or difflib.get_close_matches(
            key.lower(), [k.lower() for k in keys], n=1, cutoff=0.6
        )
        if near and near[0] not in keys:
            near = [k for k in keys if k.lower() == near[0]]
        hint = f" (did you mean '{near[0]}'?)" if near else ""
        return f"field {path}: unknown key '{key}'{hint}; allowed: {', '.join(keys)}"
    if typ == "missing":
        parent = _container(loc[:-1])
        sub = _container(loc)
        if sub is not None and sub is not parent:
            keys = ", ".join(_keys_of(sub))
            return f"field {path}: missing section [{path}]; allowed: a table with keys {keys}"
        return f"field {path}: missing required key '{loc[-1]}'; allowed: {_allowed_for(loc, 'see docs/scenario-files.md')}"
    allowed = _allowed_for(loc, "see docs/scenario-files.md")
    if typ in ("float_type", "float_parsing", "int_type", "int_parsing", "int_from_float"):
        want = "an integer" if typ.startswith("int") else "a number"
        return f"field {path}: expected {want}, got {_describe_input(inp)}; allowed: {allowed}"
    if typ == "finite_number":
        return f"field {path}: {inp!r} is not a finite number; allowed: {allowed}"
    if typ in ("greater_than", "greater_than_equal", "less_than", "less_than_equal"):
        sym = {"greater_than": ">", "greater_than_equal": ">=", "less_than": "<", "less_than_equal": "<="}[typ]
        bound = next(iter(ctx.values()), "?")
        return f"field {path}: {inp!r} is out of range (must be {sym} {bound}); allowed: {allowed}"
    if typ in ("string_type", "string_too_long", "string_pattern_mismatch", "string_too_short"):
        what = {
            "string_type": f"expected a string, got {_describe_input(inp)}",
            "string_too_long": f"text longer than {ctx.get('max_length')} characters",
            "string_too_short": "empty text",
            "string_pattern_mismatch": f"{_describe_input(inp)} has characters outside the allowed set",
        }[typ]
        return f"field {path}: {what}; allowed: {allowed}"
    if typ in ("list_type", "too_short", "too_long"):
        what = f"expected a list, got {_describe_input(inp)}" if typ == "list_type" else f"{_describe_input(inp)}"
        return f"field {path}: {what}; allowed: {allowed}"
    if typ in ("model_type", "dict_type", "model_attributes_type"):
        sub = _container(loc)
        keys = f"a table with keys {', '.join(_keys_of(sub))}" if sub is not None else allowed
        return f"field {path}: expected a table, got {_describe_input(inp)}; allowed: {keys}"
    if typ == "literal_error":
        return f"field {path}: {_describe_input(inp)} is not a choice; allowed: {ctx.get('expected', allowed)}"
    return f"field {path}: {err.get('msg', 'invalid value')}; allowed: {allowed}"


def _single_line(text: str) -> str:
    return " ".join(text.split())


# --- building a Scenario ----------------------------------------------------------


def _distance_variables(n: int) -> tuple[str, ...]:
    """The variables of p_d, v_d and Omega_H with ``n`` attackers: ``s``, the nearest-threat
    distance ``d_a``, and (for several) each attacker's, ``d_a[1] ... d_a[n]``."""
    return ("s", "d_a") + (tuple(f"d_a[{i + 1}]" for i in range(n)) if n > 1 else ())


class EachDistance(eqx.Module):
    """A mission expression of ``s, d_a, d_a[1], ..., d_a[N]`` called as ``f(s, d_a, d)``
    (``Mission.each_distance``), ``d`` the vector of the attackers' distances."""

    f: Any

    def __call__(self, s, d_a, d):
        return self.f(s, d_a, *(d[i] for i in range(d.shape[0])))


def _compile_fields(table: ScenarioTable, source: str) -> dict[str, Any]:
    params = dict(table.params)
    mi, pl = table.mission, table.plant
    attackers = table.attacker_tables
    n = len(attackers)
    distance_vars = _distance_variables(n)
    variables = {**FIELD_VARIABLES, "mission.p_d": distance_vars, "mission.v_d": distance_vars, "mission.Omega_H": distance_vars}

    def vec(texts, key, field=None):
        try:
            return compile_vector(texts, variables[key], params, field=field or key)
        except ExpressionError as exc:
            raise exc.located(source=source) from None

    def one(text, key, field=None):
        try:
            return compile_expression(text, variables[key], params, field=field or key)
        except ExpressionError as exc:
            raise exc.located(source=source) from None

    def name(i, key):
        return f"attacker.{key}" if table.attacker is not None else f"attackers[{i}].{key}"

    mission = {"p_d": vec(mi.p_d, "mission.p_d"), "v_d": one(mi.v_d, "mission.v_d"), "Omega_H": one(mi.Omega_H, "mission.Omega_H")}
    each = n > 1 and any(
        reads_variables(c.tree, frozenset(range(2, len(distance_vars))))
        for f in mission.values()
        for c in (f.components if isinstance(f, VectorExpression) else (f,))
    )
    if each:  # called f(s, d_a, d): the nearest-threat distance, and every attacker's
        mission = {k: EachDistance(f) for k, f in mission.items()}
    elif n > 1:  # no single attacker's distance named: f(s, d_a) of the nearest threat, as with one
        variables.update({k: ("s", "d_a") for k in ("mission.p_d", "mission.v_d", "mission.Omega_H")})
        mission = {"p_d": vec(mi.p_d, "mission.p_d"), "v_d": one(mi.v_d, "mission.v_d"), "Omega_H": one(mi.Omega_H, "mission.Omega_H")}
    shared = None if mi.Omega_a is None else one(mi.Omega_a, "mission.Omega_a")
    bounds = tuple(shared if a.Omega_a is None else one(a.Omega_a, "mission.Omega_a", name(i, "Omega_a")) for i, a in enumerate(attackers))
    return {
        **mission,
        "each_distance": each,
        "Omega_a": bounds[0] if n == 1 else (shared if all(a.Omega_a is None for a in attackers) else bounds),
        "psi_d": one(mi.psi_d, "mission.psi_d"),
        "N1": vec(pl.N1, "plant.N1"),
        "N2": vec(pl.N2, "plant.N2"),
        "v_a": tuple(ExpressionAttackerLaw(vec(a.v_a, "attacker.v_a", name(i, "v_a"))) for i, a in enumerate(attackers)),
    }


def _to_scenario(table: ScenarioTable, fns: dict[str, Any], default_name: str) -> Scenario:
    mi, pl, de, ic, so = table.mission, table.plant, table.design, table.initial, table.solver
    arr = lambda x: jnp.asarray(np.asarray(x, dtype=np.float64))  # noqa: E731
    return Scenario(
        name=table.name or default_name,
        description=table.description,
        mission=Mission(
            p_d=fns["p_d"],
            v_d=fns["v_d"],
            Omega_a=fns["Omega_a"],
            Omega_H=fns["Omega_H"],
            psi_d=fns["psi_d"],
            eps=mi.eps,
            sharpness=mi.sharpness,
            each_distance=fns["each_distance"],
        ),
        plant=Plant(
            m=pl.m,
            J=arr(pl.J),
            g=pl.g,
            N1=fns["N1"],
            N2=fns["N2"],
            F_max=float("inf") if pl.F_max is None else pl.F_max,
            tau_max=float("inf") if pl.tau_max is None else arr(pl.tau_max),
            rotors=None if pl.rotors is None else Rotors(**pl.rotors.model_dump()),
        ),
        attackers=tuple(Attacker(law=law, p_a0=arr(a.p_a0)) for law, a in zip(fns["v_a"], table.attacker_tables)),
        design=Design(
            position=PositionGains(**de.position.model_dump()),
            attitude=AttitudeGains(**de.attitude.model_dump()),
            eps_r=de.eps_r,
            rbf=RBFNetwork(nu=arr(de.rbf.nu), zeta=arr(de.rbf.zeta)),
        ),
        initial=InitialConditions(
            p0=arr(ic.p0),
            v0=arr(ic.v0),
            Theta0=arr(ic.Theta0),
            omega0=arr(ic.omega0),
            s0=ic.s0,
            sdot0=None if ic.sdot0 is None else jnp.asarray(ic.sdot0, dtype=jnp.float64),
            W_hat0=None if ic.W_hat0 is None else arr(ic.W_hat0),
            delta_hat0=ic.delta_hat0,
            mu_m_hat0=ic.mu_m_hat0,
            mu_J_hat0=ic.mu_J_hat0,
            rho_J_hat0=ic.rho_J_hat0,
        ),
        duration=float(table.duration),
        solver=SolverSettings(**so.model_dump()),
        control=ControlSettings(**table.control.model_dump()),
        wind=None if table.wind is None else table.wind.build(),
        sensing=None
        if table.sensing is None
        else Sensing(
            **table.sensing.model_dump(exclude={"delay_s"}),
            delay_samples=int(round(table.sensing.delay_s * table.control.rate_hz)),
        ),
        obstacles=tuple(
            Cylinder(centre=arr(c.centre), radius=c.radius, z_min=c.z_min, z_max=c.z_max) for c in table.obstacles
        ),
    )


def _check_finite_at_start(sc: Scenario, source: str) -> None:
    """Every function finite, and the mission functions' derivatives finite, at t = 0."""
    ic, mi = sc.initial, sc.mission
    s0 = jnp.asarray(ic.s0, dtype=jnp.float64)
    p_a0 = sc.p_a0
    Z_a = ic.p0 - p_a0
    d = jnp.linalg.norm(Z_a, axis=-1)
    t0 = jnp.asarray(0.0)
    n = sc.n_attackers
    at = f"at t = 0 (s = {float(s0):.4g}, d_a = {', '.join(f'{float(x):.4g}' for x in d)})"
    label = (lambda i: "attacker") if n == 1 else (lambda i: f"attackers[{i}]")
    checks = [
        ("mission.p_d", lambda s, d_: mi.path(s, d_), (s0, d), True),
        ("mission.v_d", lambda s, d_: mi.speed(s, d_), (s0, d), True),
        ("mission.Omega_a", lambda s: mi.bounds_a(s, n), (s0,), True),
        ("mission.Omega_H", lambda s, d_: mi.bound_H(s, d_), (s0, d), True),
        ("mission.psi_d", mi.psi_d, (t0,), True),
        ("plant.N1", sc.plant.N1, (t0,), False),
        ("plant.N2", sc.plant.N2, (t0,), False),
    ]
    velocities = attacker_velocities(sc.attackers, ic.p0, p_a0)
    checks += [(f"{label(i)}.v_a", lambda i=i: velocities[i], (), False) for i in range(n)]
    allowed = "expressions that are finite, with finite derivatives, along the run"
    for field, fn, args, differentiate in checks:
        value = np.asarray(fn(*args))
        if not np.all(np.isfinite(value)):
            raise ScenarioError(f"{source}: field {field}: evaluates to {value.tolist()} {at}; allowed: {allowed}")
        if differentiate:
            jac = jax.jacfwd(fn, argnums=tuple(range(len(args))))(*args)
            if not all(np.all(np.isfinite(np.asarray(j))) for j in jax.tree_util.tree_leaves(jac)):
                raise ScenarioError(f"{source}: field {field}: its derivative is not finite {at}; allowed: {allowed}")


def _feasibility_problems(feas: Feasibility) -> list[str]:
    problems = list(feas.problems)
    for i, sine in enumerate(feas.sine_i):
        if sine < AVOIDABILITY_FAIL and not problems:
            who = "" if len(feas.sine_i) == 1 else f" for attacker {i + 1}"
            problems.append(
                f"Assumption 2.1 fails at t = 0{who}: the directions to the attacker and to p_d are collinear "
                f"(|sin angle| = {sine:.3g}); move p0, p_a0 or the path start"
            )
    return problems


def build_scenario(
    data: Mapping[str, Any], source: str = "<scenario>", *, check: bool = True, default_name: str = "scenario"
) -> tuple[Scenario, dict[str, str] | None]:
    """A validated :class:`Scenario` (and the raw ``[sweep]`` table) from parsed TOML data.

    Args:
        data: the file's content as a dict (what ``tomllib.load`` returns).
        source: the file name, for error messages.
        check: check feasibility at t = 0 (else only structure, expressions and
            finiteness).
        default_name: the scenario's name when the data has no ``name``.

    Raises:
        ScenarioError: one line naming the file, the field, what is wrong and what is
            allowed; :class:`~quadguard.errors.InfeasibleScenarioError` for t = 0.
    """
    if not isinstance(data, Mapping):
        raise ScenarioError(f"{source}: expected a table at the top level, got {_describe_input(data)}")
    try:
        table = ScenarioTable.model_validate(dict(data))
    except ValidationError as exc:
        # an unknown key first: a typo also makes the intended key "missing"
        errors = sorted(exc.errors(), key=lambda e: {"extra_forbidden": 0, "missing": 2}.get(e["type"], 1))
        more = f" ({len(errors) - 1} more problem(s) after this one)" if len(errors) > 1 else ""
        raise ScenarioError(_single_line(f"{source}: {_one_line(errors[0])}{more}")) from None
    fns = _compile_fields(table, source)
    try:
        sc = _to_scenario(table, fns, default_name)
    except (ValueError, TypeError) as exc:  # a core __check_init__
        raise ScenarioError(_single_line(f"{source}: {exc}")) from None
    _check_finite_at_start(sc, source)
    if check:
        feas = feasibility(sc)
        problems = _feasibility_problems(feas)
        if problems:
            raise InfeasibleScenarioError(_single_line(f"{source}: infeasible at t = 0: " + "; ".join(problems)))
        for w in feas.warnings:
            warnings.warn(f"{source}: {w}", ScenarioWarning, stacklevel=3)
    return sc, table.sweep


def _read_toml(path: Path) -> dict[str, Any]:
    source = str(path)
    try:
        with open(path, "rb") as f:
            raw = f.read(MAX_FILE_BYTES + 1)
    except FileNotFoundError:
        raise ScenarioError(f"{source}: no such scenario file") from None
    except IsADirectoryError:
        raise ScenarioError(f"{source}: is a folder, not a scenario file") from None
    except OSError as exc:
        raise ScenarioError(f"{source}: cannot read the file ({exc.strerror})") from None
    if len(raw) > MAX_FILE_BYTES:
        raise ScenarioError(f"{source}: file is larger than {MAX_FILE_BYTES} bytes; allowed: scenario files up to 1 MB")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ScenarioError(f"{source}: not UTF-8 text (byte {exc.start}); allowed: a UTF-8 TOML file") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(_single_line(f"{source}: not valid TOML: {exc}")) from None
    except (RecursionError, MemoryError):
        raise ScenarioError(f"{source}: not valid TOML: nested too deeply") from None


class ScenarioFile(NamedTuple):
    """What :func:`load_scenario_file` returns."""

    scenario: Scenario
    sweep: dict[str, str] | None  # the raw [sweep] table, PATH -> distribution text


def load_scenario_file(path: str | Path, *, check: bool = True) -> ScenarioFile:
    """Read, validate and build a scenario file, with its optional ``[sweep]`` table.

    The ``[sweep]`` table is returned flattened to ``{"plant.m": "uniform(3, 5)"}``
    (nested TOML tables become dotted paths); its strings are not interpreted here.

    Raises:
        ScenarioError: one line, ``FILE: field a.b.c: what is wrong; allowed: ...``.
    """
    path = Path(path)
    data = _read_toml(path)
    default_name = re.sub(r"[^A-Za-z0-9_.-]", "_", path.stem)[:100] or "scenario"
    sc, sweep = build_scenario(data, str(path), check=check, default_name=default_name)
    return ScenarioFile(sc, sweep)


def load_scenario(path: str | Path) -> Scenario:
    """A scenario file as a :class:`Scenario`, feasible at t = 0 (else a
    :class:`~quadguard.errors.ScenarioError`)."""
    return load_scenario_file(path).scenario


# --- writing a Scenario as TOML ---------------------------------------------------


def _toml_str(s: str) -> str:
    out = ['"']
    for ch in s:
        if ch == '"':
            out.append('\\"')
        elif ch == "\\":
            out.append("\\\\")
        elif ch == "\n":
            out.append("\\n")
        elif ch == "\t":
            out.append("\\t")
        elif ch == "\r":
            out.append("\\r")
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04x}")
        else:
            out.append(ch)
    out.append('"')
    return "".join(out)


def _toml_float(x, what: str) -> str:
    arr = np.asarray(x)
    if arr.shape != ():
        raise ScenarioError(f"cannot write {what}: expected a scalar, got shape {arr.shape} (a batched scenario?)")
    v = float(arr)
    if not math.isfinite(v):
        raise ScenarioError(f"cannot write {what}: {v} is not finite")
    return repr(v)


def _toml_vec(x, what: str, shape: tuple[int, ...]) -> str:
    arr = np.asarray(x, dtype=np.float64)
    if arr.shape != shape and not (len(shape) == 2 and shape[0] < 0 and arr.ndim == 2 and arr.shape[1] == shape[1]):
        raise ScenarioError(f"cannot write {what}: expected shape {shape}, got {arr.shape} (a batched scenario?)")
    if arr.ndim == 1:
        return "[" + ", ".join(_toml_float(v, what) for v in arr) + "]"
    return "[" + ", ".join(_toml_vec(row, what, row.shape) for row in arr) + "]"


def _limit_lines(pl) -> list[str]:
    """``F_max`` / ``tau_max`` lines of ``[plant]`` (none for an unlimited actuator)."""
    out = []
    if math.isfinite(float(np.asarray(pl.F_max))):
        out.append(f"F_max = {_toml_float(pl.F_max, 'plant.F_max')}  # thrust limit, N (unknown to the controller)")
    tau = np.asarray(pl.tau_max, dtype=np.float64)
    if np.all(np.isfinite(tau)):
        out.append(f"tau_max = {_toml_vec(tau, 'plant.tau_max', (3,))}  # torque limits, N m (unknown to the controller)")
    return out


def _rotor_lines(pl) -> list[str]:
    """The ``[plant.rotors]`` table (none without a rotor model)."""
    r = pl.rotors
    if r is None:
        return []
    f = _toml_float
    return [
        "",
        "[plant.rotors]  # allocation, motor lag, per-rotor limits (unknown to the controller)",
        f"layout = {_toml_str(r.layout)}",
        f"arm = {f(r.arm, 'plant.rotors.arm')}  # m",
        f"k_tau = {f(r.k_tau, 'plant.rotors.k_tau')}  # yaw moment per N of thrust, m",
        f"time_constant = {f(r.time_constant, 'plant.rotors.time_constant')}  # motor lag, s",
        f"T_max = {f(r.T_max, 'plant.rotors.T_max')}  # thrust of one rotor, N",
        f"mixer = {_toml_str(r.mixer)}  # (F, tau) to rotor commands: clip; priority (thrust, roll-pitch, yaw); uniform (thrust, then the torque as a whole)",
    ]


def _toml_strs(texts) -> str:
    return "[" + ", ".join(_toml_str(t) for t in texts) + "]"


def _coef(x) -> str:
    return repr(float(np.asarray(x)))


def _plus(terms: list[str]) -> str:
    """Join signed terms ``["0.3", "-0.15/(d_a + 1)"]`` as ``0.3 - 0.15/(d_a + 1)``."""
    out = terms[0] if terms else "0"
    for t in terms[1:]:
        out += f" - {t[1:]}" if t.startswith("-") else f" + {t}"
    return out


def _builtin_sources() -> dict[Any, tuple[str, ...]]:
    """Expression text of the built-in scenarios' Python mission functions."""

    return {
        builtin.paper_p_d: (
            "0.25*s + 0.85/d_a + 0.6",
            "3.5*sin(0.2*s) + 0.85/d_a + 0.6",
            "-0.4*s + 1.15/d_a + 2.5",
        ),
        builtin.paper_v_d: ("1.5 - exp(-0.5*s) + 2.0/d_a",),
        builtin.paper_Omega_a: ("2.0 - exp(-0.1*s)",),
        builtin.paper_Omega_H: ("7.1*exp(-0.13*s) - 4.5/d_a + 1.0",),
        builtin.zero_yaw: ("0",),
    }


def _sources(fn, what: str, n: int) -> tuple[str, ...]:
    """The expression text of a scenario function, one string per component."""
    if isinstance(fn, EachDistance):
        return _sources(fn.f, what, n)
    if isinstance(fn, Expression):
        out: tuple[str, ...] = (fn.source,)
    elif isinstance(fn, VectorExpression):
        out = fn.sources
    elif isinstance(fn, ExpressionAttackerLaw):
        out = fn.v_a.sources
    elif isinstance(fn, CosineDisturbance):
        amp = np.asarray(fn.amplitude, dtype=np.float64)
        freq = np.asarray(fn.frequency, dtype=np.float64)
        if amp.shape != (3,) or freq.shape != (3,):
            raise ScenarioError(f"cannot write {what}: amplitude and frequency must be 3-vectors")
        out = tuple("0" if a == 0 else f"{_coef(a)}*cos({_coef(w)}*t)" for a, w in zip(amp, freq))
    elif isinstance(fn, ZeroDisturbance):
        out = ("0", "0", "0")
    elif isinstance(fn, PaperAttackerLaw):
        c, a, b = (np.broadcast_to(np.asarray(v, dtype=np.float64), (3,)) for v in (fn.c, fn.a, fn.b))
        w = _coef(fn.frequency)
        comps = []
        for i in range(3):
            terms = [_coef(c[i])]
            if a[i] != 0:
                terms.append(f"{_coef(a[i])}*sin({w}*d_a)")
            if b[i] != 0:
                terms.append(f"{_coef(b[i])}*cos({w}*d_a)")
            if i == 2 and float(np.asarray(fn.k_z)) != 0:
                terms.append(f"{_coef(fn.k_z)}/(d_a + 1.0)")
            comps.append(_plus(terms))
        out = tuple(comps)
    elif isinstance(fn, PursuitAttackerLaw):
        k = _coef(fn.speed)
        norm = "sqrt(Z_x**2 + Z_y**2 + Z_z**2 + 1e-12)"
        out = tuple(f"{k}*{z}/{norm}" for z in ("Z_x", "Z_y", "Z_z"))
    else:
        known = _builtin_sources()
        try:
            out = known[fn]
        except (KeyError, TypeError):
            raise ScenarioError(
                f"cannot write {what} as a scenario file: it is a Python function, not an expression; "
                "build it with quadguard.scenario.expr.compile_expression / compile_vector to save it"
            ) from None
    if len(out) != n:
        raise ScenarioError(f"cannot write {what}: expected {n} component(s), got {len(out)}")
    return out


def _attacker_lines(sc: Scenario) -> list[str]:
    """``[attacker]`` for one attacker, else one ``[[attackers]]`` entry each."""
    what = "p_a' = v_a(Z_a), Z_a = p - p_a = (Z_x, Z_y, Z_z), d_a = |Z_a|; unknown to the controller"
    if sc.n_attackers == 1:
        at = sc.attackers[0]
        return [
            f"[attacker]  # {what}",
            f"v_a = {_toml_strs(_sources(at.law, 'attacker.v_a', 3))}",
            f"p_a0 = {_toml_vec(at.p_a0, 'attacker.p_a0', (3,))}  # m",
            "",
        ]
    L = []
    own = sc.mission.Omega_a if isinstance(sc.mission.Omega_a, tuple) else None
    for i, at in enumerate(sc.attackers):
        L += [
            f"[[attackers]]  # attacker {i + 1}: {what}",
            f"v_a = {_toml_strs(_sources(at.law, f'attackers[{i}].v_a', 3))}",
            f"p_a0 = {_toml_vec(at.p_a0, f'attackers[{i}].p_a0', (3,))}  # m",
        ]
        if own is not None:
            L.append(f"Omega_a = {_toml_str(_sources(own[i], f'attackers[{i}].Omega_a', 1)[0])}  # its safety bound: d_a,i > Omega_a,i(s)")
        L.append("")
    return L


def dump_scenario(scenario: Scenario, sweep: Mapping[str, str] | None = None) -> str:
    """The scenario as scenario-file text (TOML); :func:`load_scenario` reads it back
    to the same scenario. Floats are written with ``repr`` (exact). ``sweep`` (PATH ->
    distribution text, as :func:`load_scenario_file` returns it) is written as the
    ``[sweep]`` table.

    Raises:
        ScenarioError: a function of the scenario has no expression text (a plain
            Python function), or the scenario is batched.
    """
    sc = scenario
    mi, pl, de, ic, so = sc.mission, sc.plant, sc.design, sc.initial, sc.solver
    f = _toml_float
    own_bounds = isinstance(mi.Omega_a, tuple)
    L: list[str] = [
        "# quadguard scenario file; format: docs/scenario-files.md",
        "# Functions are expressions (quadguard.scenario.expr); frame: z points down.",
        f"name = {_toml_str(sc.name)}",
        f"description = {_toml_str(sc.description)}",
        f"duration = {f(sc.duration, 'duration')}  # horizon, s",
        "",
    ]
    params = expression_params(sc)
    if params:
        L.append("[params]  # named constants the expressions use")
        L += [f"{k} = {f(v, 'params.' + k)}" for k, v in sorted(params.items())]
        L.append("")
    L += [
        "[mission]  # known to the controller",
        f"p_d = {_toml_strs(_sources(mi.p_d, 'mission.p_d', 3))}  # desired path p_d(s, d_a), m",
        f"v_d = {_toml_str(_sources(mi.v_d, 'mission.v_d', 1)[0])}  # desired path speed v_d(s, d_a)",
        *([] if own_bounds else [f"Omega_a = {_toml_str(_sources(mi.Omega_a, 'mission.Omega_a', 1)[0])}  # safety bound: d_a > Omega_a(s)"]),
        f"Omega_H = {_toml_str(_sources(mi.Omega_H, 'mission.Omega_H', 1)[0])}  # performance bound: d_e < Omega_H(s, d_a)",
        f"psi_d = {_toml_str(_sources(mi.psi_d, 'mission.psi_d', 1)[0])}  # desired yaw psi_d(t), rad",
        f"eps = {f(mi.eps, 'mission.eps')}  # lower bound: d_e > eps, m",
        *([] if sc.n_attackers == 1 else [f"sharpness = {f(mi.sharpness, 'mission.sharpness')}  # nearest-threat distance, 1/m"]),
        "",
        "[plant]  # the true vehicle; J, N1, N2 unknown to the controller",
        f"m = {f(pl.m, 'plant.m')}  # kg",
        f"J = {_toml_vec(pl.J, 'plant.J', (3, 3))}  # kg m^2",
        f"g = {f(pl.g, 'plant.g')}  # m/s^2",
        f"N1 = {_toml_strs(_sources(pl.N1, 'plant.N1', 3))}  # force disturbance N_1(t), N",
        f"N2 = {_toml_strs(_sources(pl.N2, 'plant.N2', 3))}  # torque disturbance N_2(t), N m",
        *_limit_lines(pl),
        *_rotor_lines(pl),
        "",
        *_attacker_lines(sc),
        "[design]",
        f"eps_r = {f(de.eps_r, 'design.eps_r')}  # epsilon of Lemma 2.1 in the robust terms",
        "",
        "[design.position]  # eqs 18, 24, 27, 29-31",
    ]
    for name in PositionGainsTable.model_fields:
        L.append(f"{name} = {f(getattr(de.position, name), 'design.position.' + name)}")
    L += ["", "[design.attitude]  # eqs 40-43, 60"]
    for name in AttitudeGainsTable.model_fields:
        L.append(f"{name} = {f(getattr(de.attitude, name), 'design.attitude.' + name)}")
    L += [
        "",
        "[design.rbf]  # b_k(Z_a) = exp(-|Z_a - nu_k|^2 / zeta_k^2)",
        f"nu = {_toml_vec(de.rbf.nu, 'design.rbf.nu', (-1, 3))}",
        f"zeta = {_toml_vec(de.rbf.zeta, 'design.rbf.zeta', (de.rbf.n,))}",
        "",
        "[initial]",
        f"p0 = {_toml_vec(ic.p0, 'initial.p0', (3,))}",
        f"v0 = {_toml_vec(ic.v0, 'initial.v0', (3,))}",
        f"Theta0 = {_toml_vec(ic.Theta0, 'initial.Theta0', (3,))}  # roll, pitch, yaw, rad",
        f"omega0 = {_toml_vec(ic.omega0, 'initial.omega0', (3,))}",
        f"s0 = {f(ic.s0, 'initial.s0')}",
    ]
    if ic.sdot0 is not None:
        L.append(f"sdot0 = {f(ic.sdot0, 'initial.sdot0')}")
    else:
        L.append("# sdot0 omitted: sdot(0) = v_d(s0, d_a(0))")
    if ic.W_hat0 is not None:
        L.append(f"W_hat0 = {_toml_vec(ic.W_hat0, 'initial.W_hat0', (de.rbf.n, 3))}")
    else:
        L.append("# W_hat0 omitted: zeros")
    for name in ("delta_hat0", "mu_m_hat0", "mu_J_hat0", "rho_J_hat0"):
        L.append(f"{name} = {f(getattr(ic, name), 'initial.' + name)}")
    L += [
        "",
        "[solver]",
        f"solver = {_toml_str(so.solver)}",
        f"rtol = {f(so.rtol, 'solver.rtol')}",
        f"atol = {f(so.atol, 'solver.atol')}",
        f"dt0 = {f(so.dt0, 'solver.dt0')}",
        f"max_steps = {int(so.max_steps)}",
        f"dtmin = {f(so.dtmin, 'solver.dtmin')}",
        f"save_dt = {f(so.save_dt, 'solver.save_dt')}",
    ]
    if sc.control.rate_hz is not None:
        L += [
            "",
            "[control]  # sampled-data control: the law every 1/rate_hz s, its output held",
            f"rate_hz = {f(sc.control.rate_hz, 'control.rate_hz')}",
            f"substeps = {int(sc.control.substeps)}",
        ]
    if sc.sensing is not None:
        se = sc.sensing
        L += ["", "[sensing]  # measurement noise (standard deviations) and delay; the attacker's velocity is never measured"]
        for name in ("sigma_p", "sigma_v", "sigma_Theta", "sigma_omega", "sigma_p_a"):
            L.append(f"{name} = {f(getattr(se, name), 'sensing.' + name)}")
        L.append(f"delay_s = {f(se.delay_samples / sc.control.rate_hz, 'sensing.delay_s')}")
        L.append(f"seed = {int(se.seed)}")
    if sc.wind is not None:
        w = sc.wind
        L += ["", "[wind]  # steady wind + Dryden turbulence (MIL-F-8785C) through the drag -drag (v - w)"]
        for name in TURBULENCE:
            L.append(f"{name} = {f(getattr(w, name), 'wind.' + name)}")
        L.append(f"steady = {_toml_vec(w.steady, 'wind.steady', (3,))}  # m/s")
        L.append(f"airspeed = {f(w.airspeed, 'wind.airspeed')}  # m/s, of the frozen-field hypothesis")
        L.append(f"drag = {f(w.drag, 'wind.drag')}  # N s/m")
        L.append(f"gust_scale = {f(w.gust_scale, 'wind.gust_scale')}  # multiplies the turbulence")
        L.append(f"seed = {int(w.seed)}")
    for i, c in enumerate(sc.obstacles):
        w = f"obstacles[{i}]"
        L += [
            "",
            "[[obstacles]]  # vertical cylinder: drawn, reported as clearance",
            f"centre = {_toml_vec(c.centre, w + '.centre', (2,))}",
            f"radius = {f(c.radius, w + '.radius')}",
            f"z_min = {f(c.z_min, w + '.z_min')}",
            f"z_max = {f(c.z_max, w + '.z_max')}",
        ]
    if sweep:
        L += ["", "[sweep]  # PATH = distribution (quadguard sweep)"]
        L += [f"{_toml_str(k)} = {_toml_str(v)}" for k, v in sweep.items()]
    return "\n".join(L) + "\n"


# --- the CLI ----------------------------------------------------------------------


def _fmt(x: float) -> str:
    return f"{x:.4g}"


def feasibility_report(feas: Feasibility) -> list[str]:
    """The t = 0 figures as text lines (``quadguard scenario check``)."""

    def mark(ok: bool) -> str:
        return "ok" if ok else "VIOLATED"

    sine_state = (
        "FAILS" if feas.avoidability_sine < AVOIDABILITY_FAIL else ("nearly fails" if feas.avoidability_sine < 0.05 else "ok")
    )
    return [
        f"  safety       d_a = {_fmt(feas.d_a)} m > Omega_a = {_fmt(feas.Omega_a)} m"
        f"   (margin {_fmt(feas.d_a - feas.Omega_a)})   {mark(feas.d_a > feas.Omega_a)}",
        f"  performance  eps = {_fmt(feas.eps)} m < d_e = {_fmt(feas.d_e)} m < Omega_H = {_fmt(feas.Omega_H)} m"
        f"   (margins {_fmt(feas.d_e - feas.eps)}, {_fmt(feas.Omega_H - feas.d_e)})"
        f"   {mark(feas.eps < feas.d_e < feas.Omega_H)}",
        f"  barrier      Omega_H = {_fmt(feas.Omega_H)} m > 2 eps = {_fmt(2 * feas.eps)} m"
        f"   {mark(feas.Omega_H > 2 * feas.eps)}",
        f"  Assumption 2.1  |sin angle(E_a, E_d)| = {feas.avoidability_sine:.3g}   {sine_state}",
    ]


def _cmd_check(args) -> int:
    path = Path(args.file)
    sc, sweep = load_scenario_file(path, check=False)
    feas = feasibility(sc)
    print(f"{path}: scenario '{sc.name}', horizon {sc.duration:g} s" + (f", sweep over {len(sweep)} path(s)" if sweep else ""))
    print("t = 0 feasibility:")
    for line in feasibility_report(feas):
        print(line)
    problems = _feasibility_problems(feas)
    if problems:
        raise InfeasibleScenarioError(_single_line(f"{path}: infeasible at t = 0: " + "; ".join(problems)))
    for w in feas.warnings:
        print(f"warning: {w}")
    print("valid")
    return 0



def load(name_or_path: str | Path, duration: float | None = None, rate_hz: float | None = None) -> Scenario:
    """A built-in scenario by name, or a scenario file (``.toml``) by path.

    ``duration`` overrides the horizon; ``rate_hz`` sets sampled-data control
    (``[control] rate_hz``).
    """
    text = str(name_or_path)
    if text in builtin.BUILTIN:
        sc = builtin.get(text)
    else:
        path = Path(text)
        if path.suffix.lower() != ".toml" and not path.exists():
            return builtin.get(text)  # raises with the list of built-ins
        sc = load_scenario(path)
    if duration is not None:
        if not (duration > 0):
            raise ScenarioError(f"duration must be a positive number of seconds; got {duration}")
        sc = dataclasses.replace(sc, duration=float(duration))
    if rate_hz is not None:
        sc = dataclasses.replace(sc, control=dataclasses.replace(sc.control, rate_hz=float(rate_hz)))
    check_control(sc.control, sc.duration, sc.solver.save_dt, sc.sensing, sc.wind)
    return sc


def _cmd_show(args) -> int:

    path = Path(args.scenario)
    if args.scenario not in builtin.BUILTIN and (path.suffix.lower() == ".toml" or path.exists()):
        sc, sweep = load_scenario_file(path)
    else:
        sc, sweep = load(args.scenario), None
    sys.stdout.write(dump_scenario(sc, sweep))
    return 0


def add_parser(subparsers) -> None:
    """Register ``quadguard scenario check FILE`` and ``quadguard scenario show NAME|FILE``."""
    p = subparsers.add_parser("scenario", help="check or print scenario files")
    sub = p.add_subparsers(dest="scenario_command", required=True)
    c = sub.add_parser("check", help="validate a scenario file and print its t = 0 feasibility figures (exit 0 or 2)")
    c.add_argument("file", help="scenario file (.toml)")
    c.set_defaults(func=_cmd_check)
    s = sub.add_parser("show", help="print a scenario (built-in name or file) as scenario-file text")
    s.add_argument("scenario", help="built-in name (e.g. paper) or scenario file")
    s.set_defaults(func=_cmd_show)


__all__ = [
    "load",
    "FIELD_VARIABLES",
    "ScenarioFile",
    "ScenarioWarning",
    "add_parser",
    "build_scenario",
    "dump_scenario",
    "feasibility_report",
    "load_scenario",
    "load_scenario_file",
]
