"""A run in segments (quadguard.simulate.start / advance / finish), the integrator of a
sweep's lanes (quadguard.study.sweep.lanes): paused on a step count and resumed from its
saved state, it takes the steps quadguard.simulate.solve takes and saves what it saves,
to the bit, whether it completes, stops at an event or uses its step budget."""

import dataclasses

import equinox as eqx
import jax
import numpy as np
import pytest

from quadguard.control import CompositeBarrier
from quadguard.scenario import paper
from quadguard.simulate import advance, classify, finish, solve, start
from quadguard.study.sweep.lanes import segment_steps
from test_events import _Hover

_solve = eqx.filter_jit(solve)
_start = eqx.filter_jit(start)
_advance = eqx.filter_jit(advance)
_finish = eqx.filter_jit(finish)


def _in_segments(scenario, controller, steps):
    seg = _start(scenario, controller)
    segments = 0
    while not bool(seg.done):
        seg = _advance(scenario, controller, seg, steps)
        segments += 1
    return _finish(scenario, controller, seg), segments


def _assert_same_bits(a, b):
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    assert jax.tree_util.tree_structure(a) == jax.tree_util.tree_structure(b)
    for x, y in zip(la, lb):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def _with_budget(sc, max_steps):
    return dataclasses.replace(sc, solver=dataclasses.replace(sc.solver, max_steps=max_steps))


@pytest.mark.parametrize("budget, status", [(1_000_000, "event"), (20, "budget")])
def test_a_run_in_segments_stops_where_the_solve_stops(budget, status):
    # the hovering law of test_events: the path leaves the vehicle and the upper margin
    # reaches 0 after 30 steps, at 2.52 s; with a budget of 20 the run ends on it first
    sc = _with_budget(paper(duration=20.0), budget)
    whole = _solve(sc, _Hover())
    parts, segments = _in_segments(sc, _Hover(), 5)
    _assert_same_bits(whole, parts)
    assert segments >= 4
    ending, violation = classify(whole, sc)
    if status == "event":
        assert ending == "constraint_violated" and violation.constraint == "upper"
        assert int(whole.num_steps) > 25
    else:
        assert ending == "max_steps_reached" and int(whole.num_steps) == 20 and float(whole.t_final) < 2.5


def test_the_composite_barrier_loop_resumes_to_the_bit():
    # the default law on the paper scenario, paused every 100 steps and out of budget at
    # 400: the first-same-as-last stage, the PID controller's history and the step it
    # proposes all carry over, and the grid saved across the pauses is solve's
    sc = _with_budget(paper(duration=20.0), 400)
    controller = CompositeBarrier()
    whole = _solve(sc, controller)
    parts, segments = _in_segments(sc, controller, 100)
    _assert_same_bits(whole, parts)
    assert segments == 4 and int(whole.num_steps) == 400
    saved = np.isfinite(np.asarray(whole.ts))
    assert 1.0 < float(whole.t_final) < 20.0 and saved.sum() > 100


def test_the_segment_length_divides_the_step_budget():
    assert segment_steps(3000) == 200
    assert segment_steps(1_000_000) == 200
    assert segment_steps(150) == 150
    assert segment_steps(10_007) is None  # a prime: the sweep computes it in lockstep
    with pytest.raises(ValueError, match="multiple"):
        advance(_with_budget(paper(duration=1.0), 1001), _Hover(), None, 200)


def test_lanes_and_dask_are_refused_together(tmp_path):
    from quadguard.study.sweep.runner import SweepConfig, SweepError, run_sweep

    with pytest.raises(SweepError, match="--lanes computes the runs in this process"):
        run_sweep(SweepConfig(scenario_ref="paper", n=2, duration=0.5), tmp_path, lanes=True, dask="tcp://127.0.0.1:1")
