"""Monte Carlo sweeps: parameter paths and distributions, batched = sequential,
durability (kill and resume), Dask, reports.

One sweep configuration (``CONFIG``, chunk size ``CHUNK``) serves every test that
compiles, so the batch program is compiled once in this process (and once more, cold,
by the first subprocess, which fills a persistent compilation cache that the later
subprocesses and the Dask workers read).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

import quadguard  # noqa: F401  (x64)
from quadguard import metrics, scenarios
from quadguard.errors import QuadguardError
from quadguard.simulate import simulate
from quadguard.study.sweep.runner import (
    LOCKSTEP_CHUNK,
    SweepConfig,
    SweepError,
    chunk_size_for,
    parse_memory,
    prepare,
    rerun,
    run_scenario,
    run_sweep,
    series_run,
    simulate_run,
    split_series,
)
from quadguard.study.sweep.batch import SERIES_COLUMNS
from quadguard.study.sweep.params import (
    SweepSpecError,
    check_unique,
    parse_distribution,
    parse_vary,
    sample,
)
from quadguard.study.sweep.report import spearman, wilson_interval
from quadguard.study.sweep.store import SweepStoreError

VARY = (
    "attacker.p_a0[0]=uniform(0, 2)",
    "attacker.p_a0[2]=uniform(8, 11)",
    "plant.N1.amplitude=uniform(0, 0.3)",
    "plant.J*=uniform(0.8, 1.2)",
    "initial.v0[1]=choice(0, 0, 0, 20)",  # 20 m/s sideways: the loop stiffens and stops early
)
CONFIG = SweepConfig(scenario_ref="paper", n=20, seed=7, vary=VARY, duration=1.0)
CHUNK = 2
CLI_ARGS = ["--scenario", "paper", "--n", "20", "--seed", "7", "--duration", "1", "--chunk-size", str(CHUNK)]
for _v in VARY:
    CLI_ARGS += ["--vary", _v]


def read_runs(folder: Path) -> dict:
    return pq.read_table(Path(folder) / "runs.parquet").to_pydict()


def stored_series(folder: Path):
    """A finished sweep's chunks as one sorted table, their series columns, and the run
    and status columns :func:`series_run` reads with them."""
    chunks = pa.concat_tables([pq.read_table(f) for f in sorted((Path(folder) / "chunks").glob("chunk-*.parquet"))])
    chunks = chunks.sort_by("run")
    rest, series = split_series(chunks)
    rows = {"run": rest.column("run").to_numpy(), "status": np.asarray(rest.column("status").to_pylist(), dtype=object)}
    return chunks, series, rows


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    """Persistent compilation cache shared by this module's subprocesses."""
    return tmp_path_factory.mktemp("jax-cache")


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The sweep, computed in this process without interruption."""
    out = tmp_path_factory.mktemp("sweep-ref")
    outcome = run_sweep(CONFIG, out, chunk_size=CHUNK, workers=2, figures=True)  # in lanes (the default), two threads
    return out, outcome


# --- parameters, distributions, sampling (no compilation) ------------------------------


def test_distribution_parsing_and_errors():
    assert parse_distribution("uniform(0, 2)").args == (0.0, 2.0)
    assert parse_distribution(" normal(-1,0.5) ").kind == "normal"
    assert parse_distribution("choice(1, 2.5, -3)").args == (1.0, 2.5, -3.0)
    assert list(parse_distribution("grid(0, 1, 3)").grid_values) == [0.0, 0.5, 1.0]
    for bad, words in [
        ("unifrom(0, 1)", "did you mean 'uniform'"),
        ("uniform(1, 0)", "a < b"),
        ("normal(0, -1)", "sigma > 0"),
        ("grid(0, 1, 2.5)", "whole number"),
        ("uniform(0)", "takes 2 arguments"),
        ("uniform(a, 1)", "finite numbers"),
        ("choice()", "at least one"),
        ("loguniform(0, 1)", "0 < a < b"),
        ("2.0", "cannot read"),
    ]:
        with pytest.raises(SweepSpecError, match=words.replace("(", r"\(")):
            parse_distribution(bad)


def test_paths_are_checked_against_the_scenario():
    sc = scenarios.paper(duration=1.0)
    spec = parse_vary(sc, "plant.J[0, 0]=uniform(0.05, 0.2)")
    assert spec.index == (0, 0) and spec.columns == ["plant.J[0,0]"]
    assert parse_vary(sc, "attacker.p_a0=normal(0, 1)").columns == [f"attacker.p_a0[{i}]" for i in range(3)]
    assert parse_vary(sc, "plant.J*=uniform(0.8, 1.2)").shape == ()
    assert parse_vary(sc, "obstacles[1].radius=uniform(0.1, 1)").nominal == pytest.approx(0.5)
    assert parse_vary(sc, "attacker.law.c[1]=choice(0.4, 0.7)").nominal == pytest.approx(0.55)
    cases = [
        ("attacker.pa0=uniform(0, 1)", "did you mean 'p_a0'.*valid names there: law, p_a0"),
        ("plant.N1.amp[2]=uniform(0, 1)", "valid names there: amplitude, frequency"),
        ("duration=uniform(1, 2)", "static setting.*--duration"),
        ("solver.rtol=uniform(1e-8, 1e-6)", "static setting"),
        ("mission.p_d=uniform(0, 1)", "function"),
        ("initial.sdot0=uniform(0, 1)", "unset"),
        ("plant.J[3, 0]=uniform(0, 1)", "out of range.*shape is \\(3, 3\\)"),
        ("plant.N1=uniform(0, 1)", "plant.N1.amplitude"),
        ("plant.J=grid(0, 1, 3)", "grid needs a single number"),
        ("plant.m", "write PATH=DIST"),
    ]
    for text, words in cases:
        with pytest.raises(SweepSpecError, match=words):
            parse_vary(sc, text)
    with pytest.raises(SweepSpecError, match="both vary attacker.p_a0"):
        check_unique([parse_vary(sc, "attacker.p_a0=uniform(0, 1)"), parse_vary(sc, "attacker.p_a0[1]=uniform(0, 1)")])
    check_unique([parse_vary(sc, "attacker.p_a0[0]=uniform(0, 1)"), parse_vary(sc, "attacker.p_a0[1]=uniform(0, 1)")])


def test_draws_depend_only_on_seed_path_and_run_index():
    sc = scenarios.paper(duration=1.0)
    specs = [parse_vary(sc, v) for v in VARY]
    full = sample(specs, 7, np.arange(10))
    part = sample(specs, 7, np.arange(3, 7))
    for a, b in zip(full, part):
        np.testing.assert_array_equal(a[3:7], b)
    # order of the specs and the presence of others do not matter
    alone = sample([specs[2]], 7, np.arange(10))[0]
    np.testing.assert_array_equal(alone, full[2])
    # another seed gives other draws, inside the distribution's support
    other = sample(specs, 8, np.arange(10))
    assert not np.allclose(other[0], full[0])
    assert np.all((full[0] >= 0) & (full[0] < 2)) and full[2].shape == (10, 3)
    # grids walk through the Cartesian product, first grid slowest, then cycle
    g = [parse_vary(sc, "plant.m=grid(3, 5, 3)"), parse_vary(sc, "design.position.K_v=grid(0.5, 1.0, 2)")]
    m, kv = sample(g, 0, np.arange(7))
    assert list(m) == [3, 3, 4, 4, 5, 5, 3] and list(kv) == [0.5, 1.0, 0.5, 1.0, 0.5, 1.0, 0.5]


def test_wilson_interval_and_spearman():
    lo, hi = wilson_interval(0, 10)
    assert lo == pytest.approx(0.0, abs=1e-15) and hi == pytest.approx(1.96**2 / (10 + 1.96**2), rel=2e-3)
    lo, hi = wilson_interval(5, 10)
    assert (lo, hi) == (pytest.approx(0.2366, abs=1e-4), pytest.approx(0.7634, abs=1e-4))
    lo, hi = wilson_interval(10, 10)
    assert hi == pytest.approx(1.0) and lo == pytest.approx(1 - 1.96**2 / (10 + 1.96**2), rel=2e-3)
    assert all(math.isnan(x) for x in wilson_interval(0, 0))
    x = np.arange(20.0)
    assert spearman(x, x**3) == pytest.approx(1.0)
    assert spearman(x, -np.exp(x)) == pytest.approx(-1.0)


def test_memory_budget_sets_the_chunk_size():
    assert parse_memory("2GB") == 2_000_000_000
    assert parse_memory("1.5GiB") == int(1.5 * 2**30)
    assert parse_memory("512") == 512_000_000
    with pytest.raises(SweepError, match="cannot read --memory"):
        parse_memory("lots")
    # a sampled-data sweep: the memory alone sets it, up to 1024
    prep = prepare(SweepConfig(scenario_ref="paper", n=5000, vary=VARY, rate_hz=200.0))
    small, big = chunk_size_for(prep, parse_memory("100MB")), chunk_size_for(prep, parse_memory("8GB"))
    assert 1 <= small < big <= 1024
    # an adaptive-step one on the CPU: at most LOCKSTEP_CHUNK, since its lanes step in lockstep
    prep = prepare(SweepConfig(scenario_ref="paper", n=5000, vary=VARY))
    assert chunk_size_for(prep, parse_memory("8GB")) == LOCKSTEP_CHUNK == 16
    assert 1 <= chunk_size_for(prep, parse_memory("20MB")) < LOCKSTEP_CHUNK
    assert chunk_size_for(prepare(SweepConfig(scenario_ref="paper", n=3)), parse_memory("8GB")) == 3


# --- the batched computation --------------------------------------------------------


SUMMARY_KEYS = (
    "duration_s",
    "min_safety_margin",
    "min_upper_margin",
    "min_lower_margin",
    "min_d_a",
    "t_min_d_a",
    "final_tracking_error",
    "final_speed_error",
    "final_thrust",
    "peak_thrust",
    "peak_torque",
    "max_attitude_error_last_half",
    "path_progress",
)


@pytest.mark.slow
@pytest.mark.study  # moved out of the default suite to keep it under 15 min (README, make test-studies)
def test_batched_runs_equal_the_same_runs_one_at_a_time(reference):
    out, outcome = reference
    rows = read_runs(out)
    assert rows["run"] == list(range(CONFIG.n))
    prep = prepare(CONFIG)
    stopped = [i for i, s in enumerate(rows["status"]) if s != "completed"]
    assert stopped and len(stopped) < CONFIG.n  # both endings are represented
    for i in (0, 5, 18):  # first chunk, a middle one, the last
        result = simulate(run_scenario(prep, i), prep.controller)
        summ, effort = metrics.summary(result), metrics.control_effort(result)
        assert rows["status"][i] == result.status == "completed"
        for key in SUMMARY_KEYS:
            assert rows[key][i] == pytest.approx(summ[key], rel=1e-6, abs=1e-9), (i, key)
        for key in ("effort_u", "effort_tau"):
            assert rows[key][i] == pytest.approx(effort[key], rel=1e-6), (i, key)
        assert abs(rows["num_steps"][i] - result.num_steps) <= max(2, 0.02 * result.num_steps)
        # the drawn parameters are the ones the run used
        assert rows["attacker.p_a0[0]"][i] == pytest.approx(float(result.scenario.attacker.p_a0[0]))
        assert rows["plant.J*"][i] * 0.109 == pytest.approx(float(result.scenario.plant.J[0, 0]))
    # A run that stops early (20 m/s sideways: the demanded thrust turns over, and the
    # composite barrier stops there, at the end of that solver step). Batched and
    # sequential steps round differently, so the state at the stop (thrust, speed error,
    # effort) is not reproducible to the digit; how and when it stopped, and the margins
    # up to then, are.
    i = stopped[0]
    result = simulate(run_scenario(prep, i), prep.controller)
    summ = metrics.summary(result)
    assert rows["status"][i] == result.status == "thrust_reversed"
    # the stop is the end of a solver step, whose boundaries round differently too: to 10 us
    assert rows["duration_s"][i] == pytest.approx(summ["duration_s"], abs=1e-5)
    for key in ("min_safety_margin", "min_upper_margin", "min_lower_margin", "min_d_a", "path_progress",
                "final_tracking_error"):
        assert rows[key][i] == pytest.approx(summ[key], abs=1e-3), (i, key)
    # one compilation served every chunk of the in-process sweep
    assert len(outcome.compile_events) == 1 and outcome.n_chunks == 10
    # the series each chunk keeps for the worst-runs figure are the run's own d_a(t) and
    # Omega_a(t), on every 5th saved point and at the stop (the figure reads them instead
    # of simulating the run again); runs.parquet leaves them out
    assert not set(SERIES_COLUMNS) & set(rows)
    chunks, series, np_rows = stored_series(out)
    for j in (0, i):
        again = simulate(run_scenario(prep, j), prep.controller)
        kept = series_run(series, np_rows, j)
        assert kept.status == again.status and kept.t[-1] == pytest.approx(again.t[-1], abs=1e-5)
        on_grid = kept.t[:-1] if kept.status != "completed" else kept.t
        idx = np.searchsorted(again.t, on_grid)
        np.testing.assert_allclose(again.t[idx], on_grid, atol=1e-12)
        for name in ("d_a", "Omega_a"):
            np.testing.assert_allclose(kept.signals[name][: idx.size, 0], np.ravel(again.signals[name][idx]), atol=1e-3 if j == i else 1e-8)
        assert np.all(np.diff(kept.t) > 0) and 0.04 <= np.median(np.diff(kept.t)) <= 0.06


@pytest.mark.slow
def test_a_small_sweep_end_to_end_keeps_each_runs_series(tmp_path):
    """The default suite's sweep: four half-second runs in two chunks on two workers, one
    of them thrown sideways at 20 m/s so that its thrust turns over. The report's figures
    come from the series the chunks kept (no run is simulated again), and those series are
    the runs' own: they end at the run's end, their safety margin ends at the row's final
    one, and it never dips below the row's least one (they are every 5th saved point)."""
    config = SweepConfig(
        scenario_ref="paper", n=4, seed=3, duration=0.5,
        vary=("attacker.p_a0[0]=uniform(0, 2)", "initial.v0[1]=choice(0, 20)"),
    )
    outcome = run_sweep(config, tmp_path, chunk_size=2, workers=2, figures=True)
    rows = read_runs(tmp_path)
    assert set(rows["status"]) == {"completed", "thrust_reversed"}
    assert outcome.n_chunks == 2 and len(outcome.compile_events) == 1
    report = json.loads((tmp_path / "report.json").read_text())
    assert sorted(report["figures"]) == ["margin_scatter.png", "min_safety_margin_hist.png", "worst_runs_d_a.png"]
    assert (tmp_path / "worst_runs_d_a.png").stat().st_size > 10_000
    assert not set(SERIES_COLUMNS) & set(rows)
    assert not any(c.startswith("series_") for c in (tmp_path / "runs.csv").read_text().splitlines()[0].split(","))
    chunks, series, np_rows = stored_series(tmp_path)
    for k, run in enumerate(rows["run"]):
        kept = series_run(series, np_rows, run)
        margin = kept.signals["d_a"][:, 0] - kept.signals["Omega_a"][:, 0]
        assert kept.status == rows["status"][k] and kept.t[0] == 0.0
        assert kept.t[-1] == pytest.approx(rows["duration_s"][k], abs=1e-12)
        assert margin[-1] == pytest.approx(rows["final_safety_margin"][k], abs=1e-9)
        assert margin.min() >= rows["min_safety_margin"][k] - 1e-12
        assert np.all(np.diff(kept.t) > 0) and kept.t.size >= 1 + int(rows["duration_s"][k] / 0.05 + 1e-9)
    # a chunk written before the series existed reads as nulls there, and its runs have none
    older = pa.concat_tables([chunks.drop_columns(list(SERIES_COLUMNS)).slice(0, 1), chunks.slice(1)], promote_options="default")
    mixed = split_series(older)[1]
    assert series_run(mixed, np_rows, 0) is None and series_run(mixed, np_rows, 1) is not None


