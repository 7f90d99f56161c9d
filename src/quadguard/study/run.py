"""One run written to a folder: summary.json, trajectory.csv and the figures."""

from __future__ import annotations

from pathlib import Path


def attacker_rows(attackers: list[dict], fmt) -> list[tuple[str, str]]:
    """With several attackers (``summary["attackers"]``), two rows each: its least safety
    margin and its closest approach; none with one attacker (the nearest threat's rows
    are then that attacker's)."""
    if len(attackers) < 2:
        return []
    rows = []
    for i, a in enumerate(attackers, start=1):
        rows.append((f"attacker {i}: min d_a,{i} - Omega_a,{i} (m)", fmt(a["min_safety_margin"])))
        rows.append((f"attacker {i}: closest approach d_a,{i} (m) at t (s)",
                     f"{fmt(a['min_d_a'])} at {fmt(a['t_min_d_a'])}"))
    return rows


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

    attackers = summary.get("attackers") or []
    several = len(attackers) > 1
    rows = [
        ("status", summary["status"]),
        ("simulated time (s)", summary["duration_s"]),
        ("all signals finite", summary["finite"]),
        ("min safety margin, nearest threat (m)" if several
         else "min safety margin d_a - Omega_a (m)", summary["min_safety_margin"]),
        *attacker_rows(attackers, fmt),
        ("min upper margin Omega_H - d_e (m)", summary["min_upper_margin"]),
        ("min lower margin d_e - eps (m)", summary["min_lower_margin"]),
        ("final d_e (m)", summary["final_tracking_error"]),
        ("final |sdot - v_d|", summary["final_speed_error"]),
        ("final thrust F (N)", summary["final_thrust"]),
        ("peak thrust demanded / delivered (N)", _pair(summary["peak_thrust"], summary["peak_thrust_delivered"])),
        ("thrust limit F_max (N), time saturated (s)", _pair(sat["limit"], sat["time_saturated_s"]))
        if "rotors" not in summary["saturation"]
        else (
            f"rotors ({summary['saturation']['rotors']['layout']}): T_max (N), time saturated (s)",
            _pair(summary["saturation"]["rotors"]["T_max"], summary["saturation"]["rotors"]["time_saturated_s"]),
        ),
        ("min u_3 (N)", summary.get("min_u3")),
        ("max attitude error, 2nd half (rad)", summary["max_attitude_error_last_half"]),
        ("least room the constraints left (m)", summary["admissible_room"]["min_margin"]),
        ("control", "continuous" if summary["control"]["rate_hz"] is None else f"sampled at {summary['control']['rate_hz']:g} Hz, output held"),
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
        cp = diag.get("critical_point") or {}
        if cp.get("kind") == "local minimum":
            console.print(
                f"there the vehicle sat near a local minimum of V_p with V_p = {cp['V_p']:.3g} > 0 "
                f"(the tracking and safety pulls cancel to {cp['balance']:.2f}; cos(p_d - p, p_a - p) = "
                f"{cp['alignment']:.2f}): no velocity gives the composite decrease of (18) there (docs/zoo.md)"
            )
        elif cp.get("kind") == "saddle":
            console.print(
                f"there the vehicle sat near a saddle of V_p (the pulls cancel to {cp['balance']:.2f}; docs/zoo.md)"
            )
        given_up = diag.get("tube_given_up")
        if given_up:
            console.print(
                f"the tube was given up to safety from t = {given_up['from_t']:.2f} s "
                "(D7's tracking row yielding to the safety row"
                + (f", slack up to {given_up['max_slack']:.3g} m/s)" if given_up["max_slack"] is not None else ")")
            )
        if room["first_infeasible_t"] is not None:
            console.print(
                f"[bold red]the scenario left no admissible position[/] from t = {room['first_infeasible_t']:.2f} s "
                f"(short by {-room['min_margin']:.3g} m at t = {room['t_min_margin']:.2f} s): "
                "no controller could keep every constraint there"
            )


def run_and_write(
    scenario,
    controller,
    out: Path,
    *,
    figures: bool = True,
    quiet: bool = False,
    animate: bool = False,
    html: bool = False,
    plant: str = "quadguard",
    aero: bool = True,
):
    """Simulate, write summary.json, trajectory.csv and figures into ``out``; with
    ``animate`` also ``flight.mp4`` (:mod:`quadguard.plots.animation`), with ``html``
    ``flight.html`` (:mod:`quadguard.plots.html`, needs plotly). ``plant="rotorpy"``
    flies the controller on RotorPy's multirotor (:mod:`quadguard.cosimulate`), with
    its aerodynamics when ``aero``.

    Whatever was computed is written even when the run ends early.
    """
    if html:  # refuse before the run, not after it
        from quadguard.plots.html import require_plotly

        require_plotly()
    from quadguard import io, metrics

    if plant == "rotorpy":
        from quadguard.cosimulate import simulate_rotorpy

        result = simulate_rotorpy(scenario, controller, aero=aero)
    else:
        from quadguard.simulate import simulate

        result = simulate(scenario, controller)
    summ = metrics.summary(result)
    summ["plant"] = {"model": plant, **({"aerodynamics": aero} if plant == "rotorpy" else {})}
    out.mkdir(parents=True, exist_ok=True)
    io.write_trajectory_csv(out / "trajectory.csv", result)
    if figures:
        from quadguard.plots import figures as plots

        summ["figures"] = [str(p.name) for p in plots.plot_run(result, out)]
    io.write_json(out / "summary.json", summ)
    extra = []
    if animate:
        from quadguard.plots.animation import animate as write_animation

        extra.append(write_animation(result, out / "flight.mp4").name)
    if html:
        from quadguard.plots.html import write_html

        extra.append(write_html(scenario.name, result.t, result.signals, out / "flight.html").name)
    if not quiet:
        print_summary_table(summ)
        print(f"wrote {out}/summary.json, trajectory.csv" + (" and figures" if figures else "") + "".join(f", {e}" for e in extra))
    return result, summ
