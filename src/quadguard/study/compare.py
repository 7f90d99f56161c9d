"""The comparison study: several controllers on one scenario and one plant.

``quadguard compare [--scenario paper] [--controllers ...] [--out DIR]`` runs each
controller (default: the paper's M_1 ``composite_barrier``, its Fig. 4 baseline M_2
``potential_field`` and the CBF-QP safety filter M_3 ``cbf_qp``) on the same
scenario, writes each run's own folder (``summary.json``, ``trajectory.csv``, the
figures of ``quadguard run``), and then:

* ``comparison.json`` - per controller the summary keys of ``quadguard run``, plus
  the time spent violating each constraint (and any), the control effort integrals
  of ``|u|^2`` and ``|tau|^2``, the peak thrust and the path progress ``s(T)``, and,
  for a QP filter, how often its QP was infeasible;
* ``comparison.md`` - the same as a table;
* ``fig4_safety_comparison.png`` - the Fig. 4 analogue, ``d_a`` against ``Omega_a``
  for every controller (with several attackers one panel per attacker, ``d_a,i``
  against ``Omega_a,i``, and one of the nearest threat's margin);
* ``trajectory_overlay.png`` - the paths in 3D and top-down;
* ``margins_comparison.png`` - every constraint margin of every controller, each
  violation interval shaded and labelled with its depth and duration.

With several attackers the safety margin of the table and the matrix is the nearest
threat's, ``min_i (d_a,i - Omega_a,i)``; the table adds each attacker's least margin
and closest approach (the summary's ``attackers``).

A controller given as ``name:variant`` (``composite_barrier:printed``) selects a
variant. A run that ends early (M_1 printed) is kept up to its end and compared
as such; the command exits 1 when any run ended early, as ``quadguard run`` does.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from quadguard.errors import QuadguardError
from quadguard.plots.compare import COMPARISON_FIGURES, write_comparison_figures
from quadguard.simulate import MARGIN_NAMES, SimulationResult

#: the controllers ``quadguard compare`` runs by default (M_1, M_2, M_3)
DEFAULT_CONTROLLERS: tuple[str, ...] = ("composite_barrier", "potential_field", "cbf_qp")




@dataclasses.dataclass(frozen=True)
class ControllerSpec:
    """One entry of ``--controllers``: a controller name and its variant.

    Attributes:
        name: a key of :data:`quadguard.control.CONTROLLERS`.
        variant: ``default`` or (composite barrier) ``printed``.
    """

    name: str
    variant: str = "default"

    @property
    def label(self) -> str:
        """``name`` for the default variant, else ``name:variant``."""
        return self.name if self.variant == "default" else f"{self.name}:{self.variant}"

    @property
    def folder(self) -> str:
        """The run folder's name (``name`` or ``name-variant``)."""
        return self.name if self.variant == "default" else f"{self.name}-{self.variant}"


def parse_controllers(items: Sequence[str]) -> list[ControllerSpec]:
    """``["composite_barrier:printed", "cbf_qp"]`` (commas also separate) -> specs.

    Raises:
        QuadguardError: an unknown controller or variant, or a controller named twice.
    """
    from quadguard.control import CONTROLLERS, variants_of

    specs: list[ControllerSpec] = []
    for item in items:
        for text in (part.strip() for part in item.split(",")):
            if not text:
                continue
            name, _, variant = text.partition(":")
            variant = variant or "default"
            if name not in CONTROLLERS:
                raise QuadguardError(
                    f"unknown controller '{name}' in --controllers; choose from: {', '.join(CONTROLLERS)} "
                    "(a variant as name:variant, e.g. composite_barrier:printed)"
                )
            allowed = variants_of(name)
            if variant not in allowed:
                raise QuadguardError(
                    f"unknown variant '{variant}' of controller '{name}'; choose one of: {', '.join(allowed)}"
                )
            spec = ControllerSpec(name, variant)
            if spec in specs:
                raise QuadguardError(f"controller '{spec.label}' is listed twice in --controllers")
            specs.append(spec)
    if not specs:
        raise QuadguardError("--controllers lists no controller; e.g. --controllers composite_barrier cbf_qp")
    return specs


