"""The attacker observer: velocity and acceleration of the attacker from its measured
position alone.

A third-order linear observer with a triple pole at ``-omega_o``::

    e = p_a - phat_a
    phat_a' = vhat_a + 3 omega_o e,   vhat_a' = ahat_a + 3 omega_o^2 e,   ahat_a' = omega_o^3 e

The error dynamics ``(s + omega_o)^3 e = s^3 p_a`` pass a constant attacker jerk with an
error of ``jerk / omega_o^3`` in position and ``3 jerk / omega_o^2`` in velocity, so for a
smooth attacker the velocity error is bounded, which is what the robust terms of the
composite barrier need (docs/deviations.md, D6). Started at ``phat_a(0) = p_a(0)``,
``vhat_a(0) = ahat_a(0) = 0``.

Two filters for the law's own inputs under sensor noise follow: the vehicle's position
through a complementary filter with its measured velocity (:class:`PositionFilter`, D15)
and the attackers' positions through a second observer of the form above, at the
bandwidth that is best for the position estimate (:class:`AttackerPositionFilter`, D16).
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

Vec3 = Float[Array, "3"]


class ObserverState(eqx.Module):
    p_a_hat: Vec3  # estimate of the attacker position
    v_a_hat: Vec3  # ... of its velocity
    a_a_hat: Vec3  # ... of its acceleration


#: ``B`` of :class:`AttackerObserver`'s noise law, m/s^2 (its docstring); also the CBF-QP filter's
NOISE_BUDGET = 0.0035


class AttackerObserver(eqx.Module):
    """Attributes:
    bandwidth: ``omega_o``, rad/s: with a noiseless measurement, and the most the
        noise law below allows.
    noise_budget: ``B``, or ``None`` for ``omega_o`` fixed at ``bandwidth``. Position
        noise of density ``r = sigma^2 T_s`` (white at the sample period) leaves the
        acceleration estimate, which the composite barrier feeds forward into u (D6),
        with noise of order ``sqrt(r) omega_o^(5/2)`` (its filter rises as w^2 up to
        omega_o). Holding that to ``B`` gives ``omega_o = min(bandwidth, (B^2 / r)^(1/5))``.
        B = 0.0035 m/s^2 puts omega_o at 1 rad/s for 5 cm at 200 Hz: half the 2 rad/s
        at which issue 10's full case (noise, rotors, turbulence) first fails on
        RotorPy's aerodynamics, where every seed holds at 1 rad/s
        (docs/deviations.md, section 8; B = 0.02, 2 rad/s there, until the
        thirteenth session).
    """

    bandwidth: float = eqx.field(static=True, default=20.0)
    noise_budget: float | None = eqx.field(static=True, default=NOISE_BUDGET)

    def __check_init__(self):
        if not self.bandwidth > 0:
            raise ValueError(f"AttackerObserver.bandwidth must be positive; got {self.bandwidth!r}")
        if self.noise_budget is not None and not self.noise_budget > 0:
            raise ValueError(f"AttackerObserver.noise_budget must be positive or None; got {self.noise_budget!r}")

    def bandwidth_for(self, noise_density):
        """``omega_o`` for a measurement of noise density ``r`` (m^2 s):
        ``min(bandwidth, (B^2 / r)^(1/5))``, and ``bandwidth`` where r = 0."""
        if self.noise_budget is None:
            return self.bandwidth
        r = jnp.asarray(noise_density, dtype=jnp.float64)
        noisy = r > 0
        w = (self.noise_budget**2 / jnp.where(noisy, r, 1.0)) ** 0.2
        return jnp.where(noisy, jnp.minimum(self.bandwidth, w), self.bandwidth)

    def init(self, p_a0: Vec3) -> ObserverState:
        return _at_rest(p_a0)

    def __call__(self, p_a: Vec3, state: ObserverState, bandwidth=None) -> ObserverState:
        """The time derivative of the observer state, given the measured ``p_a`` (at
        ``bandwidth`` if given, else at the static one)."""
        return _triple_pole(p_a, state, self.bandwidth if bandwidth is None else bandwidth)


def _at_rest(p_a0) -> ObserverState:
    """The module docstring's start: ``phat_a(0) = p_a(0)``, ``vhat_a(0) = ahat_a(0) = 0``;
    ``p_a0`` is (3,), or (N, 3) for one observer per attacker."""
    p_a0 = jnp.asarray(p_a0, dtype=jnp.float64)
    return ObserverState(p_a_hat=p_a0, v_a_hat=jnp.zeros_like(p_a0), a_a_hat=jnp.zeros_like(p_a0))


def _triple_pole(p_a, state: ObserverState, w) -> ObserverState:
    """The module docstring's observer at bandwidth ``w``: the state's time derivative."""
    e = p_a - state.p_a_hat
    return ObserverState(
        p_a_hat=state.v_a_hat + 3.0 * w * e,
        v_a_hat=state.a_a_hat + 3.0 * w**2 * e,
        a_a_hat=w**3 * e,
    )


#: ``c`` of :class:`AttackerPositionFilter`: the noise gain of the position estimate,
#: ``(1/2 pi) int |H(j x)|^2 dx`` for ``H(s) = (3 s^2 + 3 s + 1) / (s + 1)^3``
POSITION_NOISE_GAIN = 33.0 / 16.0


class AttackerPositionFilter(eqx.Module):
    """The attacker's measured position, filtered for the law's barriers (D16).

    The same third-order observer as :class:`AttackerObserver`, a second one, whose
    position estimate ``phat_a`` the law runs on in place of the measurement. The first
    observer's bandwidth is set by the noise of its acceleration estimate, which the law
    feeds forward (1 rad/s at issue 10's 5 cm and 200 Hz); its position estimate then
    lags a manoeuvring attacker by metres. This one is set by the position estimate's
    own error. For white noise of density ``r = sigma^2 T_s`` its variance per axis is
    ``c r omega`` (``c = 33/16``, :data:`POSITION_NOISE_GAIN`), and an attacker jerk
    ``J`` leaves a lag of ``J / omega^3``; their sum of squares is least at
    ``omega = (6 J^2 / (c r))^(1/7)``, 5.8 rad/s for 5 cm at 200 Hz and J = 1 m/s^3
    (1.2 cm of noise per axis, 5 mm of lag).

    Attributes:
        jerk: ``J``, m/s^3, the attacker's jerk the lag is sized for.
        bandwidth: the most ``omega`` may be, rad/s.
    """

    jerk: float = eqx.field(static=True, default=1.0)
    bandwidth: float = eqx.field(static=True, default=20.0)

    def __check_init__(self):
        if not self.jerk > 0:
            raise ValueError(f"AttackerPositionFilter.jerk must be positive; got {self.jerk!r}")
        if not self.bandwidth > 0:
            raise ValueError(f"AttackerPositionFilter.bandwidth must be positive; got {self.bandwidth!r}")

    def bandwidth_for(self, noise_density):
        """``omega`` for a measurement of noise density ``r`` (m^2 s):
        ``min(bandwidth, (6 J^2 / (c r))^(1/7))``, and ``bandwidth`` where r = 0."""
        r = jnp.asarray(noise_density, dtype=jnp.float64)
        noisy = r > 0
        w = (6.0 * self.jerk**2 / (POSITION_NOISE_GAIN * jnp.where(noisy, r, 1.0))) ** (1.0 / 7.0)
        return jnp.where(noisy, jnp.minimum(self.bandwidth, w), self.bandwidth)

    def init(self, p_a0) -> ObserverState:
        return _at_rest(p_a0)

    def __call__(self, p_a, state: ObserverState, bandwidth) -> ObserverState:
        """The time derivative of the filter's state, given the measured ``p_a``."""
        return _triple_pole(p_a, state, bandwidth)


class PositionFilter(eqx.Module):
    """The vehicle's own position through a complementary filter with its measured
    velocity, for sampled-data control with declared position noise (D15)::

        phat_k = z_k + (1 - kappa) (phat_k^- - z_k),    phat_(k+1)^- = phat_k + T v_k

    at each sample k, z_k the measured position and v_k the measured velocity. The
    estimate's noise, for white position noise of standard deviation sigma, is
    sigma sqrt(kappa / (2 - kappa)); holding it to ``B`` gives
    ``kappa = 2 B^2 / (sigma^2 + B^2)`` (1, the measurement itself, where sigma <= B).

    Attributes:
        reserve_share: ``B`` as a share of the tube's lower reserve at its ceiling,
            ``eps / (1 + c_e)`` (the distance from d_e = eps at which eta_e = -c_e, for
            Omega_H >> eps): B = reserve_share eps / (1 + c_e), so that 1 / reserve_share
            standard deviations of the estimate's noise fit in that reserve.
    """

    reserve_share: float = eqx.field(static=True, default=1.0 / 3.0)

    def __check_init__(self):
        if not 0.0 < self.reserve_share <= 1.0:
            raise ValueError(f"PositionFilter.reserve_share must be in (0, 1]; got {self.reserve_share!r}")

    def budget(self, eps, ceiling):
        """``B``, m: the estimate's noise the filter allows."""
        return self.reserve_share * eps / (1.0 + ceiling)

    def gain(self, sigma, eps, ceiling):
        """``kappa`` in (0, 1] for position noise of standard deviation ``sigma``."""
        B = self.budget(eps, ceiling)
        return jnp.minimum(1.0, 2.0 * B**2 / (sigma**2 + B**2))

    def update(self, z: Vec3, prior: Vec3, kappa):
        """The estimate at a sample: the measurement ``z`` corrected towards the prior
        (``kappa = 1`` gives ``z`` itself, bit for bit)."""
        return z + (1.0 - kappa) * (prior - z)
