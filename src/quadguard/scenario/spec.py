"""A scenario: everything Section VI of the paper fixes, as one immutable pytree.

A :class:`Scenario` is an ``eqx.Module`` (a frozen dataclass that is also a JAX
pytree). Its array fields are leaves, so ``jax.vmap`` over a batch of scenarios is a
batch of closed loops; its callables (the path, the constraint functions, the
attacker law, the disturbances) are either plain JAX functions or ``eqx.Module``s
whose coefficients are leaves too.

The split into parts follows what each party of the paper knows:

* :class:`Mission` - the task the user specifies and the controller knows:
  ``p_d(s, d_a)``, ``v_d(s, d_a)``, ``Omega_a(s)``, ``Omega_H(s, d_a)``, ``eps`` and
  ``psi_d(t)``.
* :class:`Plant` - the true vehicle: ``m`` (measured, Assumption 2.5), ``J``
  (unknown to the controller), ``g`` and the disturbances ``N_1(t)``, ``N_2(t)``
  (unknown).
* :class:`Attacker` - the true attacker law ``v_a(Z_a)`` (unknown) and its start.
* :class:`Design` - the controller's gains, adaptation rates and RBF network.
* :class:`InitialConditions`, :class:`SolverSettings`, the horizon and obstacles.

Controllers see a :class:`Knowledge` (mission, design, m, g) and nothing else, so
that a controller *cannot* use the attacker law, ``J`` or the disturbances.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from quadguard.errors import InfeasibleScenarioError, ScenarioError
from quadguard.model.rigid_body import f64
from quadguard.model.rotors import Rotors
from quadguard.model.sensing import Sensing
from quadguard.model.wind import Wind
from quadguard.scenario.rbf import RBFNetwork

Scalar = Float[Array, ""]
Vec3 = Float[Array, "3"]
Vec4 = Float[Array, "4"]



class Mission(eqx.Module):
    """The path-following task with its environment-aware dynamic constraints.

    Attributes:
        p_d: desired path ``p_d(s, d_a) -> R^3`` (Section II-B).
        v_d: desired path speed ``v_d(s, d_a) -> R``.
        Omega_a: safety bound, ``d_a > Omega_a(s)`` (eq 8); with several attackers,
            one function for all of them or a tuple of one per attacker
            (``d_a,i > Omega_a,i(s)``).
        Omega_H: performance bound, ``eps < d_e < Omega_H(s, d_a)`` (eq 11).
        psi_d: desired yaw ``psi_d(t)`` (Assumption 2.2).
        eps: the lower bound ``varepsilon`` of eq (11), m.
        sharpness: ``k`` of the nearest-threat distance with several attackers, 1/m
            (:func:`nearest_distance`).
        each_distance: ``p_d``, ``v_d`` and ``Omega_H`` are called ``f(s, d_a, d)``
            with ``d = (d_a,1, ..., d_a,N)`` as well as the nearest-threat distance
            ``d_a`` (a scenario file whose expressions name ``d_a[i]``); else (the
            default) ``f(s, d_a)``, as in the paper.

    With one attacker the functions receive ``d_a`` itself, exactly.
    """

    p_d: Callable[[Scalar, Scalar], Vec3]
    v_d: Callable[[Scalar, Scalar], Scalar]
    Omega_a: Callable[[Scalar], Scalar] | tuple[Callable[[Scalar], Scalar], ...]
    Omega_H: Callable[[Scalar, Scalar], Scalar]
    psi_d: Callable[[Scalar], Scalar]
    eps: Scalar = eqx.field(converter=f64)
    sharpness: Scalar = eqx.field(converter=f64, default=10.0)
    each_distance: bool = eqx.field(static=True, default=False)

    def threat(self, d_a: Float[Array, " N"]) -> Scalar:
        """The nearest-threat distance for the attacker distances ``d_a`` (shape
        ``(N,)``): ``d_a[0]`` itself for one attacker, else :func:`nearest_distance`."""
        return d_a[0] if d_a.shape[0] == 1 else nearest_distance(d_a, self.sharpness)

    def _args(self, d_a: Float[Array, " N"]) -> tuple:
        # what p_d, v_d and Omega_H receive after s: the nearest-threat distance, and
        # with each_distance every attacker's distance too
        return (self.threat(d_a), d_a) if self.each_distance else (self.threat(d_a),)

    def path(self, s: Scalar, d_a: Float[Array, " N"]) -> Vec3:
        """``p_d(s, d_a)`` for the attacker distances ``d_a`` (shape ``(N,)``)."""
        return self.p_d(s, *self._args(d_a))

    def speed(self, s: Scalar, d_a: Float[Array, " N"]) -> Scalar:
        """``v_d(s, d_a)`` for the attacker distances ``d_a`` (shape ``(N,)``)."""
        return self.v_d(s, *self._args(d_a))

    def bound_H(self, s: Scalar, d_a: Float[Array, " N"]) -> Scalar:
        """``Omega_H(s, d_a)`` for the attacker distances ``d_a`` (shape ``(N,)``)."""
        return self.Omega_H(s, *self._args(d_a))

    def bounds_a(self, s: Scalar, n: int) -> Float[Array, " N"]:
        """``(Omega_a,1(s), ..., Omega_a,N(s))`` for ``n`` attackers."""
        if isinstance(self.Omega_a, tuple):
            if len(self.Omega_a) != n:
                raise ValueError(f"mission.Omega_a has {len(self.Omega_a)} functions for {n} attackers; give one, or one per attacker")
            return jnp.stack([jnp.asarray(f(s), dtype=jnp.float64) for f in self.Omega_a])
        return jnp.broadcast_to(jnp.asarray(self.Omega_a(s), dtype=jnp.float64), (n,))


def nearest_distance(d_a: Float[Array, " N"], sharpness: Scalar) -> Scalar:
    """The smooth nearest-threat distance ``-log(sum_i exp(-k d_a,i)) / k``.

    A lower bound of ``min_i d_a,i``, within ``log(N) / k`` of it (``k = 10 / m``:
    7 cm for two attackers, 11 cm for three), smooth everywhere, so that ``p_d``,
    ``v_d`` and ``Omega_H`` react to the nearest threat with exact derivatives. It is
    conservative: the path reacts as if the nearest attacker were slightly nearer."""
    return -jax.nn.logsumexp(-sharpness * d_a) / sharpness


def _vec3(x):
    return jnp.broadcast_to(f64(x), (3,))


class Plant(eqx.Module):
    """The true quadrotor (eqs 1-3) and its actuator limits.

    The limits act in the plant only: the thrust delivered is ``clip(F, 0, F_max)`` and
    each torque ``clip(tau_i, -tau_max_i, tau_max_i)``; the controllers do not know them.
    ``inf`` (the default) is no limit.
    """

    m: Scalar = eqx.field(converter=f64)  # mass, kg (measured)
    J: Float[Array, "3 3"] = eqx.field(converter=f64)  # inertia, kg m^2 (unknown)
    g: Scalar = eqx.field(converter=f64)  # gravity, m/s^2
    N1: Callable[[Scalar], Vec3]  # force disturbance N_1(t), N (unknown)
    N2: Callable[[Scalar], Vec3]  # torque disturbance N_2(t), N m (unknown)
    F_max: Scalar = eqx.field(converter=f64, default=float("inf"))  # thrust limit, N
    tau_max: Vec3 = eqx.field(converter=_vec3, default=float("inf"))  # torque limits, N m
    rotors: Rotors | None = None  # four rotors with lag and limits; replaces F_max, tau_max

    def actuate(self, F: Scalar, tau: Vec3) -> tuple[Scalar, Vec3]:
        """What the actuators deliver for the commanded thrust and torques (without a
        rotor model; with one, see :meth:`deliver`)."""
        return jnp.clip(F, 0.0, self.F_max), jnp.clip(tau, -self.tau_max, self.tau_max)

    def allocated(self, F: Scalar, tau: Vec3) -> tuple[Scalar, Vec3]:
        """``(F, tau)`` the actuators settle to for this command: the clipped command
        without a rotor model; with one, the wrench of the mixer's rotor thrusts (before
        their lag). What a flight stack's mixer knows of its own saturation."""
        if self.rotors is None:
            return self.actuate(F, tau)
        return self.rotors.wrench(self.rotors.command(F, tau))

    def deliver(self, F: Scalar, tau: Vec3, thrusts: Vec4 | None) -> tuple[Scalar, Vec3, Vec4 | None]:
        """``(F, tau)`` the body receives for the commanded ``(F, tau)``, and the rotor
        thrusts' derivative: the clipped command without a rotor model (``thrusts``,
        and the derivative, ``None``); with one, the wrench of the rotors' thrusts,
        which lag behind the allocated, per-rotor clipped command."""
        if self.rotors is None:
            return *self.actuate(F, tau), None
        F_del, tau_del = self.rotors.wrench(thrusts)
        return F_del, tau_del, self.rotors.lag(thrusts, self.rotors.command(F, tau))


