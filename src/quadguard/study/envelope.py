"""``quadguard envelope``: where the guarantees stop holding, as measured violation rates.

An envelope is a grid of one or two axes, each a scenario parameter (any ``--vary``
path, e.g. ``sensing.sigma_p_a`` or ``plant.rotors.time_constant``) or the controller
rate ``rate_hz``, set to a list of values. Every cell is one Monte Carlo sweep
(:func:`quadguard.study.sweep.runner.run_sweep`, durable and resumable, in
``DIR/cells/``): N runs with the cell's values fixed and the command's ``--vary`` draws,
each with its own sensor noise and turbulence seed. The envelope writes, per outcome
(safety violation, performance violation, not completed), the rate in every cell with
its 95 % Wilson interval (``envelope.json``, ``envelope.md``) and a heat map
(``envelope_<outcome>.png``), and names, along the first axis, the first value at which
each outcome was observed.
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from quadguard.errors import QuadguardError

OUTCOMES = ("safety", "performance", "not_completed")
RATE = "rate_hz"
MAX_CELLS = 64


class EnvelopeError(QuadguardError, ValueError):
    """An envelope axis is malformed."""


def parse_axis(text: str) -> tuple[str, list[float]]:
    """``PATH=v1,v2,...`` -> ``(PATH, [v1, v2, ...])``."""
    if "=" not in text:
        raise EnvelopeError(f"axis '{text}' has no '='; write PATH=v1,v2,... e.g. sensing.sigma_p_a=0,0.01,0.05")
    path, _, rest = text.partition("=")
    path = path.strip()
    try:
        values = [float(v) for v in rest.split(",") if v.strip()]
    except ValueError:
        raise EnvelopeError(f"axis '{text}': the values must be numbers separated by commas") from None
    if not path or not values:
        raise EnvelopeError(f"axis '{text}' names no path or no values; write PATH=v1,v2,...")
    if not all(math.isfinite(v) for v in values) or len(set(values)) != len(values):
        raise EnvelopeError(f"axis '{text}': the values must be finite and distinct")
    return path, values


def _cell_config(base: dict[str, Any], axes: list[tuple[str, list[float]]], index: tuple[int, ...]):
    from quadguard.study.sweep.runner import SweepConfig

    vary = list(base["vary"])
    rate = base["rate_hz"]
    for (path, values), i in zip(axes, index):
        if path == RATE:
            rate = values[i]
        else:
            vary.append(f"{path}=choice({values[i]!r})")
    return SweepConfig(
        scenario_ref=base["scenario_ref"],
        controller=base["controller"],
        variant=base["variant"],
        n=base["n"],
        seed=base["seed"],
        vary=tuple(vary),
        duration=base["duration"],
        rate_hz=rate,
        observer_bandwidth=base["observer_bandwidth"],
    )


def run_envelope(
    scenario_ref: str,
    axes: list[tuple[str, list[float]]],
    out: Path,
    *,
    n: int = 256,
    seed: int = 0,
    vary: tuple[str, ...] = (),
    controller: str = "composite_barrier",
    variant: str = "default",
    duration: float | None = None,
    rate_hz: float | None = None,
    observer_bandwidth: float | None = None,
    memory: str = "2GB",
    figures: bool = True,
    progress=None,
) -> dict[str, Any]:
    """Run (or resume) every cell and write the envelope; returns envelope.json's content."""
    from quadguard import io
    from quadguard.study.sweep.runner import prepare, run_sweep

    if not 1 <= len(axes) <= 2:
        raise EnvelopeError(f"an envelope has one or two axes; got {len(axes)}")
    if len({p for p, _ in axes}) != len(axes):
        raise EnvelopeError("the two axes name the same parameter")
    shape = tuple(len(v) for _, v in axes)
    if int(np.prod(shape)) > MAX_CELLS:
        raise EnvelopeError(f"{int(np.prod(shape))} cells; at most {MAX_CELLS} (fewer values per axis)")
    base = dict(scenario_ref=scenario_ref, controller=controller, variant=variant, n=n, seed=seed,
                vary=tuple(vary), duration=duration, rate_hz=rate_hz, observer_bandwidth=observer_bandwidth)
    out = Path(out)
    cells = list(np.ndindex(*shape))
    configs = {idx: _cell_config(base, axes, idx) for idx in cells}
    for cfg in configs.values():  # every cell's input is checked before anything runs
        prepare(cfg)
    t0 = time.perf_counter()
    rates: dict[tuple[int, ...], dict] = {}
    compilations = 0  # cells along drawn parameters share one program (Prepared.program_key)
    for k, idx in enumerate(cells):
        label = ", ".join(f"{p} = {v[i]:g}" for (p, v), i in zip(axes, idx))
        if progress:
            progress(f"cell {k + 1}/{len(cells)}: {label}")
        folder = out / "cells" / "_".join(str(i) for i in idx)
        outcome = run_sweep(configs[idx], folder, memory=memory, figures=False, quiet=True)
        rates[idx] = {o: outcome.report["rates"][o] for o in OUTCOMES}
        compilations += len(outcome.compile_events)
    env = {
        "scenario": scenario_ref,
        "controller": controller,
        "variant": variant,
        "observer_bandwidth": observer_bandwidth,
        "n_per_cell": n,
        "seed": seed,
        "vary": list(vary),
        "axes": [{"path": p, "values": v} for p, v in axes],
        "cells": [{"index": list(idx), "values": [axes[a][1][i] for a, i in enumerate(idx)], **rates[idx]} for idx in cells],
        "first_observed": first_observed(axes, rates),
        "wall_s": time.perf_counter() - t0,
        "compilations": compilations,
    }
    io.write_json(out / "envelope.json", env)
    io.atomic_write_text(out / "envelope.md", markdown(env))
    if figures:
        from quadguard.plots.envelope import plot_envelope

        env["figures"] = [str(plot_envelope(env, o, out / f"envelope_{o}.png").name) for o in OUTCOMES]
        io.write_json(out / "envelope.json", env)
    return env


