"""Rerun the ablation and attitude-claim tables of docs/deviations.md.

Each row is a full 20 s paper run (about 10-30 s each on a 2-core machine, more
for the variants that need many steps). Prints Markdown tables.

    .venv/bin/python benchmarks/ablations.py [--only ablations|attitude]
"""

from __future__ import annotations

import argparse

import numpy as np

import quadguard as qg
from quadguard.attitude import AttitudeLoop
from quadguard.controllers import CompositeBarrier
from quadguard.scenario import replace
from quadguard.simulate import simulate

PAPER = qg.scenarios.paper()

ABLATIONS = {
    "default (D1 + D2 + D3)": (PAPER, CompositeBarrier()),
    "as printed": (PAPER, CompositeBarrier.printed()),
    "D1 without a0 (lambda = 1), D2, D3": (PAPER, CompositeBarrier(feedforward=False)),
    "D1 without lambda (a0 only), D2, D3": (PAPER, CompositeBarrier(regularisation=0.0)),
    "printed (18), D2, D3": (PAPER, CompositeBarrier(regularisation=0.0, feedforward=False)),
    "D1, D3, no command filter": (PAPER, CompositeBarrier(attitude=AttitudeLoop(command_filter=None))),
    "D1, D2, no projection": (PAPER, CompositeBarrier(attitude=AttitudeLoop(rho_projection=False))),
}


def _gain(name, value):
    return replace(PAPER, lambda s: getattr(s.design.position, name), value)


ATTITUDE = {
    "none (default)": (PAPER, CompositeBarrier()),
    "K_v = 2": (_gain("K_v", 2.0), CompositeBarrier()),
    "K_v = 5": (_gain("K_v", 5.0), CompositeBarrier()),
    "K_v = 15": (_gain("K_v", 15.0), CompositeBarrier()),
    "rhohat_J(0) = 16": (replace(PAPER, lambda s: s.initial.rho_J_hat0, 16.0), CompositeBarrier()),
    "eps_r = 0.01": (replace(PAPER, lambda s: s.design.eps_r, 0.01), CompositeBarrier()),
    "eps_tau = 0.05": (PAPER, CompositeBarrier(attitude=AttitudeLoop(eps_tau=0.05))),
    "eps_tau = 0.03": (PAPER, CompositeBarrier(attitude=AttitudeLoop(eps_tau=0.03))),
    "rho_min = 1": (PAPER, CompositeBarrier(attitude=AttitudeLoop(rho_min=1.0))),
    "w = 40 rad/s": (PAPER, CompositeBarrier(attitude=AttitudeLoop(command_filter=40.0))),
    "w = 10 rad/s": (PAPER, CompositeBarrier(attitude=AttitudeLoop(command_filter=10.0))),
    "lambda = 0.1": (PAPER, CompositeBarrier(regularisation=0.1)),
}


def _outcome(r):
    return "completes" if r.ok else f"stops at {r.t[-1]:.2f} s ({r.status})"


def ablations():
    print("| variant | outcome | min d_a - Omega_a | min Omega_H - d_e | min d_e - eps |")
    print("|---|---|---|---|---|")
    for name, (sc, ctrl) in ABLATIONS.items():
        r = simulate(sc, ctrl)
        S = r.signals
        print(
            f"| {name} | {_outcome(r)} | {S['margin_safety'].min():.3g} | "
            f"{S['margin_upper'].min():.3g} | {S['margin_lower'].min():.3g} |",
            flush=True,
        )


def attitude():
    print("| change | outcome | peak F (N) | error t >= 10 s | t >= 12 s |")
    print("|---|---|---|---|---|")
    for name, (sc, ctrl) in ATTITUDE.items():
        r = simulate(sc, ctrl)
        S, t = r.signals, r.t
        err = np.abs(S["Theta"] - S["Theta_d"])
        cols = []
        for a in (10.0, 12.0):
            cols.append(", ".join(f"{x:.3g}" for x in err[t >= a].max(axis=0)) if r.ok else "-")
        peak = f"{S['F'].max():.0f}" if r.ok else "-"
        print(f"| {name} | {_outcome(r)} | {peak} | {cols[0]} | {cols[1]} |", flush=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--only", choices=["ablations", "attitude"])
    args = ap.parse_args()
    if args.only in (None, "ablations"):
        ablations()
    if args.only in (None, "attitude"):
        attitude()


if __name__ == "__main__":
    main()
