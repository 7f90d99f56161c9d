"""Command-line options shared by every study that simulates (``run``, ``compare``, ``sweep``)."""

from __future__ import annotations

import argparse

from quadguard.control import VARIANTS, variants_of


def add_scenario_options(p: argparse.ArgumentParser) -> None:
    """``--scenario``, ``--duration`` and ``--rate-hz``, shared by every command that simulates."""
    p.add_argument("--scenario", default="paper", help="built-in name or scenario file (.toml)")
    p.add_argument("--duration", type=float, default=None, help="horizon in s (default: the scenario's)")
    add_rate_option(p)


def add_rate_option(p: argparse.ArgumentParser) -> None:
    """``--rate-hz`` (also for ``compare``, whose ``--scenario`` takes several)."""
    p.add_argument(
        "--rate-hz",
        type=float,
        default=None,
        help="sampled-data control: the law every 1/RATE s, its output held (default: the scenario's [control], else continuous)",
    )


def add_controller_options(p: argparse.ArgumentParser) -> None:
    """``--controller`` and ``--variant`` (see :func:`make_controller`)."""
    p.add_argument("--controller", default="composite_barrier", help="controller name")
    p.add_argument(
        "--variant",
        default="default",
        choices=tuple(dict.fromkeys(VARIANTS + variants_of("cbf_qp"))),
        help="composite-barrier variant: 'default' (D1-D8 with D11, and D15's and D16's filters of the vehicle's and the attackers' positions where their noise is declared; docs/deviations.md), 'raw-attacker' (the default without D16), 'unfiltered' (the default without D15 and D16), 'delivery-gated' (the default with D17, the attitude adaptation integrating only the torque the actuators deliver), 'lookahead' (the default with D9, the look-ahead safety barrier), 'governed' (the default with D10, the path-speed governor), 'tube-cbf' (the default with D13, the tube row slack at its target), 'eta-rate' (the default with D14, the tracking preference on eta_e's own rate), 'eta-blend' (the default with D14b, D14's preference at the target and D11's towards the walls), 'disturbance' (D1-D8, quadguard 0.4's default), 'rows' (D1-D7, quadguard 0.3's default), 'weighted' (D1-D5, quadguard 0.2's default), 'observer' (D1-D6), 'regularised' (D1-D3, quadguard 0.1's default) or 'printed'; cbf_qp variant: 'default' (its HOCBF rows robust to an unmodelled acceleration of 0.1 m/s^2) or 'nominal' (rows on the nominal model)",
    )
    p.add_argument(
        "--observer-bandwidth",
        type=float,
        default=None,
        metavar="W",
        help="the attacker observer's bandwidth, fixed, rad/s. Default: 20 for a noiseless attacker measurement, and from [sensing] sigma_p_a and the rate, min(20, (B^2 / (sigma_p_a^2 T_s))^(1/5)) with B = 0.0035 m/s^2, for a noisy one (1 rad/s at 5 cm and 200 Hz; docs/deviations.md, section 8)",
    )