def first_observed(axes, rates) -> dict[str, Any]:
    """Per outcome, and per value of the second axis: the first value of the first axis
    whose cell saw the outcome at least once (``None``: never, in N runs)."""
    path, xs = axes[0]
    rows = axes[1][1] if len(axes) == 2 else [None]
    out: dict[str, Any] = {}
    for o in OUTCOMES:
        per_row = []
        for j, yv in enumerate(rows):
            hit = None
            for i, xv in enumerate(xs):
                idx = (i,) if len(axes) == 1 else (i, j)
                if rates[idx][o]["count"] > 0:
                    hit = xv
                    break
            per_row.append({"at": yv, path: hit})
        out[o] = per_row
    return out


def _cell_text(r: dict) -> str:
    lo, hi = r["wilson95"]
    return f"{r['count']}/{r['n']} ({r['rate']:.0%}; {lo:.0%}-{hi:.0%})"


def markdown(env: dict[str, Any]) -> str:
    axes = env["axes"]
    x = axes[0]
    lines = [
        f"# Envelope: {env['scenario']}, {env['controller']} ({env['variant']})",
        "",
        f"{env['n_per_cell']} runs per cell, seed {env['seed']}"
        + (", draws: " + ", ".join(f"`{v}`" for v in env["vary"]) if env["vary"] else "")
        + f"; {env['wall_s']:.0f} s of wall time. Each cell: violations / runs (rate; 95% Wilson interval).",
    ]
    by_index = {tuple(c["index"]): c for c in env["cells"]}
    rows = axes[1]["values"] if len(axes) == 2 else [None]
    for o in OUTCOMES:
        lines += ["", f"## {o.replace('_', ' ')}", ""]
        head = f"| {axes[1]['path']} \\ {x['path']} |" if len(axes) == 2 else f"| {x['path']} |"
        lines.append(head + "".join(f" {v:g} |" for v in x["values"]))
        lines.append("|---|" + "---|" * len(x["values"]))
        for j, yv in enumerate(rows):
            label = f"{yv:g}" if yv is not None else "rate"
            cells = [by_index[(i,) if yv is None else (i, j)][o] for i in range(len(x["values"]))]
            lines.append(f"| {label} |" + "".join(f" {_cell_text(r)} |" for r in cells))
        first = env["first_observed"][o]
        said = ", ".join(
            (f"at {axes[1]['path']} = {f['at']:g}: " if f["at"] is not None else "")
            + (f"first at {x['path']} = {f[x['path']]:g}" if f[x["path"]] is not None else "never observed")
            for f in first
        )
        lines += ["", f"First observed along {x['path']}: {said}."]
    return "\n".join(lines) + "\n"


def _cmd_envelope(args) -> int:
    from rich.console import Console

    from quadguard.simulate import enable_compilation_cache

    enable_compilation_cache()
    console = Console(stderr=True)
    axes = [parse_axis(args.x)] + ([parse_axis(args.y)] if args.y else [])
    run_envelope(
        args.scenario, axes, Path(args.out), n=args.n, seed=args.seed, vary=tuple(args.vary or ()),
        controller=args.controller, variant=args.variant, duration=args.duration, rate_hz=args.rate_hz,
        observer_bandwidth=args.observer_bandwidth,
        memory=args.memory, figures=not args.no_figures,
        progress=None if args.quiet else (lambda m: console.print(m)),
    )
    print((Path(args.out) / "envelope.md").read_text())
    print(f"wrote {args.out}/envelope.json, envelope.md" + ("" if args.no_figures else ", envelope_*.png") + " and cells/")
    return 0


def add_parser(subparsers) -> None:
    """Register ``quadguard envelope``."""
    from quadguard.study.options import add_controller_options, add_scenario_options

    p = subparsers.add_parser(
        "envelope",
        help="violation rates over a grid of rate, noise, lag or wind: where the guarantees stop holding",
        description=(
            "Each cell of a one- or two-axis grid is a Monte Carlo sweep of N runs (resumable, in DIR/cells). "
            "An axis is PATH=v1,v2,... with PATH a scenario parameter (as in quadguard sweep --vary) or rate_hz, "
            "e.g. --x 'sensing.sigma_p_a=0,0.01,0.05' --y 'rate_hz=100,200,400'. Writes the rates with 95% "
            "Wilson intervals (envelope.json, envelope.md) and heat maps (envelope_<outcome>.png)."
        ),
    )
    add_scenario_options(p)
    add_controller_options(p)
    p.add_argument("--x", required=True, metavar="PATH=V,...", help="the first axis")
    p.add_argument("--y", default=None, metavar="PATH=V,...", help="the second axis (optional)")
    p.add_argument("--n", type=int, default=256, help="runs per cell (default 256)")
    p.add_argument("--seed", type=int, default=0, help="PRNG seed of the draws (default 0)")
    p.add_argument("--vary", action="append", metavar="PATH=DIST", help="a drawn parameter, as in quadguard sweep (repeatable)")
    p.add_argument("--memory", default="2GB", help="memory budget of one chunk (default 2GB)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--no-figures", action="store_true", help="skip the heat maps")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.set_defaults(func=_cmd_envelope)


__all__ = ["EnvelopeError", "OUTCOMES", "add_parser", "first_observed", "markdown", "parse_axis", "run_envelope"]
