"""RotorPy's multirotor as the plant: the vehicle, its frames, and the external wrench.

RotorPy (Folk et al., ``pip install quadguard[rotorpy]``) integrates a multirotor with
rotor-speed dynamics, per-rotor speed limits and, optionally, aerodynamics (parasitic
drag, rotor drag, induced inflow, translational lift) driven by the airspeed, so by a
wind. quadguard flies it through the ``cmd_ctbm`` abstraction: collective thrust and
body moments, which RotorPy allocates to rotor speeds itself.

**Frames, converted here and only here.** The paper is z-down: inertial (x, y, z) with
z towards the ground, body forward-right-down, thrust along ``-R e_z``, ZYX Euler
angles. RotorPy is z-up: inertial z away from the ground, body forward-left-up, thrust
along ``+R e_z``, quaternions ``[x, y, z, w]``. The map between them is the rotation by
pi about x, ``C = diag(1, -1, -1)``, in both the inertial and the body frame::

    p_r = C p,   v_r = C v,   R_r = C R C,   omega_r = C omega,   tau_r = C tau,   F_r = F

**The vehicle.** :func:`vehicle_params` builds RotorPy's parameter dictionary from the
scenario's plant: its m and J, and the rotor geometry of its ``[plant.rotors]`` (or,
without one, the X layout of docs/deviations.md: arm 0.25 m, yaw-moment ratio 0.016 m,
a rotor limit of F_max / 4, a 30-ms lag and the uniform mixer). The rotors are listed
in quadguard's order and turn the same ways, so RotorPy's allocation is quadguard's (a
test checks it to 1e-12); with a desaturating mixer, :mod:`quadguard.cosimulate`
desaturates the command before RotorPy allocates it. The thrust coefficient is
``k_eta = 3e-5 N/(rad/s)^2``, so the rotor limit sets the largest rotor speed
``sqrt(T_max / k_eta)`` (809 rad/s for the paper's 19.6-N rotors). RotorPy's motor
lag acts on rotor *speed*; for small steps it is quadguard's lag on thrust
(``T = k_eta w^2``, ``T' = 2 k_eta w w'``).

The aerodynamic coefficients are RotorPy's AscTec Hummingbird (0.5 kg, arm 0.17 m)
scaled to the vehicle: rotor drag and induced inflow so that the drag per newton of
hover thrust is the Hummingbird's (``k_d w_hover / T_hover`` held), parasitic drag by
frontal area, ``(arm / 0.17)^2``, translational lift by disc area with rotors of radius
``0.4 arm``. For the paper's 4-kg vehicle that is about 1.8 N of rotor drag per m/s of
airspeed in the rotor plane: a real disturbance the controller does not model.

**Disturbances.** The paper's N_1(t), N_2(t) are not aerodynamics and RotorPy has no
input for them, so the vehicle of :func:`make_vehicle` adds them to RotorPy's equations:
N_1 to the inertial force, N_2 to the body moment, each converted by C.
"""

from __future__ import annotations

import math
from typing import Any

import jax.numpy as jnp
import numpy as np

from quadguard.errors import QuadguardError
from quadguard.model.rigid_body import rotation
from quadguard.model.rotors import Rotors

#: the rotation by pi about x that maps the paper's z-down frames to RotorPy's z-up ones
C = np.diag([1.0, -1.0, -1.0])

#: RotorPy's thrust coefficient for quadguard's vehicles, N/(rad/s)^2
K_ETA = 3.0e-5

#: without a ``[plant.rotors]`` table: docs/deviations.md's rotors for the paper's vehicle
DEFAULT_ARM, DEFAULT_K_TAU, DEFAULT_TIME_CONSTANT = 0.25, 0.016, 0.030

# RotorPy's AscTec Hummingbird (rotorpy/vehicles/hummingbird_params.py), the scaling's reference
_HB = dict(mass=0.5, arm=0.17, k_eta=5.57e-6, k_d=1.19e-4, k_z=2.32e-4, k_h=3.39e-3, rotor_radius=0.10,
           c_Dx=0.5e-2, c_Dy=0.5e-2, c_Dz=1e-2)


