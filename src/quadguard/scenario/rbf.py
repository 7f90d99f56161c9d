"""Radial-basis-function network of Section III: the estimate What^T B_a(Z_a) of v_a.

The attacker velocity is written ``v_a(Z_a) = W_a^T B_a(Z_a) + delta_a(Z_a)`` with
Gaussian basis functions::

    b_k(Z_a) = exp(-(Z_a - nu_k)^T (Z_a - nu_k) / zeta_k^2),   k = 1..n

``W_a`` is ``n x 3`` (row k is ``w_ak^T``). We keep the matrix form throughout:
``G_1^T What^T B_a`` is the paper's ``(G_1 (x) B_a)^T w_a`` and needs no Kronecker
product (see docs/deviations.md, "Kronecker notation").
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float


class RBFNetwork(eqx.Module):
    """Gaussian RBF basis with centres ``nu`` (n x 3) and widths ``zeta`` (n,)."""

    nu: Float[Array, "n 3"]
    zeta: Float[Array, " n"]

    def __check_init__(self):
        if self.nu.ndim != 2 or self.nu.shape[-1] != 3:
            raise ValueError(
                f"RBF centres nu must have shape (n, 3), one row per node; got {self.nu.shape}"
            )
        if self.zeta.shape != self.nu.shape[:1]:
            raise ValueError(
                f"RBF widths zeta must have shape ({self.nu.shape[0]},), one per centre; "
                f"got {self.zeta.shape}"
            )

    @property
    def n(self) -> int:
        return self.nu.shape[0]

    def basis(self, Z_a: Float[Array, "3"]) -> Float[Array, " n"]:
        """B_a(Z_a) = [b_1, ..., b_n]."""
        diff = Z_a[None, :] - self.nu
        return jnp.exp(-jnp.sum(diff * diff, axis=-1) / self.zeta**2)

    def __call__(self, W_hat: Float[Array, "n 3"], Z_a: Float[Array, "3"]) -> Float[Array, "3"]:
        """Network output What^T B_a(Z_a), the estimated attacker velocity."""
        return W_hat.T @ self.basis(Z_a)