class Attacker(eqx.Module):
    """An attacker: ``p_a' = speed_scale * law(Z_a)``, ``Z_a = p - p_a``, from ``p_a0``.

    ``speed_scale`` (1 by default) scales the law's velocity, so that a sweep can vary
    the speed of any law with one draw (``--vary 'attacker.speed_scale=uniform(0.7, 1.3)'``).

    A law whose ``sees_others`` attribute is true is called ``law(Z_a, Z_o)`` with
    ``Z_o`` the positions of the other attackers relative to this one
    (``p_a,j - p_a,i``, shape ``(N - 1, 3)``): flocking and pincer laws.
    """

    law: Callable[..., Vec3]
    p_a0: Vec3 = eqx.field(converter=f64)
    speed_scale: Scalar = eqx.field(converter=f64, default=1.0)

    def velocity(self, Z_a: Vec3, Z_o: Float[Array, "M 3"] | None = None) -> Vec3:
        """``p_a'`` at the relative position ``Z_a = p - p_a`` (and, for a law that sees
        the other attackers, their relative positions ``Z_o``)."""
        if getattr(self.law, "sees_others", False):
            return self.speed_scale * self.law(Z_a, jnp.zeros((0, 3)) if Z_o is None else Z_o)
        return self.speed_scale * self.law(Z_a)


