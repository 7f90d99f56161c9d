"""Monte Carlo sweeps: thousands of closed loops as one batched computation.

``quadguard sweep --scenario S --controller C --n N --seed K --out DIR --vary PATH=DIST ...``
draws ``N`` parameter sets (:mod:`quadguard.study.sweep.params`), integrates them in chunks
of the jitted, vmapped closed loop (:mod:`quadguard.study.sweep.batch`), writes each
finished chunk durably (:mod:`quadguard.study.sweep.store`) and ends with one row per run
in ``runs.parquet``/``runs.csv`` and the aggregate ``report.json``/``report.md`` with
figures (:mod:`quadguard.study.sweep.report`). See docs/sweeps.md.

* **One compilation.** The chunk size is fixed for a sweep (the last chunk is padded
  with copies of its last run, whose results are dropped), so every chunk has the
  same shapes and reuses one compiled program; JAX's persistent compilation cache
  (enabled by the CLI) carries it to the next process.
* **Lanes (the default for adaptive-step sweeps; ``--lockstep`` to turn them off).** An
  adaptive-step sweep's runs need not wait for each other: the chunks are dealt to
  :data:`LANE_STREAMS` streams, each thread keeps a stream's chunk's worth of runs in
  flight and starts the next run in the lane of one that ended
  (:mod:`quadguard.study.sweep.lanes`); a chunk is written once its last run has ended.
  The streams fix each run's neighbours, so the table does not depend on ``--workers``
  (docs/sweeps.md, "Lanes").
* **Resumable.** Rerunning the same command computes only the missing chunks; a
  different command on the same folder is refused.
* **Dask.** ``--dask ADDRESS`` sends chunks to a ``dask.distributed`` scheduler;
  each worker process compiles once and the results come back into the same store.

The Python entry point is :func:`run_sweep` (and :func:`rerun` for ``--rerun I``).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import os
import re
import sys
import tempfile
import time
import types
from pathlib import Path
from typing import Any

import numpy as np

from quadguard.errors import QuadguardError

DEFAULT_MEMORY = "2GB"
#: the largest chunk the memory budget may choose (larger batches gain little on CPU)
MAX_AUTO_CHUNK = 1024
#: the largest automatic chunk of an adaptive-step sweep on the CPU. Its runs step in
#: lockstep, so a chunk costs as many steps as its slowest run, and past 8-16 lanes a wider
#: batch saves little per lane on the CPU. Measured on the 2-core machine (docs/sweeps.md,
#: "Chunk size"): 128 of make bench's 20-s paper runs computed in 26.0 s in chunks of 16,
#: 26.7 s in chunks of 8 and 37.5 s in chunks of 64. It is also the number of lanes each
#: stream keeps in flight in lanes (docs/sweeps.md, "Lanes")
LOCKSTEP_CHUNK = 16
FORMAT_VERSION = 1


class SweepError(QuadguardError):
    """A sweep command is malformed (bad --n, --memory, --rerun, [sweep] section ...)."""


# --- configuration -------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class SweepConfig:
    """What defines a sweep's results (its identity in the store) plus where to find
    the scenario.

    Attributes:
        scenario_ref: built-in scenario name or scenario file path, as given.
        controller, variant: the controller (``quadguard.control.make_controller``).
        n: number of runs.
        seed: PRNG seed of the draws.
        vary: ``PATH=DIST`` / ``PATH*=DIST`` specs.
        duration: horizon override, s (``None``: the scenario's).
        rate_hz: sampled-data control at this rate (``None``: the scenario's).
        observer_bandwidth: the attacker observer's bandwidth, rad/s (``None``: the controller's).
        max_steps: each run's solver-step budget (``None``: the scenario's). A run that
            needs more stops as ``max_steps_reached``, counted as not completed. A chunk
            runs in lockstep, as long as its slowest run, so one run that grinds (a
            controller fighting itself at a wall) sets the cost of all of them: the budget
            bounds that.
    """

    scenario_ref: str
    controller: str = "composite_barrier"
    variant: str = "default"
    n: int = 100
    seed: int = 0
    vary: tuple[str, ...] = ()
    duration: float | None = None
    rate_hz: float | None = None
    observer_bandwidth: float | None = None
    max_steps: int | None = None

    def __post_init__(self):
        if not (isinstance(self.n, int) and self.n >= 1):
            raise SweepError(f"--n must be a whole number >= 1; got {self.n!r}")
        if not isinstance(self.seed, int) or self.seed < 0:
            raise SweepError(f"--seed must be a whole number >= 0; got {self.seed!r}")
        # the bound of a scenario file's [solver] max_steps (quadguard.scenario.file)
        if self.max_steps is not None and not (isinstance(self.max_steps, int) and 1 <= self.max_steps <= 100_000_000):
            raise SweepError(f"--max-steps must be a whole number >= 1 and <= 10^8; got {self.max_steps!r}")


def _scenario_file(ref: str) -> Path | None:
    path = Path(ref)
    return path if path.suffix.lower() == ".toml" and path.is_file() else None


def _scenario_text(ref: str) -> str | None:
    path = _scenario_file(ref)
    return path.read_text() if path is not None else None


@dataclasses.dataclass(frozen=True)
class Prepared:
    """A sweep configuration resolved against its scenario."""

    config: SweepConfig
    scenario: Any  # the base Scenario
    controller: Any
    specs: tuple  # VarySpec, sorted by path
    scenario_text: str | None

    @property
    def identity(self) -> dict[str, Any]:
        """The fields that decide the results; a store refuses any other identity."""
        text = self.scenario_text
        return {
            "format": FORMAT_VERSION,
            "scenario": self.scenario.name,
            "scenario_file_sha256": hashlib.sha256(text.encode()).hexdigest() if text is not None else None,
            "duration_s": float(self.scenario.duration),
            "controller": self.config.controller,
            "variant": self.config.variant,
            "n": self.config.n,
            "seed": self.config.seed,
            "vary": [s.text for s in self.specs],
        } | ({"rate_hz": float(self.scenario.control.rate_hz)} if self.scenario.control.rate_hz is not None else {}) | (
            {"observer_bandwidth": self.config.observer_bandwidth} if self.config.observer_bandwidth is not None else {}
        ) | ({"max_steps": self.config.max_steps} if self.config.max_steps is not None else {})

    @property
    def program_key(self) -> str:
        """What the batch program depends on: the identity less the draws. ``n``, ``seed``
        and each spec's distribution enter only the host-side :func:`sample`; the program
        reads a spec's path, scaling and shape. So sweeps that differ only in their draws,
        such as the cells of an envelope along a drawn parameter, share one program."""
        key = {k: v for k, v in self.identity.items() if k not in ("n", "seed", "vary")}
        key["vary"] = [[s.path, s.scale, list(s.shape)] for s in self.specs]
        return json.dumps(key, sort_keys=True)

    @property
    def identity_hash(self) -> str:
        return hashlib.sha256(json.dumps(self.identity, sort_keys=True).encode()).hexdigest()

    @property
    def parameter_columns(self) -> list[str]:
        return [c for s in self.specs for c in s.columns]

    def payload(self) -> str:
        """Everything a (remote) worker needs to rebuild this, as one JSON string."""
        return json.dumps(
            {
                "config": dataclasses.asdict(self.config),
                "scenario_text": self.scenario_text,
                "hash": self.identity_hash,
            },
            sort_keys=True,
        )


def _load_scenario(ref: str, duration: float | None, text: str | None, rate_hz: float | None = None):
    from quadguard import scenario as scenarios

    local = _scenario_file(ref)
    if text is None or (local is not None and local.read_text() == text):
        return scenarios.load(ref, duration=duration, rate_hz=rate_hz)
    # a remote worker without the file: rebuild it from the text the client sent
    digest = hashlib.sha256(text.encode()).hexdigest()[:16]
    folder = Path(tempfile.gettempdir()) / f"quadguard-sweep-{digest}"
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / Path(ref).name
    if not path.exists():
        from quadguard.io import atomic_write_text

        atomic_write_text(path, text)
    return scenarios.load(str(path), duration=duration, rate_hz=rate_hz)


def prepare(config: SweepConfig, scenario_text: str | None = None) -> Prepared:
    """Load the scenario and controller and resolve every vary spec (errors here name
    the bad path or distribution, before anything is compiled)."""
    from quadguard.control import make_controller
    from quadguard.study.sweep.params import check_unique, parse_vary

    if scenario_text is None:
        scenario_text = _scenario_text(config.scenario_ref)
    scenario = _load_scenario(config.scenario_ref, config.duration, scenario_text, config.rate_hz)
    if config.max_steps is not None:
        scenario = dataclasses.replace(scenario, solver=dataclasses.replace(scenario.solver, max_steps=config.max_steps))
    controller = make_controller(config.controller, config.variant, config.observer_bandwidth)
    specs = sorted((parse_vary(scenario, v) for v in config.vary), key=lambda s: s.path)
    check_unique(specs)
    return Prepared(config, scenario, controller, tuple(specs), scenario_text)


@functools.lru_cache(maxsize=4)
def _prepared_from_payload(payload: str) -> Prepared:
    # Per-process cache keyed by the (hashable) JSON payload: a Dask worker process
    # rebuilds the scenario once per sweep, not once per chunk. This and
    # _program_slot are the module's only state, a memo of pure functions.
    data = json.loads(payload)
    cfg = dict(data["config"])
    cfg["vary"] = tuple(cfg["vary"])
    prep = prepare(SweepConfig(**cfg), data["scenario_text"])
    if prep.identity_hash != data["hash"]:
        raise SweepError(
            "this worker resolves the sweep differently from the client (another quadguard "
            "version or scenario?); install the same quadguard on every worker"
        )
    return prep


@functools.lru_cache(maxsize=4)
def _program_slot(program_key: str, chunk_size: int) -> list:
    """The memo of compiled batch programs, one per :attr:`Prepared.program_key` and
    chunk size: a list that holds ``(compiled, compile_s)`` once compiled."""
    return []


def _compiled_chunk(payload: str, chunk_size: int):
    """The compiled batch program of one sweep and chunk size, compiled once per process
    (see :func:`_prepared_from_payload` on the cache) and shared by every sweep of the
    same program (:attr:`Prepared.program_key`).

    Returns:
        ``(compiled, compile_s, compiled_now)``: ``compiled_now`` is whether this call compiled it.
    """
    from quadguard.study.sweep.batch import make_batch_fn
    from quadguard.study.sweep.params import sample

    prep = _prepared_from_payload(payload)
    slot = _program_slot(prep.program_key, chunk_size)
    if slot:
        return (*slot[0], False)
    fn = make_batch_fn(prep.scenario, prep.controller, prep.specs)
    index = np.zeros(chunk_size, dtype=np.int64)
    values = [np.asarray(v) for v in sample(list(prep.specs), prep.config.seed, index)]
    t0 = time.perf_counter()
    compiled = fn.lower(index, values).compile()
    slot.append((compiled, time.perf_counter() - t0))
    return (*slot[0], True)


def chunk_runs(c: int, chunk_size: int, n: int) -> np.ndarray:
    return np.arange(c * chunk_size, min((c + 1) * chunk_size, n), dtype=np.int64)


def _status_columns(metrics: dict[str, np.ndarray], scenario) -> dict[str, list]:
    """Per run: ``status`` (as :func:`quadguard.simulate.classify`, or
    ``infeasible_start``), ``violated_constraint`` (the event that ended it) and
    ``stop_constraint``: the violated constraint, or for a run the solver stopped early
    (step-size collapse, non-finite state, step budget) the constraint with the smallest
    margin at the stop, as ``quadguard run``'s message names it."""
    from quadguard.simulate import MARGIN_NAMES, classify

    out: dict[str, list] = {"status": [], "violated_constraint": [], "stop_constraint": []}
    finals = np.stack([metrics[f"final_{k}_margin"] for k in MARGIN_NAMES], axis=1)
    for i in range(metrics["result_code"].shape[0]):
        if not bool(metrics["feasible"][i]):
            status, violated, stop = "infeasible_start", None, None
        else:
            raw = types.SimpleNamespace(
                result=metrics["result_code"][i],
                t_final=metrics["t_final"][i],
                event_mask=list(metrics["event_mask"][i]),
            )
            status, violation = classify(raw, scenario)
            violated = violation.constraint if violation is not None else None
            if violated in MARGIN_NAMES:
                stop = violated
            elif status != "completed" and np.any(np.isfinite(finals[i])):
                stop = MARGIN_NAMES[int(np.nanargmin(np.where(np.isfinite(finals[i]), finals[i], np.nan)))]
            else:
                stop = None
        out["status"].append(status)
        out["violated_constraint"].append(violated)
        out["stop_constraint"].append(stop)
    return out


