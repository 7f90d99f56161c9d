"""Test configuration: float64 everywhere (importing quadguard enables it), headless
matplotlib."""

import os

os.environ.setdefault("MPLBACKEND", "Agg")
# The suite gets a persistent compilation cache of its own, never the user's
# ~/.cache/quadguard/jax: twice this session a suite run sharing that cache (700
# entries, written by other runs meanwhile) died with a segmentation fault inside
# JAX's cache write (compilation_cache.put_executable_and_time).
if "QUADGUARD_CACHE_DIR" not in os.environ:
    import tempfile

    os.environ["QUADGUARD_CACHE_DIR"] = tempfile.mkdtemp(prefix="quadguard-test-cache-")

import jax  # noqa: E402

import quadguard  # noqa: E402,F401  (enables jax_enable_x64)

assert jax.config.jax_enable_x64

# Property tests draw the same examples on every run, so that `make test` is reproducible;
# HYPOTHESIS_PROFILE=explore draws new ones (to look for failures, not for CI).
from hypothesis import settings  # noqa: E402

settings.register_profile("reproducible", derandomize=True)
settings.register_profile("explore", derandomize=False)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "reproducible"))
