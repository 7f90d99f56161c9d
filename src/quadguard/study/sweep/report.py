"""The aggregate of a sweep: rates with Wilson intervals, distributions, figures.

Classification of a run (one row of ``runs.parquet``):

* **infeasible start** - the drawn parameters violate a constraint at t = 0
  (``status == "infeasible_start"``). The controller never had a chance; these runs
  are counted and listed but left out of every rate's denominator.
* **safety violation** - the run ended on the safety constraint (eq 8); or the
  solver stopped it early (step-size collapse, non-finite state, step budget) with
  the safety margin the smallest at the stop (``stop_constraint``: the barrier
  controller typically stiffens until the step size collapses as a barrier blows
  up); or its minimum safety margin ``d_a - Omega_a`` is negative (possible for a
  controller that does not stop at violations).
* **performance violation** - the same for the performance constraints (eqs 10-11)
  and the barrier domain ``Omega_H > 2 eps``.
* **not completed** - any ending other than ``completed`` (a violation,
  ``step_size_collapsed``, ``thrust_reversed``, ``non_finite``, ``max_steps_reached``, ``solver_failed``).

Rates come with 95% Wilson score intervals (:func:`wilson_interval`), which stay
inside [0, 1] and behave at 0 and n successes, unlike the normal approximation.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from quadguard.simulate import MARGIN_NAMES

Z95 = 1.959963984540054

#: columns summarised over every feasible run (meaningful up to where a run stopped)
MARGIN_COLUMNS = ("min_safety_margin", "min_upper_margin", "min_lower_margin", "min_d_a", "num_steps")
#: columns summarised over completed runs only (a run that stopped early ends in a
#: blown-up or truncated state, so its final errors and effort say nothing)
COMPLETED_COLUMNS = ("final_tracking_error", "final_speed_error", "effort_u", "effort_tau", "peak_thrust")
QUANTILES = (0.0, 0.05, 0.25, 0.5, 0.75, 0.95, 1.0)


def wilson_interval(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion ``k / n`` (``(nan, nan)`` if n = 0)."""
    if n == 0:
        return (math.nan, math.nan)
    p = k / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z / denom * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return (max(0.0, centre - half), min(1.0, centre + half))