def chunk_table(prep: Prepared, runs: np.ndarray, values: list[np.ndarray], out: dict[str, np.ndarray]):
    """A chunk's rows (a ``pyarrow.Table``): each run's drawn values, its ending and its
    metrics (``out``, one entry per run along the leading axis, in the order of ``runs``)."""
    import pyarrow as pa

    from quadguard.study.sweep.batch import METRICS, SERIES_COLUMNS
    from quadguard.study.sweep.params import value_columns

    ends = _status_columns(out, prep.scenario)
    cols: dict[str, Any] = {"run": runs}
    cols.update(value_columns(list(prep.specs), values))
    cols["status"] = ends["status"]
    cols["violated_constraint"] = pa.array(ends["violated_constraint"], type=pa.string())
    cols["stop_constraint"] = pa.array(ends["stop_constraint"], type=pa.string())
    cols["feasible"] = out["feasible"]
    for name in METRICS:
        cols[name] = out[name]
    if "min_u3" in out:
        cols["min_u3"] = out["min_u3"]
    if "min_obstacle_clearance" in out:
        for j in range(out["min_obstacle_clearance"].shape[1]):
            cols[f"min_obstacle_clearance_{j}"] = out["min_obstacle_clearance"][:, j]
    for name in ("num_steps", "num_accepted_steps", "num_rejected_steps"):
        cols[name] = np.asarray(cols[name], dtype=np.int64)
    for name in SERIES_COLUMNS:  # one fixed-size list per run (time-major, attackers last)
        flat = np.ascontiguousarray(out[name], dtype=np.float64).reshape(runs.size, -1)
        cols[name] = pa.FixedSizeListArray.from_arrays(pa.array(flat.ravel()), flat.shape[1])
    return pa.table(cols)