def attacker_velocities(attackers: tuple[Attacker, ...], p: Vec3, p_a: Float[Array, "N 3"]) -> Float[Array, "N 3"]:
    """``p_a,i'`` of every attacker, for the vehicle at ``p`` and the attackers at ``p_a``."""
    n = len(attackers)
    out = []
    for i, attacker in enumerate(attackers):
        others = jnp.stack([p_a[j] - p_a[i] for j in range(n) if j != i]) if n > 1 else jnp.zeros((0, 3))
        out.append(attacker.velocity(p - p_a[i], others))
    return jnp.stack(out)


class PositionGains(eqx.Module):
    """Gains and adaptation rates of the position loop (eqs 18, 24, 27, 29-31)."""

    K_e: Scalar = eqx.field(converter=f64)
    K_a: Scalar = eqx.field(converter=f64)
    K_v: Scalar = eqx.field(converter=f64)
    K_s: Scalar = eqx.field(converter=f64)
    n_delta_a: Scalar = eqx.field(converter=f64)
    sigma_delta_a: Scalar = eqx.field(converter=f64)
    n_wa: Scalar = eqx.field(converter=f64)
    sigma_wa: Scalar = eqx.field(converter=f64)
    n_mu_m: Scalar = eqx.field(converter=f64)
    sigma_mu_m: Scalar = eqx.field(converter=f64)


