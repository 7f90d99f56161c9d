"""Built-in scenarios. ``paper()`` is Section VI of Jin & Hu, with every value the
paper prints and the choices it leaves open stated (README, "Choices the paper leaves
open")."""

from __future__ import annotations

import jax.numpy as jnp

from quadguard.model.attacker import PaperAttackerLaw
from quadguard.model.disturbances import CosineDisturbance
from quadguard.errors import ScenarioError
from quadguard.scenario.rbf import RBFNetwork
from quadguard.scenario.spec import (
    Attacker,
    AttitudeGains,
    Cylinder,
    Design,
    InitialConditions,
    Mission,
    Plant,
    PositionGains,
    Scenario,
    SolverSettings,
)


# --- Section VI mission functions -------------------------------------------------


def paper_p_d(s, d_a):
    """p_d(s, d_a) = [0.25 s + 0.85/d_a + 0.6, 3.5 sin(0.2 s) + 0.85/d_a + 0.6,
    -0.4 s + 1.15/d_a + 2.5] (z down: the path climbs)."""
    return jnp.stack(
        [
            0.25 * s + 0.85 / d_a + 0.6,
            3.5 * jnp.sin(0.2 * s) + 0.85 / d_a + 0.6,
            -0.4 * s + 1.15 / d_a + 2.5,
        ]
    )


def paper_v_d(s, d_a):
    """v_d(s, d_a) = 1.5 - exp(-0.5 s) + 2/d_a."""
    return 1.5 - jnp.exp(-0.5 * s) + 2.0 / d_a


def paper_Omega_a(s):
    """Omega_a(s) = 2 - exp(-0.1 s)."""
    return 2.0 - jnp.exp(-0.1 * s)


def paper_Omega_H(s, d_a):
    """Omega_H(s, d_a) = 7.1 exp(-0.13 s) - 4.5/d_a + 1."""
    return 7.1 * jnp.exp(-0.13 * s) - 4.5 / d_a + 1.0


def zero_yaw(t):
    """psi_d(t) = 0."""
    return jnp.zeros_like(jnp.asarray(t, dtype=jnp.float64))


def paper_mission() -> Mission:
    return Mission(
        p_d=paper_p_d,
        v_d=paper_v_d,
        Omega_a=paper_Omega_a,
        Omega_H=paper_Omega_H,
        psi_d=zero_yaw,
        eps=0.05,
    )


def paper_design() -> Design:
    """All gains of Section VI. RBF centres 0.5, 1, 1.5 times 1_3 (the print's 1_9 is a
    typo: Z_a is in R^3), widths zeta_k = 2."""
    return Design(
        position=PositionGains(
            K_e=0.4,
            K_a=0.01,
            K_v=0.7,
            K_s=100.0,
            n_delta_a=0.45,
            sigma_delta_a=0.1,
            n_wa=0.35,
            sigma_wa=0.1,
            n_mu_m=0.35,
            sigma_mu_m=0.1,
        ),
        attitude=AttitudeGains(
            K_Theta=0.95,
            nu=0.5,
            K_omega=1.5,
            n_rho_J=0.25,
            sigma_rho_J=0.1,
            n_mu_J=0.35,
            sigma_mu_J=0.1,
        ),
        eps_r=0.1,
        rbf=RBFNetwork(
            nu=jnp.array([[0.5] * 3, [1.0] * 3, [1.5] * 3]),
            zeta=jnp.array([2.0, 2.0, 2.0]),
        ),
    )


#: the paper vehicle's actuator limits (not printed; chosen here, docs/deviations.md):
#: F_max = 2 m g, and the torques that four rotors of F_max / 4 each give from hover on
#: an arm of l = 0.25 m with a drag-to-thrust ratio kappa = 0.016 m: l m g / 2 in roll
#: and pitch (one opposing pair from 0 to F_max / 4), kappa m g in yaw.
PAPER_ARM_M = 0.25
PAPER_DRAG_RATIO_M = 0.016


def paper_actuator_limits(m: float = 4.0, g: float = 9.81) -> tuple[float, tuple[float, float, float]]:
    """``(F_max, tau_max)`` of the paper's vehicle: ``2 m g`` and
    ``(l m g / 2, l m g / 2, kappa m g)``, torques rounded to 1 mN m."""
    rp = round(PAPER_ARM_M * m * g / 2.0, 3)
    return 2.0 * m * g, (rp, rp, round(PAPER_DRAG_RATIO_M * m * g, 3))


def paper(duration: float = 20.0, solver: SolverSettings | None = None) -> Scenario:
    """Section VI of the paper.

    Printed values: m = 4 kg, g = 9.81, J = diag(0.109, 0.103, 0.0625), the attacker
    law, path, speed, constraints, disturbances, RBF network and every gain;
    p(0) = 0, p_a(0) = (1, -1, 10), Theta(0) = (0, 0, 0.5), zero velocities.

    Not printed, chosen here: s(0) = 0, sdot(0) = v_d(0, d_a(0)), What(0) = 0,
    deltahat(0) = muhat_m(0) = muhat_J(0) = 0, rhohat_J(0) = 1 (a unit guess of
    1/J_lower; with 0 the torque law (40) gives tau = 0 at t = 0 only, as (42) then
    raises the estimate), horizon 20 s; actuator limits :func:`paper_actuator_limits`
    (F_max = 78.48 N, tau_max = (4.905, 4.905, 0.628) N m).

    The paper's Fig. 5 shows "two obstacles represented by cylinders" that it never
    defines; the two drawn here sit inside the bends of the N-shaped path, as
    illustration only (they play no part in the control law).
    """
    return Scenario(
        name="paper",
        description="Jin & Hu, Section VI: N-shaped climbing path, attacker diving in at 5-10 s",
        mission=paper_mission(),
        plant=Plant(
            m=4.0,
            J=jnp.diag(jnp.array([0.109, 0.103, 0.0625])),
            g=9.81,
            N1=CosineDisturbance(amplitude=[0.05, 0.05, 0.15], frequency=[0.1, 0.2, 0.2]),
            N2=CosineDisturbance(amplitude=[0.02, 0.02, 0.15], frequency=[0.1, 0.2, 0.2]),
            F_max=paper_actuator_limits()[0],
            tau_max=paper_actuator_limits()[1],
        ),
        attackers=(Attacker(law=PaperAttackerLaw(), p_a0=[1.0, -1.0, 10.0]),),
        design=paper_design(),
        initial=InitialConditions(
            p0=[0.0, 0.0, 0.0],
            v0=[0.0, 0.0, 0.0],
            Theta0=[0.0, 0.0, 0.5],
            omega0=[0.0, 0.0, 0.0],
            s0=0.0,
            sdot0=None,
            W_hat0=None,
            delta_hat0=0.0,
            mu_m_hat0=0.0,
            mu_J_hat0=0.0,
            rho_J_hat0=1.0,
        ),
        duration=duration,
        solver=solver if solver is not None else SolverSettings(),
        obstacles=(
            Cylinder(centre=[1.6, 1.2], radius=0.5, z_min=-12.0, z_max=3.0),
            Cylinder(centre=[6.5, -1.0], radius=0.5, z_min=-12.0, z_max=3.0),
        ),
    )


BUILTIN = {"paper": paper}


def get(name: str, **kwargs) -> Scenario:
    """A built-in scenario by name."""
    try:
        factory = BUILTIN[name]
    except KeyError:
        raise ScenarioError(
            f"unknown built-in scenario '{name}'; built-ins are: {', '.join(sorted(BUILTIN))}, "
            "or give the path of a scenario file (.toml)"
        ) from None
    return factory(**kwargs)