# --- metrics --------------------------------------------------------------------------


def _intervals_of(t: np.ndarray, flag: np.ndarray) -> list[dict[str, float]]:
    """Intervals of saved samples where ``flag`` holds (duration as in
    :func:`quadguard.metrics.violation_intervals`)."""
    from quadguard.metrics import violation_intervals

    return [
        {k: iv[k] for k in ("t_start", "t_end", "duration_s")}
        for iv in violation_intervals(t, np.where(flag, -1.0, 1.0))
    ]


def comparison_entry(result: SimulationResult) -> dict[str, Any]:
    """One controller's row of ``comparison.json``.

    The summary of ``quadguard run`` (:func:`quadguard.metrics.summary`) plus:

    * ``time_in_violation_s``: per constraint, the summed duration of its violation
      intervals; ``any`` is that of the union (any margin negative);
    * ``deepest_violation``: per constraint, the most negative margin (``None`` if
      never violated);
    * ``effort_u`` (N^2 s) and ``effort_tau`` (N^2 m^2 s): integrals of ``|u|^2`` and
      ``|tau|^2`` (:func:`quadguard.metrics.control_effort`);
    * ``peak_thrust`` (N) and ``path_progress`` (``s(T)``) - already in the summary;
    * ``qp``: for a QP safety filter (signals ``ctrl_qp_*``), the saved samples and
      time at which its QP was infeasible or its CBF row active.
    """
    from quadguard import metrics

    out = metrics.summary(result)
    out.update(metrics.control_effort(result))
    t, S = result.t, result.signals
    ivs = out["violation_intervals"]
    out["time_in_violation_s"] = {k: float(sum(iv["duration_s"] for iv in ivs[k])) for k in MARGIN_NAMES}
    worst = np.min(np.stack([S[f"margin_{k}"] for k in MARGIN_NAMES]), axis=0)
    out["time_in_violation_s"]["any"] = float(
        sum(iv["duration_s"] for iv in metrics.violation_intervals(t, worst))
    )
    out["deepest_violation"] = {k: (min(iv["depth"] for iv in ivs[k]) if ivs[k] else None) for k in MARGIN_NAMES}
    out["num_violation_intervals"] = {k: len(ivs[k]) for k in MARGIN_NAMES}
    if "ctrl_qp_infeasible" in S:
        infeasible = S["ctrl_qp_infeasible"] > 0.5
        active = S["ctrl_qp_active"] > 0.5
        dt = float(np.median(np.diff(t))) if t.size > 1 else 0.0
        out["qp"] = {
            "samples": int(t.size),
            "infeasible_samples": int(infeasible.sum()),
            "infeasible_time_s": float(infeasible.sum() * dt),
            "infeasible_intervals": _intervals_of(t, infeasible),
            "cbf_active_samples": int(active.sum()),
            "cbf_active_time_s": float(active.sum() * dt),
            "bounds_active_samples": int((S["ctrl_qp_bounds_active"] > 0.5).sum()),
            "max_cbf_residual": float(np.max(S["ctrl_cbf_residual"])),
            "fallback": "infeasible QP: the thrust box point minimising a^T u (closest to the CBF inequality)",
        }
    return out


# --- running ----------------------------------------------------------------------------


def run_one(scenario, spec: ControllerSpec, out_dir: Path, *, figures: bool = True) -> tuple[SimulationResult, dict]:
    """Simulate one controller and write its run folder (as ``quadguard run`` does,
    with the comparison keys added to its ``summary.json``)."""
    from quadguard import io
    from quadguard.control import make_controller
    from quadguard.simulate import simulate

    controller = make_controller(spec.name, spec.variant)
    result = simulate(scenario, controller)
    entry = comparison_entry(result)
    entry["label"] = spec.label
    out_dir.mkdir(parents=True, exist_ok=True)
    io.write_trajectory_csv(out_dir / "trajectory.csv", result)
    if figures:
        from quadguard.plots import figures as plots

        entry["figures"] = [p.name for p in plots.plot_run(result, out_dir)]
    io.write_json(out_dir / "summary.json", entry)
    return result, entry