class AttitudeGains(eqx.Module):
    """Gains and adaptation rates of the attitude loop (eqs 40-43, 60)."""

    K_Theta: Scalar = eqx.field(converter=f64)
    nu: Scalar = eqx.field(converter=f64)
    K_omega: Scalar = eqx.field(converter=f64)
    n_rho_J: Scalar = eqx.field(converter=f64)
    sigma_rho_J: Scalar = eqx.field(converter=f64)
    n_mu_J: Scalar = eqx.field(converter=f64)
    sigma_mu_J: Scalar = eqx.field(converter=f64)


class Design(eqx.Module):
    """Controller design constants.

    Attributes:
        position: position-loop gains.
        attitude: attitude-loop gains.
        eps_r: the small ``epsilon`` of Lemma 2.1 used in every robust term (0.1 in
            the paper). Distinct from the constraint bound ``Mission.eps``.
        rbf: the RBF network estimating ``v_a``.
    """

    position: PositionGains
    attitude: AttitudeGains
    eps_r: Scalar = eqx.field(converter=f64)
    rbf: RBFNetwork


class InitialConditions(eqx.Module):
    """Initial plant state and initial adaptive estimates.

    ``sdot0 = None`` means ``sdot(0) = v_d(s(0), d_a(0))`` (no initial speed error).
    """

    p0: Vec3 = eqx.field(converter=f64)
    v0: Vec3 = eqx.field(converter=f64)
    Theta0: Vec3 = eqx.field(converter=f64)
    omega0: Vec3 = eqx.field(converter=f64)
    s0: Scalar = eqx.field(converter=f64)
    sdot0: Scalar | None
    W_hat0: Float[Array, "n 3"] | None  # None: zeros
    delta_hat0: Scalar = eqx.field(converter=f64)
    mu_m_hat0: Scalar = eqx.field(converter=f64)
    mu_J_hat0: Scalar = eqx.field(converter=f64)
    rho_J_hat0: Scalar = eqx.field(converter=f64)


SolverName = Literal["Tsit5", "Dopri5", "Dopri8", "Kvaerno5"]


class SolverSettings(eqx.Module):
    """ODE solver and its adaptive step-size control (diffrax).

    Attributes:
        solver: a diffrax solver name.
        rtol, atol: PID step-size controller tolerances.
        dt0: initial step, s.
        max_steps: step budget; a run that exhausts it ends with ``max_steps_reached``.
        dtmin: smallest step, s; a run that needs a smaller one ends with
            ``step_size_collapsed`` (the loop has become too stiff to integrate,
            typically as a barrier blows up) instead of grinding through max_steps.
        save_dt: spacing of the saved time grid, s.
    """

    solver: SolverName = eqx.field(static=True, default="Tsit5")
    rtol: float = eqx.field(static=True, default=1e-5)
    atol: float = eqx.field(static=True, default=1e-7)
    dt0: float = eqx.field(static=True, default=1e-4)
    max_steps: int = eqx.field(static=True, default=1_000_000)
    dtmin: float = eqx.field(static=True, default=1e-12)
    save_dt: float = eqx.field(static=True, default=0.01)


#: the most controller samples one run may take (rate_hz x duration)
MAX_SAMPLES = 10_000_000


class ControlSettings(eqx.Module):
    """How the controller is executed.

    Attributes:
        rate_hz: ``None`` (the default): the controller is part of the continuous-time
            right-hand side, as in Theorems 5.1-5.2. A rate: sampled-data control, the
            law evaluated every ``1 / rate_hz`` s, its output ``(F, tau)`` held between
            samples (zero-order hold) and its own state advanced by one explicit Euler
            step per sample, as flight firmware does; the plant and the attacker are
            integrated between samples (``quadguard.simulate``).
        substeps: fixed ``Tsit5`` steps of the plant per sample period. The plant is
            smooth between samples (its input is held), so one step of 5 ms at 200 Hz is
            accurate to 1e-8 m over the first second (docs/numerics.md).
    """

    rate_hz: float | None = eqx.field(static=True, default=None, converter=lambda r: None if r is None else float(r))
    substeps: int = eqx.field(static=True, default=1)

    @property
    def period(self) -> float | None:
        return None if self.rate_hz is None else 1.0 / self.rate_hz


