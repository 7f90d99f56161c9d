"""quadguard benchmarks: ``make bench`` (``python benchmarks/bench.py --out bench.json``).

Measures, on this machine and with the default solver settings (chosen for accuracy:
docs/numerics.md, "Why rtol 1e-5"; never loosened here for speed):

* ``compile_cold_s`` / ``compile_warm_s`` - the compile time ``quadguard run`` reports
  for the paper scenario in a fresh process, first with an empty persistent
  compilation cache, then with the cache the first process filled.
* ``paper_run_wall_s`` / ``paper_realtime_factor`` - the integration of the 20-s paper
  run after compilation (best of the in-process repeats), and simulated seconds per
  wall second.
* ``profile`` - where the paper run's time goes: solver steps (accepted, rejected),
  the cost of one closed-loop right-hand-side evaluation, the share of the wall time
  the RHS evaluations explain, and the trace/lower vs XLA-compile split.
* ``sweep_runs_per_s`` - throughput of the batched sweep program at batch sizes 1, 64
  and 1024 on the paper scenario with randomised attacker starts and disturbance
  amplitudes, over ``sweep_horizon_s`` (2 s by default: see the notes), excluding
  compilation, with the lockstep efficiency (mean / max solver steps in a batch).
* ``sweep_1000_wall_s`` - the whole ``quadguard sweep --n 1000`` command over the same
  horizon in a fresh process (cold compilation cache), with its compile / compute /
  report split and its peak RSS.
* ``sweep_full_horizon`` - the batched program over the full 20-s horizon at a small
  batch, the measured rate and (labelled as such) what it implies for 1000 runs.
* ``paper_run_steps`` - the solver steps of the 20-s paper run (the controller's cost,
  not the solver's: see docs/numerics.md).
* ``sweep_1000_T20_wall_s`` - the whole ``quadguard sweep --n 1000`` command over the
  paper's full 20-s horizon in a fresh process, with its violation rates, in the sweep's
  automatic chunks with a step budget of 3,000 per run (``T20_OPTIONS``), in the sweep's default
  schedule (lanes in fixed streams since the twenty-eighth session) and ``--workers`` (one thread
  per core).
* ``peak_rss_mb`` - the largest resident set of this process and its children.

Prints a table and writes the same numbers, the machine description and notes to
``--out``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

VARY = (
    "attacker.p_a0[0]=uniform(0, 2)",
    "attacker.p_a0[1]=uniform(-2, 0)",
    "attacker.p_a0[2]=uniform(9, 11)",
    "plant.N1.amplitude=uniform(0, 0.3)",
    "plant.N2.amplitude=uniform(0, 0.3)",
)
#: the sampled-data sweep of examples/paper-vehicle.toml: starts, and the sensor noise up to issue 10's
VARY_VEHICLE = (
    "attacker.p_a0[0]=uniform(0, 2)",
    "attacker.p_a0[1]=uniform(-2, 0)",
    "attacker.p_a0[2]=uniform(9, 11)",
    "sensing.sigma_p=uniform(0, 0.01)",
    "sensing.sigma_Theta=uniform(0, 0.0087)",
    "sensing.sigma_p_a=uniform(0, 0.05)",
)
TARGETS = {
    "paper_run_wall_s": ("<=", 1.0),
    "paper_run_steps": ("<", 10_000),
    "sweep_1000_T20_wall_s": ("<=", 120.0),
    "compile_warm_s": ("<", 5.0),
    "sweep_1000_wall_s": ("<=", 60.0),
    "peak_rss_mb": ("<", 4096.0),
    "animate_paper_s": ("<", 60.0),
}


def machine() -> dict:
    info = {"nproc": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version()}
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                info["cpu_model"] = line.split(":", 1)[1].strip()
                break
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal"):
                info["ram_gb"] = round(int(line.split()[1]) / 2**20, 1)
    except OSError:
        pass
    import jax

    info["jax"] = jax.__version__
    info["jax_devices"] = [str(d) for d in jax.devices()]
    info["load_average_at_start"] = list(os.getloadavg())
    return info


def run_child(cmd: list[str], env: dict) -> dict:
    """Run ``cmd``; its wall time, exit code, output tail and peak RSS (os.wait4)."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    out = proc.stdout.read()
    _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    return {
        "wall_s": time.perf_counter() - t0,
        "rc": proc.returncode,
        "peak_rss_mb": usage.ru_maxrss / 1024,
        "tail": out[-2000:],
    }


def cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "quadguard.cli", *args]


def bench_compile(tmp: Path, env: dict, duration: float, tag: str = "") -> dict:
    """Cold and warm `quadguard run` of the paper scenario in fresh processes."""
    res = {}
    for kind in ("cold", "warm"):
        out = tmp / f"run-{kind}{tag}"
        child = run_child(
            cli("run", "--scenario", "paper", "--duration", str(duration), "--out", str(out), "--no-figures"), env
        )
        if child["rc"] != 0:
            raise SystemExit(f"quadguard run ({kind}) failed:\n{child['tail']}")
        summ = json.loads((out / "summary.json").read_text())
        res[kind] = {
            "compile_s": summ["compile_time_s"],
            "integration_wall_s": summ["wall_time_s"],
            "process_wall_s": child["wall_s"],
            "peak_rss_mb": child["peak_rss_mb"],
            "num_steps": summ["solver"]["num_steps"],
            "status": summ["status"],
        }
    return res


def rhs_eval_us(sc, ctrl, n_eval: int, repeats: int = 5) -> float:
    """One closed-loop right-hand side evaluation, in us, timed inside a compiled loop
    (no dispatch overhead): an explicit-Euler chain, each evaluation depending on the
    previous one, so XLA can neither hoist nor skip any of them. The best of
    ``repeats`` timings: one timing alone was noisy enough to put N = 2 above N = 4."""
    import equinox as eqx
    import jax

    from quadguard.simulate import closed_loop_vector_field, initial_state

    @eqx.filter_jit
    def many(y):
        def body(k, y):
            dy = closed_loop_vector_field(k * 1e-5, y, (sc, ctrl))
            return jax.tree_util.tree_map(lambda a, b: a + 1e-5 * b, y, dy)

        return jax.lax.fori_loop(0, n_eval, body, y)

    y0 = initial_state(sc, ctrl)
    jax.block_until_ready(many(y0))
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(many(y0))
        best = min(best, time.perf_counter() - t)
    return best / n_eval * 1e6


def bench_profile(duration: float, repeats: int = 3) -> dict:
    """In-process: compile split, repeated paper runs, the cost of one RHS evaluation."""
    import equinox as eqx
    import jax

    from quadguard import scenarios
    from quadguard.control import CompositeBarrier
    from quadguard.simulate import solve

    sc, ctrl = scenarios.paper(duration=duration), CompositeBarrier()
    fn = eqx.filter_jit(solve)
    t0 = time.perf_counter()
    lowered = fn.lower(sc, ctrl)
    t1 = time.perf_counter()
    compiled = lowered.compile()
    t2 = time.perf_counter()
    walls, raw = [], None
    for _ in range(repeats):
        t = time.perf_counter()
        raw = jax.block_until_ready(compiled(sc, ctrl))
        walls.append(time.perf_counter() - t)
    steps, acc, rej = int(raw.num_steps), int(raw.num_accepted_steps), int(raw.num_rejected_steps)

    rhs_us = rhs_eval_us(sc, ctrl, n_eval=2000)
    # Tsit5 has 7 stages with first-same-as-last: 6 new evaluations per step
    evals = 6 * steps
    best = min(walls)
    return {
        "trace_and_lower_s": t1 - t0,
        "xla_compile_s": t2 - t1,
        "integration_wall_s": walls,
        "integration_wall_best_s": best,
        "num_steps": steps,
        "num_accepted_steps": acc,
        "num_rejected_steps": rej,
        "rhs_eval_us": rhs_us,
        "rhs_evals_estimated": evals,
        "share_of_wall_in_rhs": evals * rhs_us * 1e-6 / best,
        "wall_per_step_us": best / steps * 1e6,
        "status_code": int(raw.result),
    }


