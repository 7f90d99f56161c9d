"""The ``quadguard`` command line: a thin layer over the library.

Subcommands: ``run`` and ``animate`` (here), and ``compare``, ``scenario``, ``sweep``, each
registered by its own module through ``add_parser(subparsers)``. Exit codes:
0 success, 1 the run ended early (constraint violated, solver stopped), 2 bad
input (the message names what is wrong and how to fix it).
"""

from __future__ import annotations

import argparse
import importlib
import sys
from pathlib import Path

from quadguard.control import make_controller
from quadguard.simulate import enable_compilation_cache
from quadguard.study.options import add_controller_options, add_scenario_options
from quadguard.study.run import run_and_write

#: modules that register further subcommands
SUBCOMMAND_MODULES = (
    "quadguard.study.compare",
    "quadguard.scenario.file",
    "quadguard.study.sweep.runner",
    "quadguard.study.envelope",
)


def _cmd_run(args) -> int:
    from quadguard.scenario import load

    enable_compilation_cache()
    scenario = load(args.scenario, duration=args.duration, rate_hz=args.rate_hz)
    controller = make_controller(args.controller, args.variant, args.observer_bandwidth)
    _, summ = run_and_write(
        scenario,
        controller,
        Path(args.out),
        figures=not args.no_figures,
        animate=args.animate,
        html=args.html,
        plant=args.plant,
        aero=not args.no_aero,
    )
    return 0 if summ["status"] == "completed" else 1


def _cmd_animate(args) -> int:
    from quadguard.plots.animation import animate_run_dir

    out = animate_run_dir(args.run_dir, args.out, fps=args.fps, speed=args.speed)
    print(f"wrote {out}")
    return 0


class _Parser(argparse.ArgumentParser):
    """argparse with the project's one-line errors: a bad option, a missing argument or a
    bad choice prints ``PROG: error: MESSAGE`` and where to look, on one line, and exits
    with 2, without argparse's usage block (every subcommand's parser is of this class:
    ``add_subparsers`` makes them of its parser's)."""

    _commands = None  # the subcommands' action, where this parser has subcommands

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} ('{self.prog} --help' lists the options)\n")

    def add_subparsers(self, **kwargs):
        self._commands = super().add_subparsers(**kwargs)
        return self._commands

    def parse_args(self, args=None, namespace=None):
        # an unknown option is reported by the subcommand it was given to, which lists its options
        ns, extra = self.parse_known_args(args, namespace)
        if extra:
            chosen = self._commands and self._commands.choices.get(getattr(ns, self._commands.dest, None))
            (chosen or self).error(f"unrecognized arguments: {' '.join(extra)}")
        return ns


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="quadguard",
        description="Attacker-resilient constrained path following of a quadrotor (Jin & Hu).",
    )
    sub = parser.add_subparsers(dest="command", required=True)

    run = sub.add_parser("run", help="simulate one scenario with one controller")
    add_scenario_options(run)
    add_controller_options(run)
    run.add_argument(
        "--plant",
        choices=("quadguard", "rotorpy"),
        default="quadguard",
        help="the vehicle: quadguard's rigid body (default) or RotorPy's multirotor (needs quadguard[rotorpy] and a rate)",
    )
    run.add_argument("--no-aero", action="store_true", help="with --plant rotorpy: RotorPy's aerodynamics off")
    run.add_argument("--out", default="results/paper", help="output folder")
    run.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    run.add_argument("--animate", action="store_true", help="also write DIR/flight.mp4, the 3-D flight (bundled ffmpeg)")
    run.add_argument("--html", action="store_true", help="also write DIR/flight.html, an interactive view (needs quadguard[html])")
    run.set_defaults(func=_cmd_run)

    an = sub.add_parser("animate", help="write the MP4 of a run folder written by 'quadguard run'")
    an.add_argument("run_dir", help="a folder written by 'quadguard run --out DIR'")
    an.add_argument("--out", default=None, help="video file (.mp4 or .gif; default RUN_DIR/flight.mp4)")
    an.add_argument("--fps", type=int, default=15, help="frames per second (default 15)")
    an.add_argument("--speed", type=float, default=1.0, help="seconds of flight per second of video (default 1)")
    an.set_defaults(func=_cmd_animate)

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
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help (0), or a bad command line, already reported on one line (2)
        return exc.code if isinstance(exc.code, int) else 2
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
