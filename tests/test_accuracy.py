"""Speed never comes from accuracy: the default solver settings (the ones every
benchmark uses) reproduce the paper run of a 100 times tighter integration to 1e-3 m
in position and 1e-3 in every constraint margin."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import quadguard  # noqa: F401  (x64)
from quadguard import scenarios
from quadguard.control import CompositeBarrier
from quadguard.simulate import MARGIN_NAMES, simulate


@pytest.mark.slow
def test_default_paper_run_matches_a_100x_tighter_run():
    default = scenarios.paper()
    settings = default.solver
    tight = dataclasses.replace(
        default, solver=dataclasses.replace(settings, rtol=settings.rtol / 100, atol=settings.atol / 100)
    )
    ctrl = CompositeBarrier()
    a, b = simulate(default, ctrl), simulate(tight, ctrl)
    assert a.status == b.status == "completed"
    assert b.num_steps > a.num_steps  # the tight run really is a different integration
    np.testing.assert_allclose(a.t, b.t)
    dp = np.max(np.linalg.norm(a.signals["p"] - b.signals["p"], axis=-1))
    assert dp <= 1e-3, f"position differs by {dp:.3g} m"
    for name in MARGIN_NAMES:
        key = f"margin_{name}"
        dm = np.max(np.abs(a.signals[key] - b.signals[key]))
        assert dm <= 1e-3, f"{key} differs by {dm:.3g}"