def require_rotorpy():
    """Import RotorPy's multirotor, or say in one line how to get it."""
    try:
        from rotorpy.vehicles.multirotor import Multirotor
    except ImportError as exc:  # pragma: no cover - the tests install it
        raise QuadguardError(
            f"--plant rotorpy needs RotorPy ({exc.name or 'rotorpy'} is not importable); "
            "install it with: pip install 'quadguard[rotorpy]'"
        ) from exc
    return Multirotor


# --- frames ---------------------------------------------------------------------------


def euler_zyx(R: np.ndarray) -> np.ndarray:
    """ZYX Euler angles ``[phi, theta, psi]`` of a z-down body-to-inertial rotation (the
    inverse of :func:`quadguard.model.rigid_body.rotation` for |theta| < pi/2)."""
    phi = math.atan2(R[2, 1], R[2, 2])
    theta = -math.asin(max(-1.0, min(1.0, R[2, 0])))
    psi = math.atan2(R[1, 0], R[0, 0])
    return np.array([phi, theta, psi])


def to_rotorpy(p, v, Theta, omega) -> dict[str, np.ndarray]:
    """The paper's rigid-body state as RotorPy's ``x, v, q, w`` (z-up, ``q = [x, y, z, w]``)."""
    from scipy.spatial.transform import Rotation

    R_r = C @ np.asarray(rotation(jnp.asarray(Theta, dtype=jnp.float64))) @ C
    return {
        "x": C @ np.asarray(p, dtype=float),
        "v": C @ np.asarray(v, dtype=float),
        "q": Rotation.from_matrix(R_r).as_quat(),
        "w": C @ np.asarray(omega, dtype=float),
    }