def control_problem(
    control: ControlSettings, duration: float, save_dt: float, sensing: Sensing | None = None, wind: Wind | None = None
) -> tuple[str, str] | None:
    """``(problem, what is allowed)`` if the sampling does not fit the horizon (the saved
    grid must fall on sample instants), or sensing is asked of a continuous controller,
    else ``None``."""
    if control.rate_hz is None:
        if sensing is not None:
            return "sensing (noise, delay) is set but the controller is continuous", "set [control] rate_hz (or --rate-hz): a measurement is taken at each sample"
        if wind is not None:
            return "wind is set but the controller is continuous", "set [control] rate_hz (or --rate-hz): the turbulence is drawn at each sample"
        return None
    rate = control.rate_hz
    if not (rate > 0 and np.isfinite(rate)):
        return f"control.rate_hz = {rate} is not a positive rate", "a rate in Hz, or no rate for continuous control"
    if not (isinstance(control.substeps, int) and 1 <= control.substeps <= 1000):
        return f"control.substeps = {control.substeps}", "an integer in 1 .. 1000"
    per_save = save_dt * rate
    if abs(per_save - round(per_save)) > 1e-9 * max(1.0, per_save) or round(per_save) < 1:
        return (
            f"control.rate_hz = {rate:g} puts {per_save:.6g} samples in each saved interval (solver.save_dt = {save_dt:g} s)",
            f"a whole multiple of 1/save_dt = {1 / save_dt:g} Hz",
        )
    if duration * rate > MAX_SAMPLES:
        return (
            f"control.rate_hz = {rate:g} over {duration:g} s is {duration * rate:.3g} samples",
            f"at most {MAX_SAMPLES:.0e} samples (lower the rate or shorten the run)",
        )
    return None


def check_control(
    control: ControlSettings, duration: float, save_dt: float, sensing: Sensing | None = None, wind: Wind | None = None
) -> None:
    """Raise :class:`ScenarioError` (one line) if :func:`control_problem` finds one."""
    problem = control_problem(control, duration, save_dt, sensing, wind)
    if problem is not None:
        raise ScenarioError(f"{problem[0]}; allowed: {problem[1]}")


class Cylinder(eqx.Module):
    """A static vertical cylinder (drawn in figures, reported as clearance)."""

    centre: Float[Array, "2"] = eqx.field(converter=f64)  # (x, y), m
    radius: Scalar = eqx.field(converter=f64)
    z_min: Scalar = eqx.field(converter=f64)
    z_max: Scalar = eqx.field(converter=f64)

    def clearance(self, p: Vec3) -> Scalar:
        """Horizontal distance from ``p`` to the cylinder surface (negative inside)."""
        return jnp.linalg.norm(p[:2] - self.centre) - self.radius


class Knowledge(eqx.Module):
    """What a controller may use: the mission, its design constants, m and g, the
    attacker sensor's declared noise density ``r = sigma_p_a^2 T_s`` (m^2 s: its position
    noise, white at the sample period; 0 for a perfect measurement), which the attacker
    observer sizes its bandwidth by, the vehicle's declared position noise ``sigma_p``
    and the sample period (D15's position filter; 0 under continuous control)."""

    mission: Mission
    design: Design
    m: Scalar
    g: Scalar
    attacker_noise_density: Scalar = eqx.field(converter=f64, default=0.0)
    position_noise: Scalar = eqx.field(converter=f64, default=0.0)  # sigma_p, m (D15's filter)
    sample_period: Scalar = eqx.field(converter=f64, default=0.0)  # T_s, s; 0 for continuous control