@pytest.mark.slow
@pytest.mark.study  # moved out of the default suite to keep it under 15 min (README, make test-studies)
def test_chunks_computed_two_at_a_time_equal_one_at_a_time(reference, tmp_path):
    """The reference sweep ran on two threads (sharing one compiled program); one thread
    gives the same table to the bit, and compiles nothing: the streams, not the threads,
    fix each run's neighbours in its lanes."""
    ref_out, _ = reference
    serial = run_sweep(CONFIG, tmp_path / "serial", chunk_size=CHUNK, workers=1, figures=False)
    assert serial.compile_events == []  # the reference's program, from this process's memo
    assert read_runs(tmp_path / "serial") == read_runs(ref_out)
    with pytest.raises(SweepError, match="--workers must be a whole number >= 1"):
        run_sweep(CONFIG, tmp_path / "bad", chunk_size=CHUNK, workers=0)
    with pytest.raises(SweepError, match="with --dask the cluster's workers compute them"):
        run_sweep(CONFIG, tmp_path / "bad", chunk_size=CHUNK, workers=2, dask="tcp://127.0.0.1:1")


@pytest.fixture(scope="module")
def lockstep(tmp_path_factory):
    """The sweep in chunks in lockstep (``--lockstep``), the schedule of ``--dask``."""
    out = tmp_path_factory.mktemp("sweep-lockstep")
    run_sweep(CONFIG, out, chunk_size=CHUNK, workers=2, lanes=False, figures=False)
    return out


