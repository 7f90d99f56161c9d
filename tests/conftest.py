"""Test configuration: float64 everywhere (importing quadguard enables it), headless
matplotlib."""

import os

os.environ.setdefault("MPLBACKEND", "Agg")
# The suite runs without JAX's persistent compilation cache (QUADGUARD_CACHE_DIR=off,
# unless the caller names one): in one long pytest process, jaxlib 0.10.2 died with a
# segmentation fault inside the cache write (compilation_cache.put_executable_and_time),
# on the user's cache and, in CI, on a fresh temporary one. Subprocess tests that check
# the cache name their own folder.
os.environ.setdefault("QUADGUARD_CACHE_DIR", "off")

import jax  # noqa: E402

import numpy as np  # noqa: E402

import quadguard  # noqa: E402,F401  (enables jax_enable_x64)

assert jax.config.jax_enable_x64

#: the sensing of issue 10's target case, in one place for every test that flies it
#: (tests/test_sensing.py on quadguard's plant, tests/test_rotorpy.py on RotorPy's):
#: 1 cm on the vehicle's position, 0.5 degree on its attitude, 5 cm on the attacker's
ISSUE10_NOISE = dict(sigma_p=0.01, sigma_Theta=float(np.deg2rad(0.5)), sigma_p_a=0.05)

# Property tests draw the same examples on every run, so that `make test` is reproducible;
# HYPOTHESIS_PROFILE=explore draws new ones (to look for failures, not for CI).
from hypothesis import settings  # noqa: E402

settings.register_profile("reproducible", derandomize=True)
settings.register_profile("explore", derandomize=False)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "reproducible"))


# Each test module's compiled programs are dropped when it ends. Without this the one
# pytest process holds every closed loop it ever compiled (several hundred by the end of
# the suite); twice, in CI and in a fresh clone, XLA's CPU compiler then segfaulted at the
# same late test (tests/test_sampled.py), which passes on its own.
import gc  # noqa: E402

import pytest  # noqa: E402


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    yield
    jax.clear_caches()
    gc.collect()


# Modules that share a session-scoped run (below) are one xdist group, so that one worker
# runs them and compiles the run once; every other module is a group of its own, so that
# `--dist loadgroup` (the Makefile's) places each module whole on one worker, as
# `--dist loadfile` would. The hook runs before xdist's own, which reads the mark.
SHARED_RUNS = {
    "tests/test_plots.py": "paper-short-run",
    "tests/test_animation.py": "paper-short-run",
    "tests/test_actuators.py": "paper-short-run",
}


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(config, items):
    for item in items:
        module = item.nodeid.split("::")[0]
        item.add_marker(pytest.mark.xdist_group(SHARED_RUNS.get(module, module)))


@pytest.fixture(scope="session")
def paper_short_runs():
    """The paper scenario's first 2 s under the default controller, as it is
    (``"default"``: the figures and animation drawn from a run) and with its thrust limit
    below hover (``"thrust_limited"``: how saturation is reported, tests/test_actuators.py).
    F_max is an array leaf, so one compilation serves both. The arrays outlive the
    module-end release of compiled programs above."""
    import equinox as eqx
    import jax.numpy as jnp

    import quadguard as qg

    sc = qg.scenarios.paper(duration=2.0)
    limited = eqx.tree_at(lambda s: s.plant.F_max, sc, jnp.asarray(0.9 * 4.0 * 9.81, dtype=jnp.float64))
    ctrl = qg.CompositeBarrier()
    return {"default": qg.simulate(sc, ctrl), "thrust_limited": qg.simulate(limited, ctrl)}


@pytest.fixture(scope="session")
def paper_short_run(paper_short_runs):
    """The paper scenario's first 2 s under the default controller (see above)."""
    return paper_short_runs["default"]
