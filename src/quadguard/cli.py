"""The ``quadguard`` command line: a thin layer over the library.

Subcommands: ``run`` (here), and ``compare``, ``scenario``, ``sweep``, each
registered by its own module through ``add_parser(subparsers)``. Exit codes:
0 success, 1 the run ended early (constraint violated, solver stopped), 2 bad
input (the message names what is wrong and how to fix it).
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from pathlib import Path

#: modules that register further subcommands
SUBCOMMAND_MODULES = ("quadguard.compare", "quadguard.scenario_file", "quadguard.sweep")

VARIANTS = ("default", "observer", "regularised", "printed")


def enable_compilation_cache() -> None:
    """JAX's persistent compilation cache, so a second run in a fresh process skips
    most of the compile. Location: ``$QUADGUARD_CACHE_DIR`` or ``~/.cache/quadguard/jax``."""
    import jax

    cache = os.environ.get("QUADGUARD_CACHE_DIR") or str(Path.home() / ".cache" / "quadguard" / "jax")
    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


def make_controller(name: str, variant: str = "default"):
    """A controller by its CLI name (``composite_barrier`` with a variant, or a baseline)."""
    from quadguard.controllers import CONTROLLERS
    from quadguard.errors import QuadguardError

    if name not in CONTROLLERS:
        raise QuadguardError(
            f"unknown controller '{name}'; choose one of: {', '.join(CONTROLLERS)}"
        )
    if name == "composite_barrier":
        from quadguard.controllers import CompositeBarrier

        if variant not in VARIANTS:
            raise QuadguardError(f"unknown variant '{variant}'; choose one of: {', '.join(VARIANTS)}")
        return CompositeBarrier.variants()[variant]
    return CONTROLLERS[name]()


def print_summary_table(summary: dict, console=None) -> None:
    from rich.console import Console
    from rich.table import Table

    console = console or Console()
    table = Table(title=f"{summary['scenario']} / {summary['controller']} ({summary['variant']})")
    table.add_column("metric")
    table.add_column("value", justify="right")

    def fmt(x):
        if x is None:
            return "-"
        if isinstance(x, float):
            return f"{x:.4g}"
        return str(x)

    sat = summary["saturation"]["thrust"]

    def _pair(a, b):
        return f"{fmt(a)} / {fmt(b)}"

    rows = [
        ("status", summary["status"]),
        ("simulated time (s)", summary["duration_s"]),
        ("all signals finite", summary["finite"]),
        ("min safety margin d_a - Omega_a (m)", summary["min_safety_margin"]),
        ("min upper margin Omega_H - d_e (m)", summary["min_upper_margin"]),
        ("min lower margin d_e - eps (m)", summary["min_lower_margin"]),
        ("final d_e (m)", summary["final_tracking_error"]),
        ("final |sdot - v_d|", summary["final_speed_error"]),
        ("final thrust F (N)", summary["final_thrust"]),
        ("peak thrust demanded / delivered (N)", _pair(summary["peak_thrust"], summary["peak_thrust_delivered"])),
        ("thrust limit F_max (N), time saturated (s)", _pair(sat["limit"], sat["time_saturated_s"])),
        ("min u_3 (N)", summary.get("min_u3")),
        ("max attitude error, 2nd half (rad)", summary["max_attitude_error_last_half"]),
        ("least room the constraints left (m)", summary["admissible_room"]["min_margin"]),
        ("solver steps", summary["solver"]["num_steps"]),
        ("compile time (s)", summary["compile_time_s"]),
        ("wall time (s)", summary["wall_time_s"]),
    ]
    for k, v in rows:
        table.add_row(k, fmt(v))
    console.print(table)
    if summary["status"] != "completed":
        console.print(f"[bold red]run ended early:[/] {summary['message']}")
        room = summary["admissible_room"]
        diag = summary.get("diagnosis") or {}
        if diag.get("first_thrust_reversal_t") is not None:
            console.print(
                f"the demanded thrust turned over (u_3 <= 0) at t = {diag['first_thrust_reversal_t']:.2f} s"
                + (
                    f"; before that the stabilising function's Jacobian peaked at |H_p| = {diag['H_p_norm_max']:.3g} 1/s "
                    f"(t = {diag['t_H_p_norm_max']:.2f} s, |G_2| = {diag['G_2_norm_there']:.3g})"
                    if diag.get("H_p_norm_max") is not None
                    else ""
                )
            )
        if room["first_infeasible_t"] is not None:
            console.print(
                f"[bold red]the scenario left no admissible position[/] from t = {room['first_infeasible_t']:.2f} s "
                f"(short by {-room['min_margin']:.3g} m at t = {room['t_min_margin']:.2f} s): "
                "no controller could keep every constraint there"
            )


def run_and_write(scenario, controller, out: Path, *, figures: bool = True, quiet: bool = False):
    """Simulate, write summary.json, trajectory.csv and figures into ``out``.

    Whatever was computed is written even when the run ends early.
    """
    from quadguard import io, metrics
    from quadguard.simulate import simulate

    result = simulate(scenario, controller)
    summ = metrics.summary(result)
    out.mkdir(parents=True, exist_ok=True)
    io.write_trajectory_csv(out / "trajectory.csv", result)
    if figures:
        from quadguard import plots

        summ["figures"] = [str(p.name) for p in plots.plot_run(result, out)]
    io.write_json(out / "summary.json", summ)
    if not quiet:
        print_summary_table(summ)
        print(f"wrote {out}/summary.json, trajectory.csv" + (" and figures" if figures else ""))
    return result, summ


def _cmd_run(args) -> int:
    from quadguard import scenarios

    enable_compilation_cache()
    scenario = scenarios.load(args.scenario, duration=args.duration)
    controller = make_controller(args.controller, args.variant)
    _, summ = run_and_write(scenario, controller, Path(args.out), figures=not args.no_figures)
    return 0 if summ["status"] == "completed" else 1


def add_scenario_options(p: argparse.ArgumentParser) -> None:
    """``--scenario`` and ``--duration``, shared by every command that simulates."""
    p.add_argument("--scenario", default="paper", help="built-in name or scenario file (.toml)")
    p.add_argument("--duration", type=float, default=None, help="horizon in s (default: the scenario's)")


def add_controller_options(p: argparse.ArgumentParser) -> None:
    """``--controller`` and ``--variant`` (see :func:`make_controller`)."""
    p.add_argument("--controller", default="composite_barrier", help="controller name")
    p.add_argument(
        "--variant",
        default="default",
        choices=VARIANTS,
        help="composite-barrier variant: 'default' (D1-D5, docs/deviations.md), 'observer' (D1-D6), 'regularised' (D1-D3, quadguard 0.1's default) or 'printed'",
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="quadguard",
        description="Attacker-resilient constrained path following of a quadrotor (Jin & Hu).",
    )
    sub = parser.add_subparsers(dest="command", required=True)

    run = sub.add_parser("run", help="simulate one scenario with one controller")
    add_scenario_options(run)
    add_controller_options(run)
    run.add_argument("--out", default="results/paper", help="output folder")
    run.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    run.set_defaults(func=_cmd_run)

    for modname in SUBCOMMAND_MODULES:
        try:
            module = importlib.import_module(modname)
        except ModuleNotFoundError as exc:
            if exc.name == modname:
                continue
            raise
        module.add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    from quadguard.errors import QuadguardError

    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except QuadguardError as exc:
        print(f"quadguard: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("quadguard: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