def run_comparison(
    scenario,
    specs: Sequence[ControllerSpec],
    out: Path,
    *,
    figures: bool = True,
    run_figures: bool | None = None,
    progress=None,
) -> tuple[dict[str, SimulationResult], dict[str, Any]]:
    """Run every controller on ``scenario`` and write the comparison into ``out``.

    Args:
        scenario: the scenario (the same plant, attacker and initial state for all).
        specs: the controllers, in table order.
        out: output folder; each run gets ``out/<name>`` (``out/<name>-<variant>``).
        figures: also write the comparison figures.
        run_figures: also write each run's own figures (default: ``figures``).
        progress: optional callable taking a one-line message.

    Returns:
        ``(results, comparison)``: label -> result, and the ``comparison.json`` dict.
    """
    from quadguard import io
    from quadguard.scenario.spec import check_feasible

    check_feasible(scenario)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    results: dict[str, SimulationResult] = {}
    entries: dict[str, dict] = {}
    for spec in specs:
        if progress is not None:
            progress(f"running {spec.label} on '{scenario.name}' ({scenario.duration:g} s)")
        result, entry = run_one(
            scenario, spec, out / spec.folder, figures=figures if run_figures is None else run_figures
        )
        results[spec.label] = result
        entries[spec.label] = entry
        if progress is not None:
            progress(f"  {spec.label}: {result.message} (integration {result.wall_time_s:.1f} s)")
    comparison = {
        "scenario": scenario.name,
        "requested_duration_s": float(scenario.duration),
        "controllers": [spec.label for spec in specs],
        "run_folders": {spec.label: spec.folder for spec in specs},
        "results": entries,
    }
    if figures:
        comparison["figures"] = [p.name for p in write_comparison_figures(results, out)]
    io.write_json(out / "comparison.json", comparison)
    io.atomic_write_text(out / "comparison.md", comparison_markdown(comparison))
    return results, comparison


# --- the table ------------------------------------------------------------------------


def _fmt(x: Any, digits: int = 4) -> str:
    if x is None:
        return "-"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, int):
        return str(x)
    if isinstance(x, float):
        if not math.isfinite(x):
            return "-"
        if x != 0 and (abs(x) >= 1e5 or abs(x) < 1e-3):
            return f"{x:.3e}"
        return f"{x:.{digits}g}"
    return str(x)


def _md_escape(text: str) -> str:
    """A table cell: a literal ``|`` (as in ``|u|^2``) must not end the cell."""
    return text.replace("|", "\\|")


def _violation_cell(entry: dict, name: str) -> str:
    ivs = entry["violation_intervals"][name]
    if not ivs:
        return "none"
    total = sum(iv["duration_s"] for iv in ivs)
    depth = min(iv["depth"] for iv in ivs)
    n = len(ivs)
    return f"{total:.2f} s in {n} interval{'s' if n > 1 else ''}, deepest {depth:.3g} m"


def _attacker_rows(n: int) -> list[tuple[str, Any]]:
    """Rows of each of ``n`` attackers: its least margin and its closest approach."""

    def get(i: int, key: str):
        def cell(e):
            attackers = e.get("attackers") or []
            if i >= len(attackers):
                return None
            a = attackers[i]
            return a[key] if key != "closest" else f"{_fmt(a['min_d_a'])} at {_fmt(a['t_min_d_a'])}"

        return cell

    rows: list[tuple[str, Any]] = []
    for i in range(n):
        k = i + 1
        rows.append((f"attacker {k}: min d_a,{k} - Omega_a,{k} (m)", get(i, "min_safety_margin")))
        rows.append((f"attacker {k}: closest approach d_a,{k} (m) at t (s)", get(i, "closest")))
    return rows