@pytest.mark.slow
@pytest.mark.study
def test_lanes_compute_every_run_once_with_the_lockstep_numbers(reference, lockstep, tmp_path):
    """The reference sweep went through lanes (the default): two lanes per stream,
    refilled as runs end. Every run was computed once, into its own chunk; the runs that
    take the same steps as in lockstep have its numbers to the batch's rounding (the stiff
    ones may end otherwise: docs/sweeps.md, "Lanes"); and a sweep stopped part-way and
    resumed, which computes a stream with stored chunks again for its neighbours' sake,
    gives the uninterrupted table to the bit."""
    ref_out, outcome = reference
    assert json.loads((ref_out / "manifest.json").read_text())["schedule"] == "lanes"
    assert json.loads((lockstep / "manifest.json").read_text())["schedule"] == "lockstep"
    assert outcome.computed_chunks == list(range(CONFIG.n // CHUNK))
    lanes, lock = read_runs(ref_out), read_runs(lockstep)
    assert lanes["run"] == list(range(CONFIG.n))
    same = np.asarray(lanes["num_steps"]) == np.asarray(lock["num_steps"])
    assert same.sum() >= CONFIG.n // 2
    for name in ("min_safety_margin", "min_upper_margin", "min_lower_margin", "peak_thrust", "duration_s"):
        np.testing.assert_allclose(np.asarray(lanes[name])[same], np.asarray(lock[name])[same], rtol=1e-4, err_msg=name)
    # stopped after 3 of the 10 chunks (streams 0-2 of 8 computed, chunks 8 and 9 of
    # streams 0 and 1 not written), then resumed
    part = run_sweep(CONFIG, tmp_path / "part", chunk_size=CHUNK, workers=2, figures=False, max_chunks=3)
    assert part.computed_chunks == [0, 1, 2] and part.report is None
    resumed = run_sweep(CONFIG, tmp_path / "part", chunk_size=CHUNK, workers=2, figures=False)
    assert resumed.computed_chunks == list(range(3, 10))
    assert read_runs(tmp_path / "part") == lanes
    # a store keeps its schedule: the other one is refused while chunks are missing
    run_sweep(CONFIG, tmp_path / "mixed", chunk_size=CHUNK, workers=2, figures=False, max_chunks=1)
    with pytest.raises(SweepError, match="was started in lanes, and --lockstep would compute"):
        run_sweep(CONFIG, tmp_path / "mixed", chunk_size=CHUNK, lanes=False, figures=False)


@pytest.mark.slow
@pytest.mark.study  # moved out of the default suite to keep it under 15 min (README, make test-studies)
def test_report_and_figures(reference):
    out, outcome = reference
    report = json.loads((out / "report.json").read_text())
    assert report["n_runs"] == 20 and report["config"]["vary"] == sorted(VARY, key=lambda v: v.split("=")[0].rstrip("*"))
    for key in ("safety", "performance", "not_completed"):
        r = report["rates"][key]
        assert r["n"] == report["n_feasible"] and 0 <= r["wilson95"][0] <= r["rate"] <= r["wilson95"][1] <= 1
    assert set(report["distributions"]) >= {"min_safety_margin", "final_tracking_error", "effort_u"}
    # the 20 m/s sideways starts drive the loop against the upper performance bound until
    # the demanded thrust turns over: performance violations, attributed at the stop
    rows = read_runs(out)
    stopped = [i for i, st in enumerate(rows["status"]) if st == "thrust_reversed"]
    assert stopped and all(rows["stop_constraint"][i] == "upper" for i in stopped)
    assert all(rows["final_upper_margin"][i] < 0.5 for i in stopped)
    assert report["rates"]["performance"]["count"] == len(stopped) == report["rates"]["not_completed"]["count"]
    assert report["solver_stop_closest_constraint_counts"] == {"upper": len(stopped)}
    assert report["violated_constraint_counts"] == {"thrust_reversal": len(stopped)}
    assert report["rates"]["safety"]["count"] == 0
    # the attacker's height start sets its distance: it drives the safety margin
    assert report["most_influential_parameter"] == "attacker.p_a0[2]"
    for fig in report["figures"]:
        assert (out / fig).stat().st_size > 10_000
    assert len(report["figures"]) == 3
    text = (out / "report.md").read_text()
    assert "Wilson" in text and "attacker.p_a0[0]" in text
    csv_lines = (out / "runs.csv").read_text().strip().splitlines()
    assert len(csv_lines) == 21 and csv_lines[0].startswith('"run"')


@pytest.mark.slow
@pytest.mark.study  # moved out of the default suite to keep it under 15 min (README, make test-studies)
def test_same_command_resumes_and_other_command_is_refused(reference, tmp_path):
    out, _ = reference
    again = run_sweep(CONFIG, out, chunk_size=7, figures=False)  # the store keeps its chunk size
    assert again.computed_chunks == [] and again.chunk_size == CHUNK
    other = SweepConfig(scenario_ref="paper", n=20, seed=8, vary=VARY, duration=1.0)
    with pytest.raises(SweepStoreError, match='seed: 7 there, 8 here'):
        run_sweep(other, out, chunk_size=CHUNK)
    (tmp_path / "stray.txt").write_text("not a sweep")
    with pytest.raises(SweepStoreError, match="holds no sweep manifest"):
        run_sweep(CONFIG, tmp_path, chunk_size=CHUNK)


@pytest.mark.slow
@pytest.mark.study  # moved out of the default suite to keep it under 15 min (README, make test-studies)
def test_rerun_reproduces_the_stored_run(reference):
    out, _ = reference
    rows = read_runs(out)
    i = 11
    summ = rerun(prepare(CONFIG), i, out, figures=False, quiet=True)
    folder = out / f"rerun-{i:05d}"
    assert (folder / "trajectory.csv").exists() and (folder / "summary.json").exists()
    params = json.loads((folder / "parameters.json").read_text())["parameters"]
    assert params["attacker.p_a0[0]"] == rows["attacker.p_a0[0]"][i]
    assert summ["min_safety_margin"] == pytest.approx(rows["min_safety_margin"][i], rel=1e-6)
    with pytest.raises(SweepError, match="runs 0 to 19"):
        rerun(prepare(CONFIG), 20, out)


def _cli(args, env, **kw):
    return subprocess.Popen(
        [sys.executable, "-m", "quadguard.cli", "sweep", *args],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        **kw,
    )


@pytest.mark.slow
@pytest.mark.study
def test_killed_sweep_resumes_to_the_uninterrupted_result(reference, cache_dir, tmp_path):
    ref_out, _ = reference
    out = tmp_path / "killed"
    env = {**os.environ, "QUADGUARD_CACHE_DIR": str(cache_dir), "MPLBACKEND": "Agg"}
    args = [*CLI_ARGS, "--out", str(out), "--no-figures", "--quiet"]
    proc = _cli(args, env)
    first = out / "chunks" / "chunk-00000.parquet"
    deadline = time.monotonic() + 600
    while not first.exists():
        assert proc.poll() is None, proc.communicate()[0]
        assert time.monotonic() < deadline, "the sweep wrote no chunk in 600 s"
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done_before = {p.name: p.stat().st_mtime_ns for p in (out / "chunks").glob("chunk-*.parquet")}
    assert 1 <= len(done_before) < 10, "the kill should land mid-sweep"
    assert not (out / "runs.parquet").exists()
    resumed = _cli(args, env)
    log = resumed.communicate(timeout=600)[0]
    assert resumed.returncode == 0, log
    # chunks finished before the kill were kept, not recomputed
    for name, mtime in done_before.items():
        assert (out / "chunks" / name).stat().st_mtime_ns == mtime
    assert not list((out / "chunks").glob(".*tmp"))
    assert read_runs(out) == read_runs(ref_out)


@pytest.mark.slow
@pytest.mark.study
def test_second_sweep_on_the_same_folder_is_refused_and_the_first_finishes(reference, cache_dir, tmp_path):
    """Two real processes, one folder: the second is refused in one line (exit 2) while
    the first holds the lock, and the first's result is the uninterrupted one."""
    ref_out, _ = reference
    out = tmp_path / "shared"
    env = {**os.environ, "QUADGUARD_CACHE_DIR": str(cache_dir), "MPLBACKEND": "Agg"}
    args = [*CLI_ARGS, "--out", str(out), "--no-figures", "--quiet"]
    first = _cli(args, env)
    deadline = time.monotonic() + 600
    while not (out / "manifest.json").exists():
        assert first.poll() is None, first.communicate()[0]
        assert time.monotonic() < deadline, "the first sweep never opened its folder"
        time.sleep(0.01)
    second = _cli(args, env)
    log2 = second.communicate(timeout=300)[0]
    assert first.poll() is None, "the first sweep ended before the second was refused; the test proves nothing"
    assert second.returncode == 2, log2
    lines = [ln for ln in log2.splitlines() if ln.strip()]
    assert len(lines) == 1 and "in use by another quadguard sweep" in lines[0], log2
    log1 = first.communicate(timeout=600)[0]
    assert first.returncode == 0, log1
    assert read_runs(out) == read_runs(ref_out)


def test_a_lock_dies_with_its_holder(tmp_path):
    """A live holder refuses a second opener; SIGKILL the holder and the folder opens."""
    from quadguard.study.sweep.store import Store

    folder = tmp_path / "locked"
    code = f"from quadguard.study.sweep.store import Store; lock = Store.lock({str(folder)!r}); print('held', flush=True); import time; time.sleep(600)"
    holder = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(SweepStoreError, match="in use by another quadguard sweep"):
            Store.lock(folder)
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
    assert (folder / Store.LOCK_NAME).exists()  # the stale file is left behind ...
    Store.lock(folder).release()  # ... and does not block


@pytest.mark.slow
@pytest.mark.study
def test_dask_local_cluster_matches_in_process(lockstep, cache_dir, tmp_path, monkeypatch):
    """Dask computes whole chunks in lockstep: its table is ``--lockstep``'s to the bit."""
    distributed = pytest.importorskip("dask.distributed")
    ref_out = lockstep
    monkeypatch.setenv("QUADGUARD_CACHE_DIR", str(cache_dir))  # inherited by the workers
    with distributed.LocalCluster(
        n_workers=2, processes=True, threads_per_worker=1, dashboard_address=None
    ) as cluster:
        # through the address, as `quadguard sweep --dask ADDRESS` does
        outcome = run_sweep(CONFIG, tmp_path / "dask", chunk_size=CHUNK, dask=cluster.scheduler_address, figures=False)
        with distributed.Client(cluster) as client:
            worker_pids = set(client.run(os.getpid).values())
    assert outcome.computed_chunks == list(range(10))
    pids = [pid for pid, _ in outcome.compile_events]
    assert len(pids) == len(set(pids)), "a worker compiled more than once"
    assert set(pids) <= worker_pids and os.getpid() not in pids
    assert read_runs(tmp_path / "dask") == read_runs(ref_out)


def test_cli_reports_bad_input_on_one_line(tmp_path, capsys):
    from quadguard.cli import main

    code = main(["sweep", "--out", str(tmp_path / "x"), "--n", "3", "--vary", "attacker.pa0[0]=uniform(0, 1)"])
    err = capsys.readouterr().err
    assert code == 2 and "did you mean 'p_a0'" in err and len(err.strip().splitlines()) == 1
    code = main(["sweep", "--out", str(tmp_path / "y"), "--n", "0"])
    assert code == 2 and "--n must be" in capsys.readouterr().err
    code = main(["sweep", "--out", str(tmp_path / "z"), "--n", "3", "--workers", "0"])
    err = capsys.readouterr().err
    assert code == 2 and "--workers must be a whole number >= 1" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "x").exists() and not (tmp_path / "z").exists()
    with pytest.raises(QuadguardError):
        SweepConfig(scenario_ref="paper", seed=-1)


def test_step_budget_is_part_of_the_identity_and_checked(tmp_path, capsys):
    from quadguard.cli import main

    budget = dataclasses.replace(CONFIG, max_steps=3000)
    prep = prepare(budget)
    assert prep.scenario.solver.max_steps == 3000 and prep.identity["max_steps"] == 3000
    assert "max_steps" not in prepare(CONFIG).identity  # stores made without a budget keep their identity
    assert prep.identity_hash != prepare(CONFIG).identity_hash
    code = main(["sweep", "--out", str(tmp_path / "z"), "--n", "3", "--max-steps", "0"])
    err = capsys.readouterr().err
    assert code == 2 and "--max-steps must be a whole number >= 1" in err and len(err.strip().splitlines()) == 1


@pytest.mark.slow
def test_a_run_past_its_step_budget_stops_and_says_so():
    # the budget is the solver's, whatever the law: the potential-field baseline's loop
    # compiles in a fraction of the composite barrier's
    prep = prepare(dataclasses.replace(CONFIG, duration=0.5, max_steps=5, controller="potential_field"))
    result = simulate_run(prep, 0)
    assert result.status == "max_steps_reached" and 0.0 < result.t[-1] < 0.5
    assert result.num_steps == 5


def test_scenario_file_sweep_table_adds_specs(tmp_path):
    from quadguard.cli import build_parser
    from quadguard.study.sweep.runner import config_from_args

    text = (Path(__file__).parents[1] / "examples" / "paper.toml").read_text()
    path = tmp_path / "paper-sweep.toml"
    path.write_text(text + '\n[sweep]\n"attacker.p_a0[0]" = "uniform(0, 2)"\n"plant.J*" = "uniform(0.9, 1.1)"\n')
    args = build_parser().parse_args(
        ["sweep", "--scenario", str(path), "--out", str(tmp_path / "o"), "--vary", "plant.J*=uniform(0.5, 1.5)"]
    )
    config, _ = config_from_args(args)
    prep = prepare(config)
    assert [s.text for s in prep.specs] == ["attacker.p_a0[0]=uniform(0, 2)", "plant.J*=uniform(0.5, 1.5)"]
    assert prep.identity["scenario_file_sha256"] is not None


@pytest.mark.parametrize(
    "argv, names",
    [
        (["sweep", "--out", "x", "--lanes", "--lockstep"], "--lockstep"),
        (["sweep", "--n", "3"], "--out"),
        (["sweep", "--out", "x", "--bogus"], "--bogus"),
        (["run", "--variant", "nope"], "nope"),
        (["compare", "--bogus"], "quadguard compare --help"),
        ([], "command"),
    ],
)
def test_a_bad_command_line_is_refused_on_one_line(argv, names, tmp_path, capsys, monkeypatch):
    """argparse's own errors (a conflict, a missing or unknown option, a bad choice) come
    on one line, with exit 2, like the project's, not after argparse's usage block."""
    from quadguard.cli import main

    monkeypatch.chdir(tmp_path)
    code = main(argv)
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and names in err and "--help" in err
    assert not (tmp_path / "x").exists()
    assert main(["sweep", "--help"]) == 0 and "--lockstep" in capsys.readouterr().out