def from_rotorpy(state: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """RotorPy's ``x, v, q, w`` as the paper's ``(p, v, Theta, omega)``."""
    from scipy.spatial.transform import Rotation

    R = C @ Rotation.from_quat(state["q"]).as_matrix() @ C
    return C @ state["x"], C @ state["v"], euler_zyx(R), C @ state["w"]


def wrench_to_rotorpy(F: float, tau) -> dict[str, Any]:
    """The paper's command (F along -body z, tau in forward-right-down) as RotorPy's
    ``cmd_ctbm`` control (thrust along +body z, moments in forward-left-up)."""
    return {"cmd_thrust": float(F), "cmd_moment": C @ np.asarray(tau, dtype=float)}


# --- the vehicle ----------------------------------------------------------------------


def rotor_geometry(layout: str, arm: float) -> tuple[np.ndarray, np.ndarray]:
    """quadguard's rotor positions (forward-right-down, in :class:`~quadguard.model.rotors.Rotors`'
    order) and spin signs; RotorPy's are these mapped by C, with the spins reversed
    (its yaw moment is about +z up)."""
    if layout == "+":
        xy = np.array([[arm, 0.0], [0.0, arm], [-arm, 0.0], [0.0, -arm]])
    else:
        c = arm / math.sqrt(2.0)
        xy = np.array([[c, c], [-c, c], [-c, -c], [c, -c]])
    pos = np.column_stack([xy, np.zeros(4)])
    return pos, np.array([1.0, -1.0, 1.0, -1.0])


def default_rotors(plant) -> Rotors:
    """The rotors of a plant without a ``[plant.rotors]`` table: docs/deviations.md's X
    layout (arm 0.25 m, yaw-moment ratio 0.016 m, 30-ms lag), each rotor ``F_max / 4``,
    and the uniform mixer of examples/paper-vehicle.toml."""
    if not math.isfinite(float(plant.F_max)):
        raise QuadguardError(
            "--plant rotorpy needs rotor limits: set [plant] F_max (each rotor gets F_max / 4) "
            "or a [plant.rotors] table"
        )
    return Rotors(
        layout="x",
        arm=DEFAULT_ARM,
        k_tau=DEFAULT_K_TAU,
        time_constant=DEFAULT_TIME_CONSTANT,
        T_max=float(plant.F_max) / 4.0,
        mixer="uniform",
    )


def vehicle_params(plant, *, aero: bool = True) -> dict[str, Any]:
    """RotorPy's ``quad_params`` for the scenario's plant (module docstring).

    Args:
        plant: a :class:`~quadguard.scenario.spec.Plant` (m, J, and its rotors, else
            :func:`default_rotors`).
        aero: include the scaled aerodynamic coefficients (else zero).
    """
    m = float(plant.m)
    J = np.asarray(plant.J, dtype=float)
    rotors = plant.rotors if plant.rotors is not None else default_rotors(plant)
    layout, arm, k_tau = rotors.layout, float(rotors.arm), float(rotors.k_tau)
    tau_m, T_max = float(rotors.time_constant), float(rotors.T_max)
    pos, spin = rotor_geometry(layout, arm)
    Jr = C @ J @ C
    g = float(plant.g)
    # aerodynamics: the Hummingbird's, scaled (module docstring)
    hover_w = math.sqrt(m * g / 4.0 / K_ETA)
    hb_hover_w = math.sqrt(_HB["mass"] * g / 4.0 / _HB["k_eta"])
    drag_per_thrust = _HB["k_d"] * hb_hover_w / (_HB["mass"] * g / 4.0)
    k_d = drag_per_thrust * (m * g / 4.0) / hover_w
    k_z = k_d * _HB["k_z"] / _HB["k_d"]
    radius = 0.4 * arm
    k_h = _HB["k_h"] * (radius / _HB["rotor_radius"]) ** 2
    area = (arm / _HB["arm"]) ** 2
    on = 1.0 if aero else 0.0
    return {
        "mass": m,
        "Ixx": Jr[0, 0], "Iyy": Jr[1, 1], "Izz": Jr[2, 2],
        "Ixy": Jr[0, 1], "Ixz": Jr[0, 2], "Iyz": Jr[1, 2],
        "num_rotors": 4,
        "rotor_radius": radius,
        "rotor_pos": {f"r{i + 1}": C @ pos[i] for i in range(4)},
        "rotor_directions": -spin,
        "rI": np.zeros(3),
        "c_Dx": on * _HB["c_Dx"] * area, "c_Dy": on * _HB["c_Dy"] * area, "c_Dz": on * _HB["c_Dz"] * area,
        "k_eta": K_ETA,
        "k_m": k_tau * K_ETA,
        "k_d": on * k_d, "k_z": on * k_z, "k_h": on * k_h, "k_flap": 0.0,
        "tau_m": tau_m,
        "rotor_speed_min": 0.0,
        "rotor_speed_max": math.sqrt(T_max / K_ETA),
        "motor_noise_std": 0.0,
    }


def make_vehicle(plant, *, aero: bool, rtol: float = 1e-9, atol: float = 1e-9):
    """A :class:`DisturbedMultirotor` for the plant (RotorPy's integrator: DOP853 at
    ``rtol``/``atol``; RotorPy's own default, RK45 at scipy's 1e-3, is too loose for a
    cross-check)."""
    Multirotor = require_rotorpy()
    params = vehicle_params(plant, aero=aero)

    class DisturbedMultirotor(Multirotor):
        """RotorPy's multirotor with the paper's N_1 (inertial force) and N_2 (body
        moment) added to its equations, converted to its frames by C. They are held over
        each step at :meth:`hold_disturbance`'s values (the caller evaluates them at the
        step's midpoint: N_1, N_2 are slow, and one JAX call per right-hand side would
        cost more than RotorPy's own arithmetic)."""

        def __init__(self, *a, **kw):
            super().__init__(*a, **kw)
            self._force, self._moment = np.zeros(3), np.zeros(3)

        def hold_disturbance(self, N1, N2) -> None:
            self._force = C @ np.asarray(N1, dtype=float) / self.mass
            self._moment = self.inv_inertia @ (C @ np.asarray(N2, dtype=float))

        def _s_dot_fn(self, t, s, cmd_rotor_speeds):
            s_dot = super()._s_dot_fn(t, s, cmd_rotor_speeds)
            s_dot[3:6] += self._force
            s_dot[10:13] += self._moment
            return s_dot

    vehicle = DisturbedMultirotor(
        params,
        control_abstraction="cmd_ctbm",
        aero=aero,
        integrator_kwargs={"method": "DOP853", "rtol": rtol, "atol": atol},
    )
    return vehicle, params


def rotor_thrusts(params: dict, rotor_speeds) -> np.ndarray:
    """Each rotor's thrust ``k_eta w^2``, N, in quadguard's rotor order."""
    return params["k_eta"] * np.asarray(rotor_speeds, dtype=float) ** 2