def bench_rhs_by_attackers(counts=(1, 2, 4, 8), n_eval: int = 1000) -> dict:
    """The closed loop's right-hand side for the paper scenario with N attackers (copies
    of the paper's attacker, their starts spread round the first one's), in us per
    evaluation, for the default (D7: one safety row for the attackers' summed barrier)
    and for the composite condition (weighted)."""
    import dataclasses

    import jax.numpy as jnp

    from quadguard import scenarios
    from quadguard.control import make_controller

    base = scenarios.paper()
    a0 = base.attackers[0]
    out: dict = {}
    for variant in ("default", "weighted"):
        ctrl = make_controller("composite_barrier", variant)
        out[variant] = {}
        for n in counts:
            angles = 2 * jnp.pi * jnp.arange(n) / n
            starts = [a0.p_a0 + (jnp.array([jnp.cos(a), jnp.sin(a), 0.0]) - jnp.array([1.0, 0.0, 0.0])) for a in angles]
            sc = dataclasses.replace(base, attackers=tuple(dataclasses.replace(a0, p_a0=q) for q in starts))
            out[variant][n] = rhs_eval_us(sc, ctrl, n_eval)
    return out


def bench_sweep(horizon: float, batches: list[int], seed: int = 0, rate_hz: float | None = None) -> dict:
    """Throughput of the batched sweep program (excluding compilation); ``rate_hz``:
    sampled-data control at that rate (the fixed-rate loop)."""
    import jax

    from quadguard.study.sweep.runner import SweepConfig, prepare
    from quadguard.study.sweep.batch import make_batch_fn
    from quadguard.study.sweep.params import sample

    prep = prepare(
        SweepConfig(scenario_ref="paper", n=max(batches), seed=seed, vary=VARY, duration=horizon, rate_hz=rate_hz)
    )
    out = {}
    for B in batches:
        fn = make_batch_fn(prep.scenario, prep.controller, prep.specs)
        idx = np.arange(B)
        vals = [np.asarray(v) for v in sample(list(prep.specs), seed, idx)]
        t0 = time.perf_counter()
        compiled = fn.lower(idx, vals).compile()
        compile_s = time.perf_counter() - t0
        calls = 16 if B == 1 else 1
        steps_max, steps_mean, t_run = [], [], 0.0
        for c in range(calls):
            idx_c = idx + c * B
            vals_c = [np.asarray(v) for v in sample(list(prep.specs), seed, idx_c)]
            t0 = time.perf_counter()
            res = jax.block_until_ready(compiled(idx_c, vals_c))
            t_run += time.perf_counter() - t0
            steps = np.asarray(res["num_steps"])
            steps_max.append(int(steps.max()))
            steps_mean.append(float(steps.mean()))
        out[str(B)] = {
            "runs_per_s": B * calls / t_run,
            "wall_s": t_run,
            "runs": B * calls,
            "compile_s": compile_s,
            "max_steps_in_batch": max(steps_max),
            "mean_steps": float(np.mean(steps_mean)),
            "lockstep_efficiency": float(np.mean(steps_mean) / np.mean(steps_max)),
        }
    return out


#: the 20-s sweep's execution options: a step budget of 3,000 per run (3.9 times the paper run's
#: 766; 6,000 against 1,612 until the tolerances of the twenty-third session), in the sweep's
#: automatic chunks (16 runs on the CPU since the twenty-fourth session; chunks of 64 until then,
#: and without either one chunk of 553 runs had not finished after 17 min: a chunk runs as long
#: as its slowest run, docs/sweeps.md, "Chunk size")
T20_OPTIONS = ("--max-steps", "3000")