def compute_chunk(payload: str, c: int, chunk_size: int) -> dict[str, Any]:
    """Compute chunk ``c`` of the sweep described by ``payload`` (in this process).

    Returns a dict with the chunk's ``table`` (a ``pyarrow.Table``, one row per run),
    and ``pid``, ``compiled`` and ``compile_s`` (whether and how long this call
    compiled) so callers can see that each process compiles once.
    """
    import jax

    from quadguard.study.sweep.params import sample

    prep = _prepared_from_payload(payload)
    compiled, compile_s, compiled_now = _compiled_chunk(payload, chunk_size)
    runs = chunk_runs(c, chunk_size, prep.config.n)
    if runs.size == 0:
        raise SweepError(f"chunk {c} is past the end of a {prep.config.n}-run sweep")
    padded = np.concatenate([runs, np.full(chunk_size - runs.size, runs[-1], dtype=np.int64)])
    values = [np.asarray(v) for v in sample(list(prep.specs), prep.config.seed, padded)]
    t0 = time.perf_counter()
    out = jax.tree_util.tree_map(lambda x: np.asarray(x)[: runs.size], compiled(padded, values))
    wall = time.perf_counter() - t0
    return {
        "chunk": c,
        "table": chunk_table(prep, runs, [v[: runs.size] for v in values], out),
        "pid": os.getpid(),
        "compiled": compiled_now,
        "compile_s": compile_s if compiled_now else 0.0,
        "wall_s": wall,
    }


# --- memory budget -------------------------------------------------------------------

_UNITS = {"": 1e6, "b": 1, "k": 1e3, "kb": 1e3, "m": 1e6, "mb": 1e6, "g": 1e9, "gb": 1e9,
          "kib": 2**10, "mib": 2**20, "gib": 2**30}


def parse_memory(text: str) -> int:
    """``"2GB"`` -> bytes. Units B, KB, MB, GB (powers of 1000) or KiB, MiB, GiB; a
    bare number is MB."""
    m = re.fullmatch(r"\s*([0-9]*\.?[0-9]+)\s*([A-Za-z]*)\s*", str(text))
    if m is None or m[2].lower() not in _UNITS:
        raise SweepError(f"cannot read --memory '{text}'; write e.g. 2GB, 512MB or 1.5GiB")
    value = float(m[1]) * _UNITS[m[2].lower()]
    if value < 1e6:
        raise SweepError(f"--memory '{text}' is below 1 MB; give the budget for a chunk, e.g. 2GB")
    return int(value)


def bytes_per_run(prep: Prepared) -> int:
    """Estimated device memory of one run in a batch: the saved states (diffrax's
    buffer and a copy), the per-instant metrics, plus a fixed allowance for the
    solver's stages and the controller's intermediates."""
    import jax

    from quadguard.simulate import initial_state

    state = jax.eval_shape(lambda: initial_state(prep.scenario, prep.controller))
    floats = sum(int(np.prod(x.shape)) for x in jax.tree_util.tree_leaves(state))
    n_save = len(prep.scenario.save_times) + 1
    return 8 * n_save * (3 * floats + 40) + 512 * 1024


