"""Rerun the ablation table of docs/deviations.md: the paper run (20 s, actuator limits
on) under the default composite barrier with D7's choices changed in turn, under
quadguard 0.2's default (D1-D5) with each of its deviations taken out or changed,
and under the named variants. Prints a Markdown table.

A run that fails is capped at 200,000 solver steps (the default cap is 1,000,000), so
the table takes a few minutes on a 2-core machine.

    .venv/bin/python benchmarks/ablations.py
"""

from __future__ import annotations

import dataclasses

import numpy as np

import quadguard as qg
from quadguard.control.attitude import AttitudeLoop
from quadguard.control import CompositeBarrier
from quadguard.simulate import simulate

PAPER = qg.scenarios.paper()
PAPER = dataclasses.replace(PAPER, solver=dataclasses.replace(PAPER.solver, max_steps=200_000))
D5 = AttitudeLoop(integral_damping=0.5)
W = dict(step1="composite", attacker_velocity="rbf")  # the composite Step 1 of D1-D5

ROWS = {
    "**default (D1-D7)**": CompositeBarrier(),
    "D7 with the path speed in the QP (sigma chosen too)": CompositeBarrier(yield_path_speed=True),
    "D7 with the RBF estimate (no D6)": CompositeBarrier(attacker_velocity="rbf"),
    "D7 with a stiff tracking row (weight 10)": CompositeBarrier(tracking_softness=10.0),
    "D7 with gamma_a = 3 /s": CompositeBarrier(growth=(1.0, 3.0)),
    "weighted (D1-D5, quadguard 0.2's default)": CompositeBarrier.weighted(),
    "as printed": CompositeBarrier.printed(),
    "regularised (D1-D3, quadguard 0.1's default)": CompositeBarrier.regularised(),
    "D1-D5: D4 off (k_p = 1), D5 on": CompositeBarrier(**W, barrier_weight=1.0),
    "D1-D5: D4 with k_p = 0.05": CompositeBarrier(**W, barrier_weight=0.05),
    "D1-D5: D4 with k_p = 0.01": CompositeBarrier(**W, barrier_weight=0.01),
    "D1-D5: D5 off": CompositeBarrier(**W, attitude=AttitudeLoop()),
    "D1-D5: D5 with zeta_I = 1 (k_I = k^2/4)": CompositeBarrier(**W, attitude=AttitudeLoop(integral_damping=1.0)),
    "D1-D5: D5 with zeta_I = 0.707 (k_I = k^2/2)": CompositeBarrier(**W, attitude=AttitudeLoop(integral_damping=2**-0.5)),
    "D1-D5: D5 off, eps_tau = 0.01 instead": CompositeBarrier(**W, attitude=AttitudeLoop(eps_tau=0.01)),
    "D1-D5: D1 without a0": CompositeBarrier(**W, feedforward=False),
    "D1-D5: D1 without lambda": CompositeBarrier(**W, regularisation=0.0),
    "D1-D5: D2 off (no command filter, so no D5)": CompositeBarrier(**W, attitude=AttitudeLoop(command_filter=None)),
    "D1-D5: D3 off": CompositeBarrier(**W, attitude=dataclasses.replace(D5, rho_projection=False)),
    "D6 on (the 'observer' variant, D1-D6)": CompositeBarrier(step1="composite"),
}


def _outcome(r):
    return "completes" if r.ok else f"stops at {r.t[-1]:.2f} s ({r.status})"


def main():
    mg = float(PAPER.plant.m * PAPER.plant.g)
    print(
        "| variant | outcome | steps | min d_a - Omega_a | min Omega_H - d_e | min d_e - eps | d_e(20) "
        "| peak F / m g | min u_3 (N) | attitude error t >= 10 s (roll, pitch, yaw) |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for name, ctrl in ROWS.items():
        r = simulate(PAPER, ctrl)
        S, t = r.signals, r.t
        err = np.abs(S["Theta"] - S["Theta_d"])[t >= 10.0]
        att = ", ".join(f"{x:.3f}" for x in err.max(axis=0)) if r.ok else "-"
        d_e = f"{S['d_e'][-1]:.3f}" if r.ok else "-"
        print(
            f"| {name} | {_outcome(r)} | {r.num_steps} | {S['margin_safety'].min():.3g} | "
            f"{S['margin_upper'].min():.3g} | {S['margin_lower'].min():.3g} | {d_e} | "
            f"{S['F'].max() / mg:.3g} | {S['ctrl_u3'].min():.3g} | {att} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