def bench_sweep_cli(
    tmp: Path, env: dict, horizon: float, n: int, tag: str = "", scenario: str = "paper", vary: tuple = VARY,
    options: tuple = (),
) -> dict:
    """The whole `quadguard sweep` command in a fresh process with a cold cache."""
    cache = tmp / f"cache-sweep{tag}"
    env = {**env, "QUADGUARD_CACHE_DIR": str(cache)}
    out = tmp / f"sweep-1000{tag}"
    args = ["sweep", "--scenario", scenario, "--duration", str(horizon), "--n", str(n), "--seed", "0",
            "--out", str(out), "--quiet"]
    for v in vary:
        args += ["--vary", v]
    args += list(options)
    child = run_child(cli(*args), env)
    if child["rc"] != 0:
        raise SystemExit(f"quadguard sweep failed:\n{child['tail']}")
    report = json.loads((out / "report.json").read_text())
    manifest = json.loads((out / "manifest.json").read_text())
    return {
        "wall_s": child["wall_s"],
        "peak_rss_mb": child["peak_rss_mb"],
        "chunk_size": manifest["chunk_size"],
        "workers": len(os.sched_getaffinity(0)),  # quadguard sweep's default: one thread per core
        "schedule": manifest.get("schedule"),  # lanes or lockstep (manifest.json)
        "timing": report.get("timing"),
        "rates": {k: v["rate"] for k, v in report["rates"].items()},
        "status_counts": report["status_counts"],
        "options": list(options),
    }


def bench_animate(duration: float) -> dict:
    """Writing flight.mp4 of the paper run (the part `quadguard run --animate` adds)."""
    import quadguard as qg
    from quadguard.plots.animation import animate

    result = qg.simulate(qg.scenario.paper(duration=duration), qg.CompositeBarrier())
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        out = animate(result, Path(tmp) / "flight.mp4")
        wall = time.perf_counter() - t0
        size = out.stat().st_size
    return {"wall_s": wall, "bytes": size, "writer": out.suffix}


def bench_sampled(duration: float, rate_hz: float, batch: int) -> dict:
    """Sampled-data control at ``rate_hz`` against the adaptive continuous-time loop:
    the paper run (best of two, after compilation) and the batched sweep program at
    the full horizon, same draws, same batch."""
    import dataclasses

    import quadguard as qg
    from quadguard.scenario.spec import ControlSettings

    base = qg.scenario.paper(duration=duration)
    sc = dataclasses.replace(base, control=ControlSettings(rate_hz=rate_hz))
    runs = [qg.simulate(sc, qg.CompositeBarrier()) for _ in range(2)]
    best = min(runs, key=lambda r: r.wall_time_s)
    adaptive = bench_sweep(duration, [batch])[str(batch)]
    sampled = bench_sweep(duration, [batch], rate_hz=rate_hz)[str(batch)]
    S = best.signals
    return {
        "rate_hz": rate_hz,
        "paper_run_wall_s": best.wall_time_s,
        "paper_run_status": best.status,
        "paper_run_min_margins": [float(S[f"margin_{k}"].min()) for k in ("safety", "upper", "lower")],
        "paper_run_compile_s": best.compile_time_s,
        "batch": batch,
        "adaptive_runs_per_s": adaptive["runs_per_s"],
        "sampled_runs_per_s": sampled["runs_per_s"],
        "speedup": sampled["runs_per_s"] / adaptive["runs_per_s"],
        "adaptive": adaptive,
        "sampled": sampled,
    }