def classify_rows(rows: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Boolean masks ``feasible``, ``safety``, ``performance``, ``not_completed``."""
    status = np.asarray(rows["status"], dtype=object)
    constraint = np.asarray(rows["stop_constraint"], dtype=object)
    feasible = status != "infeasible_start"

    def neg(col):
        x = np.asarray(rows[col], dtype=float)
        return np.isfinite(x) & (x < 0)

    safety = feasible & ((constraint == "safety") | neg("min_safety_margin"))
    perf = feasible & (
        np.isin(constraint, ["upper", "lower", "bound"])
        | neg("min_upper_margin")
        | neg("min_lower_margin")
        | neg("min_bound_margin")
    )
    return {
        "feasible": feasible,
        "safety": safety,
        "performance": perf,
        "not_completed": feasible & (status != "completed"),
    }


def spearman(x: np.ndarray, y: np.ndarray) -> float:
    """Spearman rank correlation (average ranks for ties); nan when undefined."""
    ok = np.isfinite(x) & np.isfinite(y)
    x, y = x[ok], y[ok]
    if x.size < 3 or np.ptp(x) == 0 or np.ptp(y) == 0:
        return math.nan

    def rank(a):
        order = np.argsort(a, kind="stable")
        r = np.empty(a.size)
        r[order] = np.arange(a.size)
        # average ranks over ties
        _, inv, counts = np.unique(a, return_inverse=True, return_counts=True)
        sums = np.bincount(inv, weights=r)
        return (sums / counts)[inv]

    return float(np.corrcoef(rank(x), rank(y))[0, 1])


def _stats(x: np.ndarray) -> dict[str, Any]:
    x = np.asarray(x, dtype=float)
    fin = x[np.isfinite(x)]
    if not fin.size:
        return {"count": 0}
    return {
        "count": int(fin.size),
        "mean": float(fin.mean()),
        "std": float(fin.std()),
        "quantiles": {f"{q:g}": float(np.quantile(fin, q)) for q in QUANTILES},
    }


def aggregate(rows: dict[str, np.ndarray], parameter_columns: list[str], config: dict) -> dict[str, Any]:
    """``report.json``'s content from the columns of ``runs.parquet``."""
    masks = classify_rows(rows)
    n_feasible = int(masks["feasible"].sum())
    completed = np.asarray(rows["status"], dtype=object) == "completed"
    rates = {}
    for key in ("safety", "performance", "not_completed"):
        k = int(masks[key].sum())
        lo, hi = wilson_interval(k, n_feasible)
        rates[key] = {
            "count": k,
            "n": n_feasible,
            "rate": (k / n_feasible) if n_feasible else None,
            "wilson95": [lo, hi] if n_feasible else None,
        }
    status, counts = np.unique(np.asarray(rows["status"], dtype=object).astype(str), return_counts=True)
    constraint = np.asarray(rows["violated_constraint"], dtype=object)
    stop = np.asarray(rows["stop_constraint"], dtype=object)
    # stops that no constraint event ended (solver stops, and the thrust turning over),
    # attributed to the constraint whose margin was smallest there
    solver_stop = (
        (np.asarray(rows["status"], dtype=object) != "completed")
        & masks["feasible"]
        & ((constraint == None) | (constraint == "thrust_reversal"))  # noqa: E711
    )
    margin = np.asarray(rows["min_safety_margin"], dtype=float)
    influence = {}
    for col in parameter_columns:
        influence[col] = spearman(np.asarray(rows[col], dtype=float)[masks["feasible"]], margin[masks["feasible"]])
    ranked = [c for c in parameter_columns if math.isfinite(influence[c])]
    ranked.sort(key=lambda c: -abs(influence[c]))
    worst_order = np.argsort(np.where(np.isfinite(margin) & masks["feasible"], margin, np.inf), kind="stable")
    worst = [int(rows["run"][i]) for i in worst_order[: min(5, n_feasible)]]
    return {
        "config": config,
        "n_runs": int(len(rows["run"])),
        "n_feasible": n_feasible,
        "n_infeasible_start": int((~masks["feasible"]).sum()),
        "rates": rates,
        "status_counts": {str(s): int(c) for s, c in zip(status, counts)},
        "violated_constraint_counts": {
            k: int(np.sum(constraint == k))
            for k in list(MARGIN_NAMES) + ["thrust_reversal", "non_finite"]
            if np.any(constraint == k)
        },
        "solver_stop_closest_constraint_counts": {
            k: int(np.sum(solver_stop & (stop == k))) for k in MARGIN_NAMES if np.any(solver_stop & (stop == k))
        },
        "distributions": {
            **{c: _stats(np.asarray(rows[c])[masks["feasible"]]) for c in MARGIN_COLUMNS},
            **{c: _stats(np.asarray(rows[c])[completed]) for c in COMPLETED_COLUMNS},
        },
        "distributions_over": {
            **{c: "feasible runs" for c in MARGIN_COLUMNS},
            **{c: "completed runs" for c in COMPLETED_COLUMNS},
        },
        "influence_on_min_safety_margin": {c: influence[c] for c in parameter_columns},
        "most_influential_parameter": ranked[0] if ranked else None,
        "worst_runs": worst,
    }


def _pct(r: dict) -> str:
    if r["rate"] is None:
        return "- (no feasible runs)"
    lo, hi = r["wilson95"]
    return f"{100 * r['rate']:.2f}% ({r['count']}/{r['n']}; 95% Wilson [{100 * lo:.2f}%, {100 * hi:.2f}%])"


def markdown(report: dict[str, Any], figures: list[str]) -> str:
    """``report.md``."""
    cfg = report["config"]
    lines = [
        f"# Sweep: {cfg['scenario']} / {cfg['controller']} ({cfg['variant']})",
        "",
        f"{report['n_runs']} runs, seed {cfg['seed']}, horizon {cfg.get('duration_s')} s.",
        "",
        "Varied parameters:",
        "",
    ]
    lines += [f"- `{v}`" for v in cfg["vary"]] or ["- (none)"]
    lines += ["", "## Rates", ""]
    if report["n_infeasible_start"]:
        lines += [
            f"{report['n_infeasible_start']} draws violate a constraint at t = 0 (status `infeasible_start`); "
            "they are left out of the rates below.",
            "",
        ]
    lines += [
        "| outcome | rate |",
        "|---|---|",
        f"| safety violation (eq 8) | {_pct(report['rates']['safety'])} |",
        f"| performance violation (eqs 10-11) | {_pct(report['rates']['performance'])} |",
        f"| did not complete | {_pct(report['rates']['not_completed'])} |",
        "",
        "Endings: " + ", ".join(f"{k} {v}" for k, v in sorted(report["status_counts"].items())) + ".",
        "",
        "A run counts as a violation of a constraint when it ended on it (an event), when its min margin "
        "is negative, or when it stopped early without a constraint event (step-size collapse, non-finite "
        "state, step budget, the demanded thrust turning over) with that constraint's margin the smallest "
        "at the stop"
        + (
            " (such stops by closest constraint: "
            + ", ".join(f"{k} {v}" for k, v in report["solver_stop_closest_constraint_counts"].items())
            + ")."
            if report["solver_stop_closest_constraint_counts"]
            else "."
        ),
        "",
        "## Distributions",
        "",
        "Min margins over every feasible run (up to where it stopped); final errors, effort and "
        "peak thrust over completed runs only.",
        "",
        "| metric | over | runs | mean | min | 5% | 50% | 95% | max |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, st in report["distributions"].items():
        over = report["distributions_over"][name]
        if not st.get("count"):
            lines.append(f"| {name} | {over} | 0 | - | - | - | - | - | - |")
            continue
        q = st["quantiles"]
        lines.append(
            f"| {name} | {over} | {st['count']} | {st['mean']:.4g} | {q['0']:.4g} | {q['0.05']:.4g} | "
            f"{q['0.5']:.4g} | {q['0.95']:.4g} | {q['1']:.4g} |"
        )
    infl = report["influence_on_min_safety_margin"]
    if infl:
        lines += ["", "## Influence on the min safety margin (Spearman rank correlation)", ""]
        lines += ["| parameter | rho |", "|---|---|"]
        for c, r in sorted(infl.items(), key=lambda kv: -abs(kv[1]) if math.isfinite(kv[1]) else 0):
            lines.append(f"| `{c}` | {r:.3f} |" if math.isfinite(r) else f"| `{c}` | - |")
    lines += ["", f"Worst runs by min safety margin: {', '.join(map(str, report['worst_runs'])) or '-'} "
              "(re-run one with `--rerun I`)."]
    if figures:
        lines += ["", "## Figures", ""] + [f"![{Path(f).stem}]({f})" for f in figures]
    return "\n".join(lines) + "\n"


# --- figures -----------------------------------------------------------------------


__all__ = [
    "aggregate",
    "classify_rows",
    "markdown",
    "spearman",
    "wilson_interval",
]