def comparison_markdown(comparison: Mapping[str, Any]) -> str:
    """``comparison.md``: one column per controller, one row per metric, then each
    violation interval with its depth and duration."""
    labels = comparison["controllers"]
    E = comparison["results"]
    n = max(len(E[lab].get("attackers") or ()) for lab in labels) if labels else 0
    several = n > 1
    rows: list[tuple[str, Any]] = [
        ("status", lambda e: e["status"]),
        ("simulated time (s)", lambda e: e["duration_s"]),
        ("min safety margin, nearest threat min_i d_a,i - Omega_a,i (m)" if several
         else "min safety margin d_a - Omega_a (m)", lambda e: e["min_safety_margin"]),
        ("closest approach, nearest threat min_i d_a,i (m) at t (s)" if several
         else "closest approach d_a (m) at t (s)", lambda e: f"{_fmt(e['min_d_a'])} at {_fmt(e['t_min_d_a'])}"),
        *(_attacker_rows(n) if several else []),
        ("safety violated (d_a <= Omega_a)", lambda e: _violation_cell(e, "safety")),
        ("min upper margin Omega_H - d_e (m)", lambda e: e["min_upper_margin"]),
        ("upper bound violated (d_e >= Omega_H)", lambda e: _violation_cell(e, "upper")),
        ("min lower margin d_e - eps (m)", lambda e: e["min_lower_margin"]),
        ("lower bound violated (d_e <= eps)", lambda e: _violation_cell(e, "lower")),
        ("Omega_H <= 2 eps (bound degenerate)", lambda e: _violation_cell(e, "bound")),
        ("time in violation, any constraint (s)", lambda e: e["time_in_violation_s"]["any"]),
        ("final tracking error d_e (m)", lambda e: e["final_tracking_error"]),
        ("path progress s(T)", lambda e: e["path_progress"]),
        ("peak thrust F (N)", lambda e: e["peak_thrust"]),
        ("min u_3 (N)", lambda e: e.get("min_u3")),
        ("peak torque max|tau_i| (N m)", lambda e: e["peak_torque"]),
        ("effort int |u|^2 dt (N^2 s)", lambda e: e["effort_u"]),
        ("effort int |tau|^2 dt (N^2 m^2 s)", lambda e: e["effort_tau"]),
        ("max attitude error, 2nd half (rad)", lambda e: e["max_attitude_error_last_half"]),
        (
            "QP infeasible (saved samples, s)",
            lambda e: f"{e['qp']['infeasible_samples']} samples, {e['qp']['infeasible_time_s']:.2f} s"
            if "qp" in e
            else "n/a",
        ),
        ("CBF row active (s)", lambda e: e["qp"]["cbf_active_time_s"] if "qp" in e else "n/a"),
        ("solver steps", lambda e: e["solver"]["num_steps"]),
        ("integration wall time (s)", lambda e: e["wall_time_s"]),
    ]
    lines = [
        f"# Comparison on scenario `{comparison['scenario']}` "
        f"({_fmt(comparison['requested_duration_s'])} s requested)",
        "",
        "| metric | " + " | ".join(f"`{lab}`" for lab in labels) + " |",
        "|---|" + "---|" * len(labels),
    ]
    for title, get in rows:
        cells = [_md_escape(_fmt(get(E[lab]))) for lab in labels]
        lines.append(f"| {_md_escape(title)} | " + " | ".join(cells) + " |")
    lines += ["", "## Constraint-violation intervals", ""]
    any_iv = False
    for lab in labels:
        for name in MARGIN_NAMES:
            for iv in E[lab]["violation_intervals"][name]:
                if not any_iv:
                    lines += [
                        "| controller | constraint | from (s) | to (s) | duration (s) | depth (m) |",
                        "|---|---|---|---|---|---|",
                    ]
                    any_iv = True
                lines.append(
                    f"| `{lab}` | {name} | {iv['t_start']:.2f} | {iv['t_end']:.2f} | "
                    f"{iv['duration_s']:.2f} | {iv['depth']:.4g} |"
                )
    if not any_iv:
        lines.append("No constraint was violated by any controller.")
    ended = [lab for lab in labels if E[lab]["status"] != "completed"]
    if ended:
        lines += ["", "Runs that ended early (their metrics cover the time up to the end):", ""]
        lines += [f"- `{lab}`: {E[lab]['message']}" for lab in ended]
    lines += [
        "",
        "Margins are positive inside the admissible set; a violation interval spans the saved "
        "samples (every 0.01 s) with a negative margin, its depth is the most negative margin. "
        "`Omega_H <= 2 eps` is the performance bound itself becoming degenerate (it shrinks as "
        "the attacker closes in).",
        "",
    ]
    return "\n".join(lines)