def bench_full_horizon(batch: int, duration: float) -> dict:
    """The batched program over the paper's full 20-s horizon at one small batch."""
    return bench_sweep(duration, [batch])[str(batch)]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="bench.json")
    parser.add_argument("--sweep-horizon", type=float, default=2.0, help="horizon of the sweep benchmarks, s")
    parser.add_argument("--full-horizon-batch", type=int, default=8, help="batch of the 20-s sweep measurement (0: skip)")
    parser.add_argument("--skip-sweep-T20", action="store_true", help="skip the 1000-run sweep at the full 20-s horizon")
    parser.add_argument("--batches", default="1,64,1024")
    parser.add_argument("--smoke", action="store_true", help="tiny settings to check the script itself (numbers meaningless)")
    args = parser.parse_args(argv)
    duration, n_sweep = 20.0, 1000
    if args.smoke:
        duration, n_sweep, args.sweep_horizon, args.batches = 1.0, 20, 0.2, "1,4"

    import quadguard  # noqa: F401  (x64)

    t_start = time.perf_counter()
    result: dict = {"machine": machine()}
    with tempfile.TemporaryDirectory(prefix="quadguard-bench-") as tmpdir:
        tmp = Path(tmpdir)
        env = {**os.environ, "QUADGUARD_CACHE_DIR": str(tmp / "cache-run"), "MPLBACKEND": "Agg"}
        print("compile (cold, warm) ...", flush=True)
        comp = bench_compile(tmp, env, duration)
        # equinox's runtime checks (eqx.error_if, used inside diffrax/optimistix) are host
        # callbacks by default, and JAX never writes a program with host callbacks to the
        # persistent cache; EQX_ON_ERROR=nan replaces them by NaN propagation
        env_nan = {**env, "QUADGUARD_CACHE_DIR": str(tmp / "cache-run-nan"), "EQX_ON_ERROR": "nan"}
        comp_nan = bench_compile(tmp, env_nan, duration, tag="-nan")
        print("paper run profile ...", flush=True)
        prof = bench_profile(duration)
        print("sweep throughput ...", flush=True)
        batches = [int(b) for b in args.batches.split(",")]
        sweep = bench_sweep(args.sweep_horizon, batches)
        print("sweep of 1000 runs (CLI) ...", flush=True)
        s1000 = bench_sweep_cli(tmp, env, args.sweep_horizon, n_sweep)
        s1000_T20 = None
        if not args.skip_sweep_T20:
            print(f"sweep of {n_sweep} runs (CLI) at the full {duration:g}-s horizon ...", flush=True)
            s1000_T20 = bench_sweep_cli(tmp, env, duration, n_sweep, tag="-T20", options=T20_OPTIONS)
        s1000_vehicle = None
        if not args.skip_sweep_T20:
            print(f"sweep of {n_sweep} runs of examples/paper-vehicle.toml (200 Hz, rotors, wind, noise) ...", flush=True)
            vehicle = str(Path(__file__).resolve().parents[1] / "examples" / "paper-vehicle.toml")
            s1000_vehicle = bench_sweep_cli(
                tmp, env, duration, n_sweep, tag="-vehicle", scenario=vehicle,
                vary=VARY_VEHICLE,
            )
        full = None
        if args.full_horizon_batch > 0:
            print(f"full-horizon sweep at batch {args.full_horizon_batch} ...", flush=True)
            full = bench_full_horizon(args.full_horizon_batch, duration)
        print("sampled-data control at 200 Hz against the adaptive loop ...", flush=True)
        samp = bench_sampled(duration, 200.0, 4 if args.smoke else 32)
        print("right-hand side by number of attackers ...", flush=True)
        by_attackers = bench_rhs_by_attackers((1, 2) if args.smoke else (1, 2, 4, 8), 50 if args.smoke else 1000)
        print("animation of the paper run ...", flush=True)
        anim = bench_animate(duration)
    self_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    child_rss = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    result.update(
        {
            "compile_cold_s": comp["cold"]["compile_s"],
            "compile_warm_s": comp["warm"]["compile_s"],
            "compile_cold_s_EQX_ON_ERROR_nan": comp_nan["cold"]["compile_s"],
            "compile_warm_s_EQX_ON_ERROR_nan": comp_nan["warm"]["compile_s"],
            "paper_run_wall_s": prof["integration_wall_best_s"],
            "paper_run_steps": prof["num_steps"],
            "sweep_1000_T20_wall_s": None if s1000_T20 is None else s1000_T20["wall_s"],
            "paper_realtime_factor": duration / prof["integration_wall_best_s"],
            "paper_duration_s": duration,
            "sweep_horizon_s": args.sweep_horizon,
            "sweep_n": n_sweep,
            "sweep_runs_per_s": {b: v["runs_per_s"] for b, v in sweep.items()},
            "sweep_1000_wall_s": s1000["wall_s"],
            "sweep_1000_peak_rss_mb": s1000["peak_rss_mb"],
            "peak_rss_mb": max(self_rss, child_rss),
            "animate_paper_s": anim["wall_s"],
            "sampled_200hz_paper_run_wall_s": samp["paper_run_wall_s"],
            "sweep_1000_T20_vehicle_200hz_wall_s": None if s1000_vehicle is None else s1000_vehicle["wall_s"],
            "sampled_200hz_sweep_speedup": samp["speedup"],
            "rhs_us_by_attackers": by_attackers["default"],
            "rhs_us_by_attackers_weighted": by_attackers["weighted"],
            "details": {
                "sampled_200hz": samp,
                "sweep_1000_T20_vehicle_200hz": s1000_vehicle,
                "animate": anim,
                "compile": comp,
                "compile_EQX_ON_ERROR_nan": comp_nan,
                "profile": prof,
                "sweep": sweep,
                "sweep_1000": s1000,
                "sweep_1000_T20": s1000_T20,
                "sweep_full_horizon": (
                    None
                    if full is None
                    else {
                        "batch": args.full_horizon_batch,
                        **full,
                        "horizon_s": duration,
                        "implied_1000_run_wall_s_extrapolated": 1000 / full["runs_per_s"],
                    }
                ),
            },
            "bench_wall_s": time.perf_counter() - t_start,
        }
    )
    result["load_average_at_end"] = list(os.getloadavg())
    checks = {}
    for key, (op, limit) in TARGETS.items():
        value = result[key]
        if value is None:  # skipped
            continue
        checks[key] = {"value": value, "target": f"{op} {limit}", "met": value <= limit if op == "<=" else value < limit}
    result["targets"] = checks
    result["smoke"] = bool(args.smoke)
    from quadguard.scenario.spec import SolverSettings

    solver = SolverSettings()  # the notes name the settings the figures were measured at, not a copy of them
    result["notes"] = [
        f"solver settings: the defaults ({solver.solver}, rtol {solver.rtol:g}, atol {solver.atol:g}); "
        "tests/test_closed_loop.py checks them against a 100x tighter run",
        f"sweep_runs_per_s and sweep_1000_wall_s use a {args.sweep_horizon:g}-s horizon of the paper scenario, "
        "not its 20 s; the full-horizon figure is details.sweep_full_horizon (measured at a small batch; its "
        "1000-run time is an extrapolation, labelled so)",
        "paper_realtime_factor = simulated seconds per wall second of integration (after compilation)",
        "compile_*_s is the solve compile that `quadguard run` reports (summary.json compile_time_s): "
        "trace + lower + XLA compile; the persistent cache can only save the XLA part",
        "compile_warm_s: with the default EQX_ON_ERROR=raise, equinox's runtime checks inside diffrax are "
        "host callbacks and JAX does not write such programs to the persistent cache, so the warm compile "
        "is a full compile; *_EQX_ON_ERROR_nan repeat the pair with EQX_ON_ERROR=nan in the environment",
        "peak_rss_mb: the largest resident set of the benchmark process and of each child process",
        "the machine is shared: see machine.load_average_at_start / load_average_at_end",
    ]
    from quadguard import io

    io.write_json(Path(args.out), result)
    print_table(result)
    print(f"wrote {args.out}")
    return 0


