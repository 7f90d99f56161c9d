"""Wind: a steady wind plus Dryden turbulence (MIL-F-8785C), acting on the body through
a linear drag force ``-c_d (v - w)``, added to the paper's N_1.

The turbulence is the output of the Dryden shaping filters driven by white noise,
one per axis, with Taylor's frozen-field hypothesis at the airspeed V::

    H_u(s) = sigma_u sqrt(2 L_u / (pi V)) / (1 + (L_u/V) s)
    H_v(s) = sigma_v sqrt(L_v / (pi V)) (1 + sqrt(3) (L_v/V) s) / (1 + (L_v/V) s)^2
    H_w(s) = sigma_w sqrt(L_w / (pi V)) (1 + sqrt(3) (L_w/V) s) / (1 + (L_w/V) s)^2

so that the one-sided spectra are Phi_u(omega) = sigma_u^2 (2 L_u / (pi V)) / (1 +
(L_u omega / V)^2) and Phi_v = Phi_w = sigma^2 (L / (pi V)) (1 + 3 (L omega / V)^2) /
(1 + (L omega / V)^2)^2, whose integrals over omega in [0, inf) are sigma^2. The
components are taken along the world axes (u along x, v along y, w along z), a
simplification for a slow vehicle. Under sampled-data control the filters are
discretised exactly at the sample period (zero-order hold of the white-noise
integral, Van Loan's method) and the gust is held between samples; a run is
reproducible from its seed (keys ``fold_in(PRNGKey(seed), k)``).

Intensities (MIL-F-8785C, low altitude): W20, the wind at 20 ft, is 15 / 30 / 45 knots
for light / moderate / severe; at altitude h (ft, 10 < h < 1000) L_w = h,
L_u = L_v = h / (0.177 + 0.000823 h)^1.2, sigma_w = 0.1 W20 and
sigma_u = sigma_v = sigma_w / (0.177 + 0.000823 h)^0.4.

``gust_scale`` multiplies the turbulence (the filters' output, so every sigma) and
leaves its scale lengths alone. Since the sigmas are linear in W20 and the lengths do
not depend on it, light turbulence with ``gust_scale`` 2 and 3 is exactly MIL-F-8785C's
moderate and severe at the same altitude: the one number a sweep or an envelope varies
to move through the intensities (``wind.gust_scale=0,1,2,3``).
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
from jax.scipy.linalg import expm
from jaxtyping import Array, Float

from quadguard.model.rigid_body import f64

Scalar = Float[Array, ""]
Vec3 = Float[Array, "3"]

KNOT = 0.514444  # m/s
FOOT = 0.3048  # m
#: W20 of MIL-F-8785C, knots
W20_KNOTS = {"light": 15.0, "moderate": 30.0, "severe": 45.0}


def dryden_low_altitude(intensity: str, altitude_m: float) -> dict[str, float]:
    """``sigma_u, sigma_v, sigma_w`` (m/s) and ``L_u, L_v, L_w`` (m) of MIL-F-8785C below
    1000 ft for ``intensity`` in ``light``, ``moderate``, ``severe``."""
    if intensity not in W20_KNOTS:
        raise ValueError(f"turbulence intensity '{intensity}'; choose one of {', '.join(W20_KNOTS)}")
    h = max(altitude_m / FOOT, 10.0)  # the model's range starts at 10 ft
    den = 0.177 + 0.000823 * h
    sigma_w = 0.1 * W20_KNOTS[intensity] * KNOT
    sigma_uv = sigma_w / den**0.4
    L_uv = h / den**1.2 * FOOT
    return dict(sigma_u=sigma_uv, sigma_v=sigma_uv, sigma_w=sigma_w, L_u=L_uv, L_v=L_uv, L_w=h * FOOT)


class Wind(eqx.Module):
    """Attributes:
    steady: the mean wind, m/s (world frame).
    sigma_u, sigma_v, sigma_w: turbulence intensities, m/s.
    L_u, L_v, L_w: turbulence scale lengths, m.
    airspeed: V of the frozen-field hypothesis, m/s.
    drag: c_d of the drag force ``-c_d (v - w)``, N s/m.
    gust_scale: multiplies the turbulence (module docstring): 2 and 3 turn light into
        moderate and severe.
    seed: PRNG seed of the turbulence.
    """

    steady: Vec3 = eqx.field(converter=f64, default=(0.0, 0.0, 0.0))
    sigma_u: Scalar = eqx.field(converter=f64, default=0.0)
    sigma_v: Scalar = eqx.field(converter=f64, default=0.0)
    sigma_w: Scalar = eqx.field(converter=f64, default=0.0)
    L_u: Scalar = eqx.field(converter=f64, default=1.0)
    L_v: Scalar = eqx.field(converter=f64, default=1.0)
    L_w: Scalar = eqx.field(converter=f64, default=1.0)
    airspeed: Scalar = eqx.field(converter=f64, default=2.0)
    drag: Scalar = eqx.field(converter=f64, default=0.25)
    gust_scale: Scalar = eqx.field(converter=f64, default=1.0)
    seed: Array = eqx.field(converter=lambda x: jnp.asarray(x, dtype=jnp.uint32), default=0)

    @classmethod
    def dryden(cls, intensity: str, altitude_m: float, **kw) -> Wind:
        """MIL-F-8785C low-altitude turbulence of the given intensity (see the module)."""
        return cls(**dryden_low_altitude(intensity, altitude_m), **kw)

    def filters(self) -> tuple[Float[Array, "5 5"], Float[Array, "5 3"], Float[Array, "3 5"]]:
        """``(A, B, C)`` of the five-state shaping filter (u: 1 state, v and w: 2 each),
        driven by three independent white noises of intensity pi."""
        V = self.airspeed
        bu, bv, bw = self.L_u / V, self.L_v / V, self.L_w / V
        g = self.gust_scale
        ku = g * self.sigma_u * jnp.sqrt(2.0 * self.L_u / (math.pi * V))
        kv = g * self.sigma_v * jnp.sqrt(self.L_v / (math.pi * V))
        kw = g * self.sigma_w * jnp.sqrt(self.L_w / (math.pi * V))
        z = jnp.zeros(())
        A = jnp.array(
            [
                [-1.0 / bu, z, z, z, z],
                [z, z, 1.0, z, z],
                [z, -1.0 / bv**2, -2.0 / bv, z, z],
                [z, z, z, z, 1.0],
                [z, z, z, -1.0 / bw**2, -2.0 / bw],
            ]
        )
        B = jnp.zeros((5, 3)).at[0, 0].set(1.0 / bu).at[2, 1].set(1.0 / bv**2).at[4, 2].set(1.0 / bw**2)
        C = (
            jnp.zeros((3, 5))
            .at[0, 0].set(ku)
            .at[1, 1].set(kv).at[1, 2].set(kv * math.sqrt(3.0) * bv)
            .at[2, 3].set(kw).at[2, 4].set(kw * math.sqrt(3.0) * bw)
        )
        return A, B, C

    def discretise(self, T: float) -> tuple[Float[Array, "5 5"], Float[Array, "5 5"], Float[Array, "3 5"]]:
        """``(Phi, chol(Q_d), C)``: x_{k+1} = Phi x_k + chol(Q_d) n_k, n_k ~ N(0, I),
        the exact discretisation at period T (Van Loan)."""
        A, B, C = self.filters()
        Q = math.pi * (B @ B.T)
        M = jnp.block([[-A, Q], [jnp.zeros((5, 5)), A.T]]) * T
        E = expm(M)
        Phi = E[5:, 5:].T
        Qd = Phi @ E[:5, 5:]
        Qd = 0.5 * (Qd + Qd.T) + 1e-30 * jnp.eye(5)
        return Phi, jnp.linalg.cholesky(Qd), C

    def stationary_state(self, key, T: float) -> Float[Array, "5"]:
        """A draw from the filters' stationary distribution (the turbulence at t = 0)."""
        Phi, Lq, _ = self.discretise(T)
        Qd = Lq @ Lq.T
        # P = Phi P Phi^T + Qd, by the doubling iteration (Phi is stable)
        def body(_, carry):
            P, F = carry
            return P + F @ P @ F.T, F @ F

        P, _ = jax.lax.fori_loop(0, 40, body, (Qd, Phi))
        P = 0.5 * (P + P.T) + 1e-30 * jnp.eye(5)
        return jnp.linalg.cholesky(P) @ jax.random.normal(key, (5,), dtype=jnp.float64)

    def initial_state(self, T: float) -> Float[Array, "5"]:
        """The filters' state at t = 0: a stationary draw, from a key of its own."""
        return self.stationary_state(self.key(jnp.uint32(0xFFFFFFFF)), T)

    def advance(self, x: Float[Array, "5"], k, Phi: Float[Array, "5 5"], Lq: Float[Array, "5 5"]) -> Float[Array, "5"]:
        """The filters' exact step over one sample period (``Phi, Lq`` of
        :meth:`discretise`), driven by sample k's draw."""
        return Phi @ x + Lq @ jax.random.normal(self.key(k), (5,), dtype=jnp.float64)

    def key(self, k) -> Array:
        """The key of sample k's draw (a stream apart from the sensor noise's, whatever the seeds)."""
        return jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(self.seed), 0x57494E44), k)

    def drag_force(self, v: Vec3, gust: Vec3) -> Vec3:
        """``-c_d (v - steady - gust)``, N."""
        return -self.drag * (v - self.steady - gust)
