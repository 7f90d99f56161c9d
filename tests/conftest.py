"""Test configuration: float64 everywhere (importing quadguard enables it), headless
matplotlib."""

import os

os.environ.setdefault("MPLBACKEND", "Agg")

import jax  # noqa: E402

import quadguard  # noqa: E402,F401  (enables jax_enable_x64)

assert jax.config.jax_enable_x64