def print_table(r: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    m = r["machine"]
    t = Table(title=f"quadguard bench - {m.get('cpu_model', '?')}, {m['nproc']} cores, {m.get('ram_gb', '?')} GB")
    t.add_column("measure")
    t.add_column("value", justify="right")
    t.add_column("target")
    tg = r["targets"]

    def row(label, key, fmt="{:.3g}"):
        target = tg.get(key)
        mark = "" if target is None else f"{target['target']} {'met' if target['met'] else 'NOT met'}"
        t.add_row(label, fmt.format(r[key]), mark)

    row("compile, cold (s)", "compile_cold_s")
    row("compile, warm cache (s)", "compile_warm_s")
    t.add_row("compile, cold / warm with EQX_ON_ERROR=nan (s)",
              f"{r['compile_cold_s_EQX_ON_ERROR_nan']:.3g} / {r['compile_warm_s_EQX_ON_ERROR_nan']:.3g}", "")
    row("paper run wall after compile (s)", "paper_run_wall_s")
    row("paper run solver steps", "paper_run_steps", "{:d}")
    row("flight.mp4 of the paper run (s)", "animate_paper_s")
    row("paper real-time factor", "paper_realtime_factor")
    for b, v in r["sweep_runs_per_s"].items():
        t.add_row(f"sweep runs/s, batch {b} ({r['sweep_horizon_s']:g}-s horizon)", f"{v:.3g}", "")
    row(f"sweep of 1000 runs, wall ({r['sweep_horizon_s']:g}-s horizon) (s)", "sweep_1000_wall_s")
    if r["sweep_1000_T20_wall_s"] is not None:
        row(f"sweep of {r['sweep_n']} runs, wall (full {r['paper_duration_s']:g}-s horizon) (s)", "sweep_1000_T20_wall_s")
        rates = r["details"]["sweep_1000_T20"]["rates"]
        t.add_row("  its violation rates", ", ".join(f"{k} {v:.1%}" for k, v in rates.items()), "")
    full = r["details"]["sweep_full_horizon"]
    if full:
        t.add_row(f"sweep runs/s, batch {full['batch']}, {r['paper_duration_s']:g}-s horizon", f"{full['runs_per_s']:.3g}", "")
        t.add_row(f"  -> 1000 runs at {r['paper_duration_s']:g} s (extrapolated, s)", f"{full['implied_1000_run_wall_s_extrapolated']:.3g}", "")
    s = r["details"]["sampled_200hz"]
    row("paper run at 200 Hz, output held: wall after compile (s)", "sampled_200hz_paper_run_wall_s")
    if r.get("sweep_1000_T20_vehicle_200hz_wall_s") is not None:
        row(f"sweep of {r['sweep_n']} runs, paper-vehicle (200 Hz, rotors, wind, noise), {r['paper_duration_s']:g} s (s)",
            "sweep_1000_T20_vehicle_200hz_wall_s")
    t.add_row(f"  sweep runs/s at batch {s['batch']}, {r['paper_duration_s']:g} s: 200 Hz / adaptive",
              f"{s['sampled_runs_per_s']:.3g} / {s['adaptive_runs_per_s']:.3g} (x{s['speedup']:.2f})", "")
    row("peak RSS (MB)", "peak_rss_mb", "{:.0f}")
    p = r["details"]["profile"]
    t.add_row("paper run: steps (rejected)", f"{p['num_steps']} ({p['num_rejected_steps']})", "")
    t.add_row("paper run: one RHS evaluation (us)", f"{p['rhs_eval_us']:.3g}", "")
    t.add_row("paper run: share of wall in RHS", f"{p['share_of_wall_in_rhs']:.2f}", "")
    Console().print(t)


if __name__ == "__main__":
    sys.exit(main())