class Scenario(eqx.Module):
    """Everything a closed-loop run needs. Immutable; edit with ``eqx.tree_at``."""

    name: str = eqx.field(static=True)
    mission: Mission
    plant: Plant
    attackers: tuple[Attacker, ...]
    design: Design
    initial: InitialConditions
    duration: float = eqx.field(static=True)
    solver: SolverSettings = SolverSettings()
    obstacles: tuple[Cylinder, ...] = ()
    control: ControlSettings = ControlSettings()
    sensing: Sensing | None = None  # measurement noise and delay (sampled-data control only)
    wind: Wind | None = None  # steady wind + Dryden turbulence through drag (sampled-data control only)
    description: str = eqx.field(static=True, default="")

    def __check_init__(self):
        if not (isinstance(self.attackers, tuple) and self.attackers and all(isinstance(a, Attacker) for a in self.attackers)):
            raise ScenarioError(f"scenario '{self.name}': attackers must be a non-empty tuple of Attacker; got {type(self.attackers).__name__}")
        if isinstance(self.mission.Omega_a, tuple) and len(self.mission.Omega_a) != len(self.attackers):
            raise ScenarioError(
                f"scenario '{self.name}': mission.Omega_a has {len(self.mission.Omega_a)} functions for "
                f"{len(self.attackers)} attackers; give one for all, or one per attacker"
            )

    @property
    def n_attackers(self) -> int:
        return len(self.attackers)

    @property
    def attacker(self) -> Attacker:
        """The attacker of a one-attacker scenario (``attackers[0]``)."""
        if len(self.attackers) != 1:
            raise ScenarioError(f"scenario '{self.name}' has {len(self.attackers)} attackers; name one, attackers[i]")
        return self.attackers[0]

    @property
    def p_a0(self) -> Float[Array, "N 3"]:
        """Every attacker's start, shape ``(N, 3)``."""
        return jnp.stack([a.p_a0 for a in self.attackers])

    @property
    def knowledge(self) -> Knowledge:
        period = self.control.period
        r = 0.0 if self.sensing is None or period is None else self.sensing.sigma_p_a**2 * period
        sigma_p = 0.0 if self.sensing is None else self.sensing.sigma_p
        return Knowledge(
            mission=self.mission,
            design=self.design,
            m=self.plant.m,
            g=self.plant.g,
            attacker_noise_density=r,
            position_noise=sigma_p,
            sample_period=0.0 if period is None else period,
        )

    @property
    def save_times(self) -> np.ndarray:
        n = int(round(self.duration / self.solver.save_dt))
        return np.linspace(0.0, self.duration, n + 1)


# --- feasibility -----------------------------------------------------------------


class Feasibility(eqx.Module):
    """The t = 0 figures of a scenario's constraints, per attacker where they differ.

    ``d_a``, ``Omega_a`` and ``avoidability_sine`` are those of the attacker with the
    least safety margin (of the one attacker, in the paper's case); ``d_a_i``,
    ``Omega_a_i`` and ``sine_i`` hold every attacker's."""

    d_a_i: tuple[float, ...]
    Omega_a_i: tuple[float, ...]
    d_e: float
    eps: float
    Omega_H: float
    sine_i: tuple[float, ...]  # |sin| of the angle between E_a,i/d_a,i and E_d/d_e

    @property
    def nearest(self) -> int:
        return min(range(len(self.d_a_i)), key=lambda i: self.d_a_i[i] - self.Omega_a_i[i])

    @property
    def d_a(self) -> float:
        return self.d_a_i[self.nearest]

    @property
    def Omega_a(self) -> float:
        return self.Omega_a_i[self.nearest]

    @property
    def avoidability_sine(self) -> float:
        return min(self.sine_i)

    def _who(self, i: int) -> str:
        return "" if len(self.d_a_i) == 1 else f" for attacker {i + 1}"

    @property
    def problems(self) -> list[str]:
        out = []
        for i, (d_a, Omega_a) in enumerate(zip(self.d_a_i, self.Omega_a_i)):
            if not d_a > Omega_a:
                out.append(
                    f"safety constraint violated at t = 0{self._who(i)}: d_a = {d_a:.4g} m must exceed "
                    f"Omega_a(s0) = {Omega_a:.4g} m; move the attacker start p_a0 or lower Omega_a"
                )
        if not self.d_e > self.eps:
            out.append(
                f"performance constraint violated at t = 0: d_e = {self.d_e:.4g} m must exceed "
                f"eps = {self.eps:.4g} m; start the vehicle off the path or lower eps"
            )
        if not self.Omega_H > 2 * self.eps:
            out.append(
                f"performance bound infeasible at t = 0: Omega_H = {self.Omega_H:.4g} m must exceed "
                f"2 eps = {2 * self.eps:.4g} m (the barrier needs Omega_H2 > 0)"
            )
        if not self.d_e < self.Omega_H:
            out.append(
                f"performance constraint violated at t = 0: d_e = {self.d_e:.4g} m must be below "
                f"Omega_H(s0, d_a0) = {self.Omega_H:.4g} m; start closer to p_d(s0, d_a0) or "
                f"raise Omega_H"
            )
        return out

    @property
    def warnings(self) -> list[str]:
        return [
            f"Assumption 2.1 nearly fails at t = 0{self._who(i)}: the directions to the attacker and to "
            f"p_d are almost collinear (|sin angle| = {sine:.3g})"
            for i, sine in enumerate(self.sine_i)
            if sine < 0.05
        ]