# --- figures --------------------------------------------------------------------------


# --- command line ----------------------------------------------------------------------


# --- several scenarios: the matrix ------------------------------------------------------

#: the columns of a matrix cell (keys of a comparison entry)
MATRIX_KEYS: tuple[str, ...] = (
    "status",
    "duration_s",
    "min_safety_margin",
    "min_upper_margin",
    "min_lower_margin",
    "peak_thrust",
    "peak_thrust_delivered",
)


def expand_scenarios(items: Sequence[str]) -> list[str]:
    """Scenario arguments: built-in names, ``.toml`` files, or folders of ``.toml`` files
    (sorted), in the order given.

    Raises:
        QuadguardError: a folder without scenario files.
    """
    out: list[str] = []
    for item in items:
        path = Path(item)
        if path.is_dir():
            files = sorted(path.glob("*.toml"))
            if not files:
                raise QuadguardError(f"folder '{item}' holds no scenario file (*.toml); give files or a built-in name")
            out.extend(str(f) for f in files)
        else:
            out.append(item)
    return out


def matrix_cell(entry: Mapping[str, Any], hover_thrust: float, F_max: float) -> dict[str, Any]:
    """One controller on one scenario: completion, the three margins (the safety margin
    the nearest threat's, with several attackers), peak thrust."""
    cell = {k: entry.get(k) for k in MATRIX_KEYS}
    cell["completed"] = entry["status"] == "completed"
    cell["hover_thrust"] = hover_thrust
    cell["F_max"] = F_max if math.isfinite(F_max) else None
    cell["kept_every_constraint"] = cell["completed"] and all(
        entry[k] is not None and entry[k] > 0 for k in ("min_safety_margin", "min_upper_margin", "min_lower_margin")
    )
    cell["message"] = entry["message"]
    return cell


def matrix_markdown(matrix: Mapping[str, Any]) -> str:
    """The controller-by-scenario matrix as a Markdown table, one row per scenario and
    controller: completion, the margins (negative: violated) and peak thrust / m g."""
    lines = [
        "| scenario | controller | outcome | min d_a - Omega_a (m) | min Omega_H - d_e (m) | min d_e - eps (m) "
        "| peak F / m g (demanded, delivered) |",
        "|---|---|---|---|---|---|---|",
    ]
    for name in matrix["scenarios"]:
        for label in matrix["controllers"]:
            c = matrix["cells"][name][label]
            if c["kept_every_constraint"]:
                outcome = "completes, every constraint kept"
            elif c["completed"]:
                outcome = "completes, a constraint broken"
            else:
                outcome = f"stops at {c['duration_s']:.2f} s ({c['status']})"
            mg = c["hover_thrust"]
            pk = c["peak_thrust"]
            pkd = c["peak_thrust_delivered"]
            thrust = "-" if pk is None else f"{pk / mg:.3g}, {pkd / mg:.3g}"
            lines.append(
                f"| {_md_escape(name)} | {_md_escape(label)} | {outcome} | {_fmt(c['min_safety_margin'], 3)} "
                f"| {_fmt(c['min_upper_margin'], 3)} | {_fmt(c['min_lower_margin'], 3)} | {thrust} |"
            )
    return "\n".join(lines) + "\n"


