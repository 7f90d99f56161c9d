"""Deviation D5: integral action on z_Theta in the attitude loop.

The Lyapunov step it rests on, and the physical claim it is for: a constant torque
disturbance leaves no steady attitude error, where the law without it keeps one (the
cubic zone of the torque law (40))."""

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from quadguard import scenarios
from quadguard.control.attitude import AttitudeLoop, AttitudeState
from quadguard.model.rigid_body import angular_acceleration, euler_rate_matrix

SC = scenarios.paper()
GAINS = SC.design.attitude
EPS_R = SC.design.eps_r
J = SC.plant.J


def test_integral_gain_follows_the_damping_ratio():
    k = float(GAINS.K_Theta + 0.5 * GAINS.nu)
    for zeta in (0.5, float(1.0 / np.sqrt(2.0)), 1.0):
        k_I = float(AttitudeLoop(integral_damping=zeta).k_I(GAINS))
        assert k_I == pytest.approx((k / (2 * zeta)) ** 2)
        # the z_Theta subsystem z'' + k z' + k_I z = 0 has that damping ratio
        assert k / (2 * np.sqrt(k_I)) == pytest.approx(zeta)
    assert float(AttitudeLoop().k_I(GAINS)) == 0.0


def test_integral_action_needs_the_command_filter():
    with pytest.raises(ValueError, match="needs the command filter"):
        AttitudeLoop(command_filter=None, integral_damping=0.5)
    with pytest.raises(ValueError, match="positive"):
        AttitudeLoop(integral_damping=0.0)


@pytest.mark.parametrize("seed", range(4))
def test_kinematic_step_identity(seed):
    """V_Theta = |z_Theta|^2 / 2 + k_I |xi|^2 / 2 gives V_Theta' = z_Theta^T z_omega - k |z_Theta|^2
    exactly: the integral adds no cross term, so the rest of the proof of (40)-(43) stands."""
    r = np.random.default_rng(seed)
    loop = AttitudeLoop(integral_damping=0.5)
    Theta = jnp.asarray(r.normal(size=3) * 0.3)
    omega = jnp.asarray(r.normal(size=3))
    state = AttitudeState(
        rho_J_hat=jnp.asarray(1.0),
        mu_J_hat=jnp.asarray(0.2),
        Theta_c=jnp.asarray(r.normal(size=3) * 0.3),
        Theta_c_dot=jnp.asarray(r.normal(size=3)),
        xi=jnp.asarray(r.normal(size=3)),
    )
    Theta_d = jnp.asarray(r.normal(size=3) * 0.3)
    sig, dstate = loop(Theta, omega, Theta_d, state, GAINS, EPS_R)
    k = GAINS.K_Theta + 0.5 * GAINS.nu
    k_I = loop.k_I(GAINS)
    Thetadot = euler_rate_matrix(Theta) @ omega

    def V(Th, Thc, xi):
        z = Th - Thc
        return 0.5 * z @ z + 0.5 * k_I * xi @ xi

    _, lhs = jax.jvp(V, (Theta, state.Theta_c, state.xi), (Thetadot, dstate.Theta_c, dstate.xi))
    rhs = sig.z_Theta @ sig.z_omega - k * sig.z_Theta @ sig.z_Theta
    assert float(lhs) == pytest.approx(float(rhs), rel=1e-12, abs=1e-12)


def _hold_attitude(loop: AttitudeLoop, disturbance, T: float = 60.0):
    """The attitude loop alone holding Theta_d = 0 against a constant torque disturbance;
    returns the attitude at T."""
    Theta_d = jnp.zeros(3)

    def f(t, y, args):
        Theta, omega, st = y
        sig, dst = loop(Theta, omega, Theta_d, st, GAINS, EPS_R)
        return (euler_rate_matrix(Theta) @ omega, angular_acceleration(omega, sig.tau, J, disturbance), dst)

    y0 = (jnp.zeros(3), jnp.zeros(3), loop.init(Theta_d, 1.0, 0.0))
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(f),
        diffrax.Tsit5(),
        0.0,
        T,
        1e-3,
        y0,
        stepsize_controller=diffrax.PIDController(rtol=1e-8, atol=1e-10),
        max_steps=200_000,
    )
    return sol.ys[0][-1]


@pytest.mark.slow
def test_a_constant_torque_disturbance_leaves_no_steady_attitude_error():
    disturbance = jnp.array([0.02, -0.02, 0.15])  # the paper's N_2 amplitudes, held constant
    with_integral = np.asarray(eqx.filter_jit(_hold_attitude)(AttitudeLoop(integral_damping=0.5), disturbance))
    without = np.asarray(eqx.filter_jit(_hold_attitude)(AttitudeLoop(), disturbance))
    assert np.abs(with_integral).max() < 5e-3
    assert np.abs(without[2]) > 0.05  # the yaw floor of the torque law (40) without D5
