"""Lanes: an adaptive-step sweep's runs in a fixed batch of lanes, refilled as runs end.

A batch of adaptive-step runs advances in lockstep: one program steps every lane at
once, so a batch costs as many steps as its slowest run, and a lane whose run has
ended computes masked steps until the last one ends. On the paper's 20-s sweep, where
most runs take about 900 steps and a few grind to the 3,000-step budget, that wasted
nearly half of the work in chunks of 16 (docs/sweeps.md, "Lanes").

Here the runs go through ``lanes`` slots instead. One program (:func:`make_lane_fns`)
advances every slot by a segment of a few hundred steps
(:func:`quadguard.simulate.advance`); between segments the host takes the runs that have
ended out of their slots and starts the next runs of the queue in them. A run in a slot
takes the steps :func:`quadguard.simulate.solve` takes, to the bit of the batch's
rounding (:func:`run_lanes` on what that rounding depends on). What is left of
the lockstep is the rest of a segment when a run ends, and the sweep's tail, when the
queue is empty and the last runs finish.

The runs that have ended are reduced to their metrics
(:func:`quadguard.study.sweep.batch.reduce_solution`) in batches of ``lanes`` by a
second program.

The default schedule of an adaptive-step sweep in one process (``quadguard sweep``;
``--lockstep`` turns it off). A run's last bits depend on the runs beside it
(:func:`run_lanes`), so the runner deals the chunks to fixed streams, each one queue of
:func:`run_lanes` (:func:`quadguard.study.sweep.runner._lane_compute`): the neighbours, and
the table, are then the same whatever ``--workers``.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Iterator

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from quadguard.control.base import AbstractController
from quadguard.scenario.spec import Scenario
from quadguard.simulate import advance, finish, start
from quadguard.study.sweep.batch import initial_margins, reduce_solution
from quadguard.study.sweep.params import VarySpec, apply_all, sample, with_run_noise

#: the longest segment, in solver steps, between two refills. A run that ends wastes the
#: rest of its segment; a shorter one costs a host round trip per segment (measured in
#: docs/sweeps.md, "Lanes")
MAX_SEGMENT = 200
#: a shorter segment than this costs more in round trips than the lanes save
MIN_SEGMENT = 50


def segment_steps(budget: int) -> int | None:
    """The segment length for a run's step budget: the largest divisor of the budget
    that is at most MAX_SEGMENT (a run must end its budget on a segment's end, as
    :func:`~quadguard.simulate.advance` requires), or ``None`` where that is below
    MIN_SEGMENT (then the sweep computes its chunks in lockstep)."""
    for k in range(min(MAX_SEGMENT, budget), MIN_SEGMENT - 1, -1):
        if budget % k == 0:
            return k
    return None


@dataclasses.dataclass(frozen=True)
class LaneFns:
    """The two programs of a lane sweep (jitted, vmapped over the lanes).

    ``step(seg, run_index, values, restart, idle) -> seg``: starts the lanes marked
    ``restart`` afresh on their run (``run_index``, ``values``), marks ``idle`` lanes
    ended, and advances every other lane by ``steps`` solver steps.
    ``reduce(seg, run_index, values) -> metrics``: the metrics of ended runs.
    ``empty()``: a new batch of lanes, to start from (every lane to be restarted) or to
    collect ended runs in (new each time: :func:`_put` donates it)."""

    step: Callable
    reduce: Callable
    empty: Callable
    steps: int
    lanes: int


def make_lane_fns(
    base: Scenario, controller: AbstractController, specs: tuple[VarySpec, ...], lanes: int, steps: int
) -> LaneFns:
    def scenario(i, v):
        return with_run_noise(apply_all(base, specs, v), i)

    def one_step(seg, i, v, restart, idle):
        sc = scenario(i, v)
        seg = jax.tree_util.tree_map(lambda new, old: jnp.where(restart, new, old), start(sc, controller), seg)
        seg = dataclasses.replace(seg, done=seg.done | idle)
        return advance(sc, controller, seg, steps)

    def one_reduce(seg, i, v):
        sc = scenario(i, v)
        out = reduce_solution(sc, controller, finish(sc, controller, seg))
        out.update(initial_margins(sc, controller))
        return out

    index = jnp.zeros(lanes, dtype=jnp.int64)
    shape = jax.eval_shape(
        lambda i, v: jax.vmap(lambda i, v: start(scenario(i, v), controller))(i, v), index, example_values(specs, lanes)
    )

    def empty():
        return jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), shape)

    return LaneFns(
        step=eqx.filter_jit(jax.vmap(one_step)),
        reduce=eqx.filter_jit(jax.vmap(one_reduce)),
        empty=empty,
        steps=steps,
        lanes=lanes,
    )


def example_values(specs: tuple[VarySpec, ...], lanes: int) -> list[np.ndarray]:
    """Drawn values of the programs' shapes (run 0's, in every lane)."""
    return [np.asarray(v) for v in sample(list(specs), 0, np.zeros(lanes, dtype=np.int64))]


def run_lanes(
    fns: LaneFns, next_run: Callable[[], tuple[int, list[np.ndarray]] | None]
) -> Iterator[tuple[np.ndarray, list[np.ndarray], dict[str, np.ndarray]]]:
    """Compute runs through the lanes until ``next_run`` has none left.

    ``next_run()`` gives a run's ``(index, values)`` (one array per spec, without the
    batch axis) or ``None``. Yields ``(run indices, values, metrics)`` for batches of
    ended runs, in the order they ended (each array with a leading axis of the batch).

    A run's numbers depend on the runs beside it and on when it starts, in the last bits:
    XLA's CPU code for a batch does not give every lane the same rounding (a run started
    one segment later differs by 1e-16 after 200 steps, which a stiff run grows to 1e-2;
    docs/sweeps.md, "Lanes"). The sequence here is fixed by the runs ``next_run`` gives
    and their step counts, so the same runs in the same order give the same numbers to the
    bit; another order, or another share of the runs, gives numbers that agree to that
    rounding only."""
    L = fns.lanes
    seg = fns.empty()
    index = np.zeros(L, dtype=np.int64)
    values: list[np.ndarray] | None = None
    active = np.zeros(L, dtype=bool)
    restart = np.zeros(L, dtype=bool)

    def fill(lane: int) -> bool:
        nonlocal values
        nxt = next_run()
        if nxt is None:
            return False
        i, v = nxt
        if values is None:
            values = [np.zeros((L,) + np.shape(x), dtype=np.asarray(x).dtype) for x in v]
        index[lane] = i
        for col, x in zip(values, v):
            col[lane] = x
        return True

    for lane in range(L):
        active[lane] = fill(lane)
    if not active.any():
        return
    for lane in range(L):  # idle lanes start a copy of a real run, and stay ended
        if not active[lane]:
            index[lane] = index[0]
            for col in values:
                col[lane] = col[0]
    restart[:] = True
    # the ended runs wait for their reduction in a batch of their own, on the device
    ended = fns.empty()
    ended_index = np.zeros(L, dtype=np.int64)
    ended_values = [np.zeros_like(v) for v in values]
    count = 0

    def flush():
        out = fns.reduce(ended, jnp.array(ended_index), [jnp.array(v) for v in ended_values])
        out = jax.tree_util.tree_map(lambda x: np.asarray(x)[:count], out)
        return ended_index[:count].copy(), [v[:count].copy() for v in ended_values], out

    while active.any():
        # the program runs asynchronously and may read its host inputs while it runs (on
        # the CPU even jnp.array does not copy them at once): it must be done before this
        # loop writes them again. Without the wait, two threads' repeats of one sweep
        # differed in a few runs (docs/sweeps.md, "Lanes")
        seg = fns.step(seg, jnp.array(index), [jnp.array(v) for v in values], jnp.array(restart), jnp.array(~active))
        jax.block_until_ready(seg)
        restart[:] = False
        done = np.asarray(seg.done)
        for lane in np.flatnonzero(active & done):
            ended = _put(ended, seg, lane, count)
            ended_index[count] = index[lane]
            for col, v in zip(ended_values, values):
                col[count] = v[lane]
            count += 1
            active[lane] = restart[lane] = fill(lane)
            if count == L:
                yield flush()
                count = 0
    if count:
        yield flush()


@functools.partial(jax.jit, donate_argnums=0)
def _put(batch, seg, lane, slot):
    """``batch`` with lane ``lane`` of ``seg`` in its slot ``slot``."""
    return jax.tree_util.tree_map(lambda b, x: b.at[slot].set(x[lane]), batch, seg)