def run_matrix(
    scenario_names: Sequence[str],
    specs: Sequence[ControllerSpec],
    out: Path,
    *,
    duration: float | None = None,
    rate_hz: float | None = None,
    figures: bool = True,
    progress=None,
) -> dict[str, Any]:
    """:func:`run_comparison` on every scenario, each into ``out/<scenario>``, and the
    matrix ``out/matrix.json`` / ``out/matrix.md`` over all of them."""
    from quadguard import io
    from quadguard import scenario as scenarios

    out = Path(out)
    loaded = [scenarios.load(name, duration=duration, rate_hz=rate_hz) for name in scenario_names]  # bad input fails first
    seen: set[str] = set()
    for sc in loaded:
        if sc.name in seen:
            raise QuadguardError(f"scenario name '{sc.name}' appears twice; the matrix needs distinct names")
        seen.add(sc.name)
    cells: dict[str, dict[str, Any]] = {}
    for sc in loaded:
        _, comparison = run_comparison(sc, specs, out / sc.name, figures=figures, progress=progress)
        mg = float(sc.plant.m * sc.plant.g)
        cells[sc.name] = {
            label: matrix_cell(comparison["results"][label], mg, float(sc.plant.F_max))
            for label in comparison["controllers"]
        }
    matrix = {
        "scenarios": [sc.name for sc in loaded],
        "controllers": [spec.label for spec in specs],
        "cells": cells,
    }
    io.write_json(out / "matrix.json", matrix)
    io.atomic_write_text(out / "matrix.md", matrix_markdown(matrix))
    return matrix


def _cmd_compare(args) -> int:
    from rich.console import Console

    from quadguard import scenario as scenarios
    from quadguard.simulate import enable_compilation_cache

    console = Console(stderr=True)
    specs = parse_controllers(args.controllers)
    names = expand_scenarios(args.scenario)
    enable_compilation_cache()
    out = Path(args.out)
    if len(names) > 1:
        matrix = run_matrix(
            names, specs, out, duration=args.duration, rate_hz=args.rate_hz, figures=not args.no_figures,
            progress=lambda msg: console.print(msg),
        )
        print((out / "matrix.md").read_text())
        print(f"wrote {out}/matrix.json, matrix.md and one comparison folder per scenario")
        ended = [
            (n, lab) for n in matrix["scenarios"] for lab in matrix["controllers"] if not matrix["cells"][n][lab]["completed"]
        ]
        return 1 if ended else 0
    scenario = scenarios.load(names[0], duration=args.duration, rate_hz=args.rate_hz)
    _, comparison = run_comparison(
        scenario, specs, out, figures=not args.no_figures, progress=lambda msg: console.print(msg)
    )
    print((out / "comparison.md").read_text())
    print(f"wrote {out}/comparison.json, comparison.md" + (", figures" if not args.no_figures else "")
          + " and one folder per controller")
    ended = [lab for lab in comparison["controllers"] if comparison["results"][lab]["status"] != "completed"]
    return 1 if ended else 0


def add_parser(subparsers) -> None:
    """Register ``quadguard compare``."""
    from quadguard.study.options import add_rate_option

    p = subparsers.add_parser(
        "compare",
        help="run several controllers on one scenario and compare them",
        description=(
            "Run each controller on the same scenario and plant; write comparison.json, "
            "comparison.md, the Fig. 4 analogue, trajectory overlays and one run folder per controller. "
            "Given several scenarios (or a folder, e.g. examples/zoo), do that for each and write the "
            "controller-by-scenario matrix. Exit code 1 when a run ended early."
        ),
    )
    p.add_argument(
        "--scenario",
        nargs="+",
        default=["paper"],
        metavar="SCENARIO",
        help="built-in names, scenario files (.toml) or folders of them; more than one writes the "
        "controller-by-scenario matrix (matrix.md, matrix.json)",
    )
    p.add_argument("--duration", type=float, default=None, help="horizon in s (default: each scenario's)")
    add_rate_option(p)
    p.add_argument(
        "--controllers",
        nargs="+",
        default=list(DEFAULT_CONTROLLERS),
        metavar="NAME[:VARIANT]",
        help="controllers to compare (default: %(default)s); e.g. composite_barrier:printed",
    )
    p.add_argument("--out", default="results/compare", help="output folder")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.set_defaults(func=_cmd_compare)


__all__ = [
    "COMPARISON_FIGURES",
    "DEFAULT_CONTROLLERS",
    "ControllerSpec",
    "add_parser",
    "comparison_entry",
    "comparison_markdown",
    "expand_scenarios",
    "matrix_markdown",
    "run_matrix",
    "parse_controllers",
    "run_comparison",
    "run_one",
]