def chunk_size_for(prep: Prepared, memory: int) -> int:
    """The chunk size a memory budget allows: at least 1, at most ``n`` and
    ``MAX_AUTO_CHUNK``, and at most ``LOCKSTEP_CHUNK`` for an adaptive-step sweep on the
    CPU (a sampled-data sweep steps at a fixed rate, so its lanes have no lockstep to lose)."""
    import jax

    adaptive = prep.scenario.control.rate_hz is None
    cap = LOCKSTEP_CHUNK if adaptive and jax.default_backend() == "cpu" else MAX_AUTO_CHUNK
    return int(max(1, min(cap, prep.config.n, memory // bytes_per_run(prep))))


# --- running ---------------------------------------------------------------------------


@dataclasses.dataclass
class SweepOutcome:
    """What :func:`run_sweep` did.

    Attributes:
        out: the store folder.
        n_runs, chunk_size, n_chunks: the sweep's shape.
        computed_chunks: chunks computed by this call (the others were on disk).
        compile_events: ``(pid, seconds)`` for every chunk whose computation
            compiled the batch program (each process should appear at most once).
        wall_s: wall time of this call, s.
        report: the content of report.json.
    """

    out: Path
    n_runs: int
    chunk_size: int
    n_chunks: int
    computed_chunks: list[int]
    compile_events: list[tuple[int, float]]
    wall_s: float
    report: dict[str, Any] | None


class _Progress:
    """Runs done, runs/s and ETA on stderr (rich), or nothing."""

    def __init__(self, total: int, done: int, quiet: bool):
        self.quiet = quiet
        if quiet:
            return
        from rich.console import Console
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

        self.t0 = time.perf_counter()
        self.start_done = done
        self.bar = Progress(
            TextColumn("[bold]sweep[/]"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("runs"),
            TextColumn("{task.fields[rate]}"),
            TextColumn("ETA"),
            TimeRemainingColumn(),
            console=Console(stderr=True),
            transient=False,
        )
        self.bar.start()
        self.task = self.bar.add_task("sweep", total=total, completed=done, rate="- runs/s")

    def note(self, text: str) -> None:
        if not self.quiet:
            self.bar.console.print(text)

    def advance(self, k: int) -> None:
        if self.quiet:
            return
        task = self.bar.tasks[0]
        new = task.completed + k
        rate = (new - self.start_done) / max(time.perf_counter() - self.t0, 1e-9)
        self.bar.update(self.task, completed=new, rate=f"{rate:.2f} runs/s")

    def close(self) -> None:
        if not self.quiet:
            self.bar.stop()


def compute_chunk_on_worker(payload: str, c: int, chunk_size: int) -> dict[str, Any]:
    """:func:`compute_chunk` as a Dask task: also turns on JAX's persistent
    compilation cache in the worker process (``$QUADGUARD_CACHE_DIR``)."""
    from quadguard.simulate import enable_compilation_cache

    enable_compilation_cache()
    return compute_chunk(payload, c, chunk_size)


def available_cores() -> int:
    """The CPU cores this process may run on (its affinity, not the machine's count)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not on Linux
        return max(1, os.cpu_count() or 1)


def _local_compute(payload: str, chunks: list[int], chunk_size: int, workers: int, lanes: bool = False):
    """Compute ``chunks`` in this process, ``workers`` at a time, yielding each result as
    it finishes.

    One chunk is one XLA program, and its while loop runs on one core: a batch's
    lanes advance in lockstep, and XLA's CPU backend does not split such small
    operations across threads. Chunks are independent, so ``workers`` threads run
    that many programs at once; XLA releases the GIL while a program runs. The
    program is compiled once, before the threads start, and shared by them.

    With ``lanes`` (a sweep :func:`run_sweep` schedules in lanes, which :func:`lane_steps`
    allows), the runs go through lanes instead (:func:`_lane_compute`).
    """
    if lanes:
        yield from _lane_compute(payload, chunks, chunk_size, workers)
        return
    if workers <= 1 or len(chunks) <= 1:
        for c in chunks:
            yield compute_chunk(payload, c, chunk_size)
        return
    from concurrent.futures import FIRST_COMPLETED, ThreadPoolExecutor, wait

    _, compile_s, compiled_here = _compiled_chunk(payload, chunk_size)  # alone, before the threads
    pending = iter(chunks)
    with ThreadPoolExecutor(max_workers=workers, thread_name_prefix="quadguard-chunk") as pool:

        def submit():
            c = next(pending, None)
            if c is not None:  # at most `workers` chunks in flight: memory is workers x a chunk
                running.add(pool.submit(compute_chunk, payload, c, chunk_size))

        running: set = set()
        for _ in range(workers):
            submit()
        while running:
            done, running = wait(running, return_when=FIRST_COMPLETED)
            for fut in done:
                submit()
                res = fut.result()
                if compiled_here:  # the compilation above is this call's, reported once
                    res = {**res, "compiled": True, "compile_s": compile_s}
                    compiled_here = False
                yield res


def lane_steps(prep: Prepared) -> int | None:
    """The segment length in solver steps if this sweep's runs go through lanes
    (:mod:`quadguard.study.sweep.lanes`): an adaptive-step sweep whose step budget has a
    divisor near 200. ``None``: its chunks are computed in lockstep (a sampled-data
    sweep, whose runs take a fixed number of steps, or an awkward budget)."""
    from quadguard.study.sweep.lanes import segment_steps

    if prep.scenario.control.rate_hz is not None:
        return None
    return segment_steps(prep.scenario.solver.max_steps)


@functools.lru_cache(maxsize=4)
def _lane_slot(program_key: str, lanes: int, steps: int) -> list:
    """The memo of compiled lane programs (as :func:`_program_slot`)."""
    return []


def _compiled_lanes(payload: str, lanes: int):
    """The lane programs of one sweep, compiled once per process: ``(fns, compile_s,
    compiled_now)``, ``fns`` a :class:`~quadguard.study.sweep.lanes.LaneFns` whose
    ``step`` and ``reduce`` are the compiled programs."""
    from quadguard.study.sweep.lanes import example_values, make_lane_fns

    prep = _prepared_from_payload(payload)
    steps = lane_steps(prep)
    slot = _lane_slot(prep.program_key, lanes, steps)
    if slot:
        return (*slot[0], False)
    fns = make_lane_fns(prep.scenario, prep.controller, prep.specs, lanes, steps)
    index = np.zeros(lanes, dtype=np.int64)
    values = example_values(prep.specs, lanes)
    mask = np.zeros(lanes, dtype=bool)
    t0 = time.perf_counter()
    seg = fns.empty()
    # the two programs compile side by side: XLA's compiler does not hold the GIL, and on
    # two cores the pair takes the longer one's time, not the sum (docs/sweeps.md, "Lanes")
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(max_workers=2, thread_name_prefix="quadguard-compile") as pool:
        step = pool.submit(lambda: fns.step.lower(seg, index, values, mask, mask).compile())
        reduce = pool.submit(lambda: fns.reduce.lower(seg, index, values).compile())
        fns = dataclasses.replace(fns, step=step.result(), reduce=reduce.result())
    slot.append((fns, time.perf_counter() - t0))
    return (*slot[0], True)


#: the streams of a lane sweep. Chunk ``c`` is computed in stream ``c % S``, each stream
#: one queue of runs through its own lanes, and the threads share out whole streams. A run's
#: last bits depend on the runs beside it in its lanes (:func:`~quadguard.study.sweep.lanes.run_lanes`),
#: and the streams fix those, so the table does not depend on ``--workers``. Eight keep up
#: to eight cores busy; on the 2-core machine they cost about 6% against two, in each
#: stream's tail as its last runs end (docs/sweeps.md, "Lanes")
LANE_STREAMS = 8


def lane_streams(n_chunks: int) -> int:
    """The number of streams of a lane sweep of ``n_chunks`` chunks (:data:`LANE_STREAMS`)."""
    return max(1, min(LANE_STREAMS, n_chunks))


def stream_chunks(k: int, n_chunks: int) -> list[int]:
    """The chunks of stream ``k``, in the order its runs enter the lanes."""
    return list(range(k, n_chunks, lane_streams(n_chunks)))


def _lane_compute(payload: str, chunks: list[int], chunk_size: int, workers: int):
    """Compute ``chunks`` through lanes (:mod:`quadguard.study.sweep.lanes`), in streams
    (:data:`LANE_STREAMS`): ``workers`` threads each take the next stream that holds one of
    ``chunks`` and keep ``chunk_size`` of its runs in flight, and a chunk is yielded (as
    :func:`compute_chunk` returns it) once its last run has ended.

    A stream is always computed whole, also where some of its chunks are already stored
    (a resumed sweep): its runs then meet the same neighbours as in an uninterrupted sweep,
    so the chunks written now are the ones it would have written. Only ``chunks`` are
    yielded. The programs are compiled once, before the threads start, and shared by them."""
    import queue
    import threading

    from quadguard.study.sweep.lanes import run_lanes
    from quadguard.study.sweep.params import sample

    prep = _prepared_from_payload(payload)
    fns, compile_s, compiled_here = _compiled_lanes(payload, chunk_size)
    n_chunks = -(-prep.config.n // chunk_size)
    wanted = set(chunks)
    S = lane_streams(n_chunks)
    mine = sorted({c % S for c in chunks})  # the streams that hold a chunk to compute
    streams: queue.SimpleQueue = queue.SimpleQueue()
    for k in mine:
        streams.put(k)
    n_threads = max(1, min(workers, len(mine)))

    def runs_of(k: int):
        # the stream's runs in their order: its sequence of segments and refills is then
        # fixed by its runs (run_lanes' docstring), whatever thread computes it and when
        mine = np.concatenate([chunk_runs(c, chunk_size, prep.config.n) for c in stream_chunks(k, n_chunks)])
        values = [np.asarray(v) for v in sample(list(prep.specs), prep.config.seed, mine)]
        taken = iter(range(mine.size))

        def next_run():
            j = next(taken, None)
            return None if j is None else (int(mine[j]), [v[j] for v in values])

        return next_run

    results: queue.Queue = queue.Queue()

    def work():
        try:
            while True:
                try:
                    k = streams.get_nowait()
                except queue.Empty:
                    return
                for batch in run_lanes(fns, runs_of(k)):
                    results.put(("runs", batch))
        except BaseException as exc:  # noqa: BLE001 - re-raised in the caller's thread
            results.put(("error", exc))
        finally:
            results.put(("done", None))

    threads = [threading.Thread(target=work, name=f"quadguard-lanes-{k}", daemon=True) for k in range(n_threads)]
    t0 = time.perf_counter()
    for th in threads:
        th.start()
    pending: dict[int, dict[int, tuple]] = {c: {} for c in chunks}
    running = n_threads
    while running:
        kind, item = results.get()
        if kind == "done":
            running -= 1
            continue
        if kind == "error":
            raise item
        index, values, out = item
        for j, i in enumerate(index):
            c = int(i) // chunk_size
            if c not in wanted:  # stored already: computed again only for its neighbours' sake
                continue
            pending[c][int(i)] = ([v[j] for v in values], {k: v[j] for k, v in out.items()})
            members = chunk_runs(c, chunk_size, prep.config.n)
            if len(pending[c]) < members.size:
                continue
            rows = [pending[c].pop(int(r)) for r in members]
            del pending[c]
            chunk_values = [np.stack([v[k] for v, _ in rows]) for k in range(len(rows[0][0]))]
            metrics = {k: np.stack([m[k] for _, m in rows]) for k in rows[0][1]}
            yield {
                "chunk": c,
                "table": chunk_table(prep, members, chunk_values, metrics),
                "pid": os.getpid(),
                "compiled": compiled_here,
                "compile_s": compile_s if compiled_here else 0.0,
                "wall_s": time.perf_counter() - t0,
            }
            compiled_here = False


def _dask_submit(address, payload: str, chunks: list[int], chunk_size: int, tag: str):
    """Yield chunk results from a Dask cluster as they finish."""
    try:
        from dask.distributed import Client, as_completed
    except ImportError:  # pragma: no cover - dask is in the sweep extra
        raise SweepError("--dask needs dask.distributed: pip install 'quadguard[sweep]'") from None
    try:
        client = address if not isinstance(address, str) else Client(address, timeout="20s")
    except OSError as exc:
        raise SweepError(f"cannot reach the Dask scheduler at {address}: {exc}") from None
    own = isinstance(address, str)
    try:
        futures = [
            client.submit(compute_chunk_on_worker, payload, c, chunk_size, key=f"quadguard-sweep-{tag}-{c}", pure=False)
            for c in chunks
        ]
        for fut in as_completed(futures):
            yield fut.result()
    finally:
        if own:
            client.close()


def run_sweep(
    config: SweepConfig,
    out: Path,
    *,
    memory: int | str = DEFAULT_MEMORY,
    chunk_size: int | None = None,
    dask: Any = None,
    workers: int | None = None,
    lanes: bool | None = None,
    figures: bool = True,
    quiet: bool = True,
    max_chunks: int | None = None,
) -> SweepOutcome:
    """Run (or resume) a sweep into the store ``out``.

    Args:
        config: the sweep.
        out: store folder (created; an existing folder must hold the same sweep).
        memory: memory budget of one chunk (bytes or text like ``"2GB"``); sets the
            chunk size of a new store unless ``chunk_size`` is given. A resumed store
            keeps its chunk size.
        chunk_size: runs per chunk (overrides ``memory``).
        dask: a scheduler address (``"tcp://host:8786"``) or a
            ``dask.distributed.Client``; ``None`` computes in this process.
        workers: threads computing in this process (``None``: one per available core,
            :func:`available_cores`). Results do not depend on it.
        lanes: the schedule of an adaptive-step sweep computed in this process.
            ``None`` (the default) or ``True``: its runs go through lanes refilled as
            runs end, in :data:`LANE_STREAMS` streams (:func:`_lane_compute`); each
            thread holds a stream's lanes and a batch of ended runs, two chunks' worth,
            so the automatic chunk size takes half of ``memory``. ``False``: chunks in
            lockstep, each thread holding one chunk (so the automatic chunk size divides
            ``memory`` among the workers), the schedule of ``dask``, whose tables it
            reproduces to the bit. The two schedules agree to the batch's rounding, not
            to the bit (docs/sweeps.md, "Lanes"). Sweeps that :func:`lane_steps` leaves
            in lockstep (sampled-data control, a step budget with no divisor near 200)
            are computed in lockstep either way. A resumed store keeps the schedule it
            was started with (``manifest.json``'s ``schedule``); asking for the other
            one is refused.
        figures: write the figures (the worst runs' from the series their chunks kept;
            a store without them simulates those runs again).
        quiet: no progress bar.
        max_chunks: stop after computing this many chunks (for tests and for
            spreading a sweep over several sessions); the report is written only
            once every chunk exists.

    Returns:
        A :class:`SweepOutcome`.
    """
    from quadguard.study.sweep.store import Store

    t_start = time.perf_counter()
    prep = prepare(config)
    if workers is not None and dask is not None:
        raise SweepError("--workers sets how many chunks this process computes at once; with --dask the cluster's workers compute them: give one of the two")
    if lanes and dask is not None:
        raise SweepError("--lanes computes the runs in this process; with --dask the cluster computes whole chunks: give one of the two")
    if workers is None:
        workers = 1 if dask is not None else available_cores()
    elif not (isinstance(workers, int) and not isinstance(workers, bool) and workers >= 1):
        raise SweepError(f"--workers must be a whole number >= 1; got {workers!r}")
    asked = "lockstep" if (lanes is False or dask is not None or lane_steps(prep) is None) else "lanes"
    if chunk_size is None:
        mem = parse_memory(memory) if isinstance(memory, str) else int(memory)
        if asked == "lanes":
            # a thread's lanes and its batch of ended runs: two chunks, whatever --workers
            chunk_size = chunk_size_for(prep, mem // 2)
        else:
            # each worker holds one chunk; and with several workers, at least one chunk each
            chunk_size = min(chunk_size_for(prep, mem // workers), -(-prep.config.n // workers))
    elif not (isinstance(chunk_size, int) and chunk_size >= 1):
        raise SweepError(f"--chunk-size must be a whole number >= 1; got {chunk_size!r}")
    store = Store.open(Path(out), prep.identity, prep.identity_hash, chunk_size)
    with store:  # the folder is locked for the sweep's life
        if "scenario_ref" not in store.manifest:
            store.update_manifest(scenario_ref=config.scenario_ref, parameter_columns=prep.parameter_columns)
        chunk_size = store.chunk_size
        missing = store.missing_chunks()
        schedule = store.manifest.get("schedule")
        if schedule is None:
            # a new store; or one written before the schedule was recorded, in lockstep
            schedule = asked if len(missing) == store.n_chunks else "lockstep"
            store.update_manifest(schedule=schedule)
        elif schedule != asked and missing and (lanes is not None or dask is not None):
            how = "--dask" if dask is not None else ("--lanes" if lanes else "--lockstep")
            keep = "--lanes (the default), without --dask" if schedule == "lanes" else "--lockstep"
            raise SweepError(
                f"{out} was started {'in lanes' if schedule == 'lanes' else 'in lockstep'}, and {how} would "
                f"compute its other chunks the other way: resume it with {keep}, or choose another --out folder"
            )
        if max_chunks is not None:
            missing = missing[:max_chunks]
        done_runs = prep.config.n - sum(len(store.chunk_runs(c)) for c in store.missing_chunks())
        progress = _Progress(prep.config.n, done_runs, quiet)
        payload = prep.payload()
        compile_events: list[tuple[int, float]] = []
        computed = []
        t_loop = time.perf_counter()
        try:
            if missing:
                if dask is None:
                    progress.note(
                        f"compiling the batched closed loop ({chunk_size} runs per chunk, "
                        f"{min(workers, len(missing))} at a time) ..."
                    )
                    results = _local_compute(payload, missing, chunk_size, workers, schedule == "lanes")
                else:
                    progress.note(f"sending {len(missing)} chunks to the Dask cluster ...")
                    results = _dask_submit(dask, payload, missing, chunk_size, prep.identity_hash[:12])
                for res in results:
                    store.write_chunk(res["chunk"], res["table"])
                    computed.append(res["chunk"])
                    if res["compiled"]:
                        compile_events.append((res["pid"], res["compile_s"]))
                    progress.advance(res["table"].num_rows)
        finally:
            progress.close()
        t_computed = time.perf_counter()
        report = None
        if not store.missing_chunks():
            compile_here = sum(sec for pid, sec in compile_events if pid == os.getpid())
            timing = {
                "this_invocation": True,
                "chunks_computed": len(computed),
                "setup_s": t_loop - t_start,
                "compile_s": compile_here,
                "compute_s": t_computed - t_loop - compile_here,
            }
            report = finalize(store, prep, figures=figures, timing=timing)
    return SweepOutcome(
        out=Path(out),
        n_runs=prep.config.n,
        chunk_size=chunk_size,
        n_chunks=store.n_chunks,
        computed_chunks=sorted(computed),
        compile_events=compile_events,
        wall_s=time.perf_counter() - t_start,
        report=report,
    )


def _numpy_rows(table) -> dict[str, np.ndarray]:
    """Columns as numpy arrays (strings as object arrays, nulls as None)."""
    import pyarrow as pa

    rows = {}
    for name in table.column_names:
        col = table.column(name)
        if pa.types.is_string(col.type) or pa.types.is_large_string(col.type):
            rows[name] = np.asarray(col.to_pylist(), dtype=object)
        else:
            rows[name] = col.to_numpy(zero_copy_only=False)
    return rows


def finalize(
    store, prep: Prepared, *, figures: bool = True, n_worst: int = 3, timing: dict | None = None
) -> dict[str, Any]:
    """Assemble runs.parquet/runs.csv and write report.json, report.md and figures.

    ``timing`` (wall-clock split of the invocation that finished the sweep) goes into
    report.json with the time this step took."""
    t0 = time.perf_counter()
    from quadguard import io
    from quadguard.plots.sweep import plot_margin_histogram, plot_margin_scatter, plot_worst_runs
    from quadguard.study.sweep.report import aggregate, classify_rows, markdown
    from quadguard.study.sweep.store import write_csv, write_parquet

    table, series = split_series(store.read_all())
    write_parquet(store.root / "runs.parquet", table)
    write_csv(store.root / "runs.csv", table)
    rows = _numpy_rows(table)
    report = aggregate(rows, prep.parameter_columns, prep.identity)
    figs: list[str] = []
    if figures:
        masks = classify_rows(rows)
        figs.append(plot_margin_histogram(rows, masks, store.root / "min_safety_margin_hist.png").name)
        worst = report["worst_runs"][:n_worst]
        if worst:
            # from the series the batch kept; a store written before it had them re-simulates
            results = [(i, series_run(series, rows, i) or simulate_run(prep, i)) for i in worst]
            figs.append(plot_worst_runs(results, store.root / "worst_runs_d_a.png").name)
        if report["most_influential_parameter"] is not None:
            figs.append(
                plot_margin_scatter(
                    rows, masks, report["most_influential_parameter"], store.root / "margin_scatter.png"
                ).name
            )
    report["figures"] = figs
    if timing is not None:
        report["timing"] = {**timing, "report_and_figures_s": time.perf_counter() - t0}
    report["files"] = ["runs.parquet", "runs.csv", "report.json", "report.md", *figs]
    io.write_json(store.root / "report.json", report)
    io.atomic_write_text(store.root / "report.md", markdown(report, figs))
    return report


# --- single runs -----------------------------------------------------------------------


def run_scenario(prep: Prepared, i: int):
    """The scenario of run ``i`` (its parameters re-drawn from the seed)."""
    from quadguard.study.sweep.params import apply_all, sample, with_run_noise

    if not (0 <= i < prep.config.n):
        raise SweepError(f"run {i} does not exist; this sweep has runs 0 to {prep.config.n - 1}")
    values = sample(list(prep.specs), prep.config.seed, np.array([i]))
    return with_run_noise(apply_all(prep.scenario, list(prep.specs), [v[0] for v in values]), i)


@dataclasses.dataclass(frozen=True)
class SeriesRun:
    """What the worst-runs figure reads of a run (``t``, ``signals["d_a"]``,
    ``signals["Omega_a"]``, ``status``), from the series its chunk kept: the saved grid
    at every :data:`~quadguard.study.sweep.batch.SERIES_STRIDE`-th point, up to and with
    the end of the run."""

    t: np.ndarray
    signals: dict
    status: str


def split_series(table):
    """A chunk table's ``(table without the series columns, {name: column})``; the second
    is empty for chunks written before the series existed."""
    from quadguard.study.sweep.batch import SERIES_COLUMNS

    series = {name: table.column(name) for name in SERIES_COLUMNS if name in table.column_names}
    return table.drop_columns(list(series)), series


def series_run(series: dict, rows: dict, i: int) -> SeriesRun | None:
    """Run ``i`` as a :class:`SeriesRun`, from :func:`split_series`'s columns and the
    ``run`` and ``status`` columns of the same sorted table; ``None`` where its chunk kept
    no series (written before they existed)."""
    from quadguard.study.sweep.batch import SERIES_COLUMNS

    k = int(np.flatnonzero(rows["run"] == i)[0])
    if len(series) < len(SERIES_COLUMNS) or not all(series[name][k].is_valid for name in SERIES_COLUMNS):
        return None
    t = np.asarray(series["series_t"][k].as_py(), dtype=float)
    # time-major, one value per attacker
    d_a, Om = (np.asarray(series[name][k].as_py(), dtype=float).reshape(t.size, -1) for name in ("series_d_a", "series_Omega_a"))
    keep = np.isfinite(t) & np.concatenate([[True], np.diff(t) > 0])  # the end point once
    return SeriesRun(t=t[keep], signals={"d_a": d_a[keep], "Omega_a": Om[keep]}, status=str(rows["status"][k]))


def simulate_run(prep: Prepared, i: int):
    """Run ``i`` alone with full trajectories (:func:`quadguard.simulate.simulate`,
    whose compilation is memoised per process). Infeasible starts are simulated too
    (they end at once)."""
    from quadguard.simulate import simulate

    return simulate(run_scenario(prep, i), prep.controller, check=False)


def rerun(prep: Prepared, i: int, out: Path, *, figures: bool = True, quiet: bool = False) -> dict[str, Any]:
    """``--rerun I``: run ``i`` alone with ``quadguard run``'s full outputs in
    ``out/rerun-IIIII/`` (summary.json, trajectory.csv, figures, parameters.json).

    Returns the run's summary (with the sweep row's metrics under ``sweep_row`` when
    the sweep has stored that run)."""
    from quadguard import io
    from quadguard.study.run import run_and_write
    from quadguard.study.sweep.params import sample, value_columns

    scenario = run_scenario(prep, i)
    folder = Path(out) / f"rerun-{i:05d}"
    try:
        import quadguard.plots.figures  # noqa: F401
    except ImportError:
        if figures and not quiet:
            print("quadguard.plots.figures is not available; writing the rerun without figures", file=sys.stderr)
        figures = False
    _, summ = run_and_write(scenario, prep.controller, folder, figures=figures, quiet=quiet)
    values = sample(list(prep.specs), prep.config.seed, np.array([i]))
    params = {k: float(v[0]) for k, v in value_columns(list(prep.specs), values).items()}
    info: dict[str, Any] = {"run": i, "parameters": params, "sweep": prep.identity}
    row = _stored_row(Path(out), i)
    if row is not None:
        info["sweep_row"] = row
        summ["sweep_row"] = row
        if not quiet:
            print(
                f"run {i}: min safety margin {summ['min_safety_margin']} (rerun) vs "
                f"{row.get('min_safety_margin')} (sweep); status {summ['status']} vs {row.get('status')}"
            )
    io.write_json(folder / "parameters.json", info)
    return summ


def _stored_row(out: Path, i: int) -> dict[str, Any] | None:
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    path = out / "runs.parquet"
    if path.exists():
        tables = [pq.read_table(path)]
    else:
        tables = [pq.read_table(p) for p in sorted((out / "chunks").glob("chunk-*.parquet"))]
    for t in tables:
        sel = t.filter(pc.equal(t.column("run"), i))
        if sel.num_rows:
            return {k: v[0] for k, v in sel.to_pydict().items()}
    return None


# --- command line ----------------------------------------------------------------------


def _sweep_section(ref: str) -> list[str]:
    """The ``[sweep]`` table of a scenario file as ``PATH=DIST`` specs (none for a
    built-in). The table maps paths to distribution strings
    (:func:`quadguard.scenario.file.load_scenario_file` reads and flattens it), e.g.::

        [sweep]
        "attacker.p_a0[0]" = "uniform(0, 2)"
        "plant.J*" = "uniform(0.8, 1.2)"
    """
    path = _scenario_file(ref)
    if path is None:
        return []
    from quadguard.scenario.file import load_scenario_file

    table = load_scenario_file(path, check=False).sweep or {}
    return [f"{k.strip()}={v}" for k, v in table.items()]


def _merge_vary(file_specs: list[str], cli_specs: list[str]) -> tuple[str, ...]:
    """The file's specs, replaced by a command-line spec of the same path."""

    def path_of(spec: str) -> str:
        return spec.split("=", 1)[0].strip().rstrip("*").replace(" ", "")

    cli_paths = {path_of(s) for s in cli_specs}
    return tuple([s for s in file_specs if path_of(s) not in cli_paths] + list(cli_specs))


def config_from_args(args) -> tuple[SweepConfig, dict[str, Any]]:
    """The sweep config from the command line (its ``--vary`` specs added to, and
    replacing, those of the scenario file's ``[sweep]`` table) and the run options."""
    config = SweepConfig(
        scenario_ref=args.scenario,
        controller=args.controller,
        variant=args.variant,
        n=args.n,
        seed=args.seed,
        vary=_merge_vary(_sweep_section(args.scenario), args.vary or []),
        duration=args.duration,
        rate_hz=args.rate_hz,
        observer_bandwidth=args.observer_bandwidth,
        max_steps=args.max_steps,
    )
    return config, {"memory": args.memory, "chunk_size": args.chunk_size, "workers": args.workers, "lanes": args.lanes}


def _cmd_sweep(args) -> int:
    from quadguard.simulate import enable_compilation_cache

    enable_compilation_cache()
    config, options = config_from_args(args)
    out = Path(args.out)
    if args.rerun is not None:
        prep = prepare(config)
        mpath = out / "manifest.json"
        if mpath.exists():
            manifest = json.loads(mpath.read_text())
            if manifest.get("config_hash") != prep.identity_hash:
                from quadguard.study.sweep.store import _describe_difference

                raise SweepError(
                    f"--rerun {args.rerun}: {out} holds a different sweep "
                    f"({_describe_difference(manifest.get('config', {}), prep.identity)}); give the "
                    "sweep's own command"
                )
        summ = rerun(prep, args.rerun, out, figures=not args.no_figures, quiet=args.quiet)
        return 0 if summ["status"] == "completed" else 1
    outcome = run_sweep(
        config,
        out,
        memory=options["memory"],
        chunk_size=options["chunk_size"],
        dask=args.dask,
        workers=options["workers"],
        lanes=options["lanes"],
        figures=not args.no_figures,
        quiet=args.quiet,
    )
    rep = outcome.report
    if not args.quiet and rep is not None:
        r = rep["rates"]

        def fmt(x):
            if x["rate"] is None:
                return "-"
            return f"{100 * x['rate']:.1f}% [{100 * x['wilson95'][0]:.1f}, {100 * x['wilson95'][1]:.1f}]"

        print(
            f"{outcome.n_runs} runs ({len(outcome.computed_chunks)} of {outcome.n_chunks} chunks computed now, "
            f"{outcome.wall_s:.1f} s): safety violations {fmt(r['safety'])}, performance violations "
            f"{fmt(r['performance'])}, not completed {fmt(r['not_completed'])}; wrote {out}/report.md"
        )
    return 0


def add_parser(subparsers) -> None:
    """Register ``quadguard sweep``."""
    from quadguard.study.options import add_controller_options, add_scenario_options

    p = subparsers.add_parser(
        "sweep",
        help="Monte Carlo sweep: many runs with drawn parameters, rates with confidence intervals",
        description=(
            "Run N closed loops with parameters drawn from distributions, batched (jax.vmap) in "
            "chunks that are saved as they finish; rerunning the same command resumes. "
            "PATH=DIST sets a scenario parameter to a draw, PATH*=DIST scales it by one, e.g. "
            "--vary 'attacker.p_a0[0]=uniform(0, 2)' --vary 'plant.J*=uniform(0.8, 1.2)'. "
            "Distributions: uniform(a, b), loguniform(a, b), normal(mu, sigma), choice(v, ...), "
            "grid(a, b, n). A scenario file's [sweep] table (PATH = \"DIST\") adds specs. See docs/sweeps.md."
        ),
    )
    add_scenario_options(p)
    add_controller_options(p)
    p.add_argument("--n", type=int, default=100, help="number of runs (default 100)")
    p.add_argument("--seed", type=int, default=0, help="PRNG seed of the draws (default 0)")
    p.add_argument("--out", required=True, help="output folder (the durable store)")
    p.add_argument("--vary", action="append", metavar="PATH=DIST", help="a parameter and its distribution (repeatable)")
    p.add_argument("--memory", default=DEFAULT_MEMORY, help=f"memory budget of one chunk, e.g. 4GB (default {DEFAULT_MEMORY})")
    p.add_argument("--chunk-size", dest="chunk_size", type=int, default=None, help="runs per chunk (overrides --memory)")
    p.add_argument(
        "--max-steps", dest="max_steps", type=int, default=None, metavar="N",
        help="each run's solver-step budget; a run that needs more stops as max_steps_reached (default: the scenario's)",
    )
    p.add_argument(
        "--workers", type=int, default=None, metavar="K",
        help="threads computing in this process (default: one per available core); the results do not depend on it",
    )
    schedule = p.add_mutually_exclusive_group()
    schedule.add_argument(
        "--lanes", dest="lanes", action="store_const", const=True, default=None,
        help="(the default) an adaptive-step sweep's runs in lanes refilled as runs end, in fixed streams "
        "(docs/sweeps.md, \"Lanes\")",
    )
    schedule.add_argument(
        "--lockstep", dest="lanes", action="store_const", const=False,
        help="chunks in lockstep instead of lanes: slower where step counts spread, and the table is --dask's to the bit",
    )
    p.add_argument("--dask", default=None, metavar="ADDRESS", help="Dask scheduler address, e.g. tcp://host:8786")
    p.add_argument("--rerun", type=int, default=None, metavar="I", help="re-run run I alone with full outputs")
    p.add_argument("--no-figures", action="store_true", help="skip the figures")
    p.add_argument("--quiet", action="store_true", help="no progress bar or summary line")
    p.set_defaults(func=_cmd_sweep)


__all__ = [
    "DEFAULT_MEMORY",
    "LOCKSTEP_CHUNK",
    "Prepared",
    "SweepConfig",
    "SweepError",
    "SweepOutcome",
    "add_parser",
    "bytes_per_run",
    "chunk_size_for",
    "compute_chunk",
    "config_from_args",
    "finalize",
    "parse_memory",
    "prepare",
    "rerun",
    "run_scenario",
    "run_sweep",
    "simulate_run",
]