def feasibility(scenario: Scenario) -> Feasibility:
    """Evaluate the constraints of ``scenario`` at t = 0, for every attacker."""
    ic, mission = scenario.initial, scenario.mission
    p, p_a, s = ic.p0, scenario.p_a0, ic.s0
    E_a = p - p_a
    d_a = jnp.linalg.norm(E_a, axis=-1)
    E_d = p - mission.path(s, d_a)
    d_e = jnp.linalg.norm(E_d)
    sines = jnp.linalg.norm(jnp.cross(E_a / d_a[:, None], E_d / jnp.maximum(d_e, 1e-300)), axis=-1)
    return Feasibility(
        d_a_i=tuple(float(x) for x in d_a),
        Omega_a_i=tuple(float(x) for x in mission.bounds_a(s, scenario.n_attackers)),
        d_e=float(d_e),
        eps=float(mission.eps),
        Omega_H=float(mission.bound_H(s, d_a)),
        sine_i=tuple(float(x) for x in sines),
    )


def check_feasible(scenario: Scenario) -> Feasibility:
    """Raise :class:`InfeasibleScenarioError` naming the numbers if t = 0 is infeasible."""
    feas = feasibility(scenario)
    if feas.problems:
        raise InfeasibleScenarioError(f"scenario '{scenario.name}': " + "; ".join(feas.problems))
    return feas


def initial_path_speed(scenario: Scenario) -> Scalar:
    """sdot(0): the given value, or ``v_d(s0, d_a(0))`` when unset."""
    ic = scenario.initial
    if ic.sdot0 is not None:
        return f64(ic.sdot0)
    d_a0 = jnp.linalg.norm(ic.p0 - scenario.p_a0, axis=-1)
    return f64(scenario.mission.speed(ic.s0, d_a0))


def replace(scenario: Scenario, where: Callable, value) -> Scenario:
    """Functional update, ``replace(sc, lambda s: s.plant.m, 5.0)`` (``eqx.tree_at``)."""
    return eqx.tree_at(where, scenario, value, is_leaf=lambda x: x is None)


__all__ = [
    "Attacker",
    "attacker_velocities",
    "nearest_distance",
    "AttitudeGains",
    "ControlSettings",
    "Cylinder",
    "Design",
    "Feasibility",
    "InfeasibleScenarioError",
    "InitialConditions",
    "Knowledge",
    "Mission",
    "Plant",
    "PositionGains",
    "Scenario",
    "Sensing",
    "Wind",
    "SolverSettings",
    "check_control",
    "control_problem",
    "check_feasible",
    "feasibility",
    "initial_path_speed",
    "replace",
]
