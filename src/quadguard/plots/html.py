"""A self-contained interactive page of one run: the 3-D flight with a time slider.

Needs the optional ``plotly`` (``pip install 'quadguard[html]'``); the page embeds
plotly.js, so it opens offline. Drawn in the figures' frame (altitude = -z).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from quadguard.errors import QuadguardError
from quadguard.plots.style import COLOURS, attacker_colour, per_attacker, to_figure_frame


def require_plotly():
    """plotly.graph_objects, or a one-line refusal naming the extra to install."""
    try:
        import plotly.graph_objects as go
    except ImportError:
        raise QuadguardError(
            "the interactive view needs plotly; install it with: pip install 'quadguard[html]'"
        ) from None
    return go


def write_html(name: str, t: np.ndarray, S, path: str | os.PathLike, *, frames: int = 120) -> Path:
    """Write ``path`` (.html): the desired path, the flown path, every attacker's path, and
    a slider that places the vehicle, each attacker and its Omega_a ball at each time
    (``S`` as in a SimulationResult: ``p_a`` (T, N, 3), ``Omega_a`` (T, N))."""
    go = require_plotly()
    t = np.asarray(t)

    p, p_d = to_figure_frame(S["p"]), to_figure_frame(S["p_d"])
    p_a = to_figure_frame(per_attacker(S["p_a"], vector=True))  # (T, N, 3)
    Om_a = per_attacker(S["Omega_a"])  # (T, N)
    n = p_a.shape[1]
    colours = [attacker_colour(i, n) for i in range(n)]
    who = ["attacker"] if n == 1 else [f"attacker {i + 1}" for i in range(n)]
    idx = np.unique(np.linspace(0, t.size - 1, min(frames, t.size)).astype(int))
    u, v = np.meshgrid(np.linspace(0, 2 * np.pi, 16), np.linspace(0, np.pi, 9))
    sphere = np.stack([np.cos(u) * np.sin(v), np.sin(u) * np.sin(v), np.cos(v)])

    def moving(i):
        traces = [
            go.Scatter3d(x=[p[i, 0]], y=[p[i, 1]], z=[p[i, 2]], mode="markers",
                         marker=dict(size=5, color=COLOURS["vehicle"]), name="vehicle"),
        ]
        for j in range(n):
            r = float(Om_a[i, j])
            c = p_a[i, j][:, None, None] + r * sphere
            traces += [
                go.Scatter3d(x=[p_a[i, j, 0]], y=[p_a[i, j, 1]], z=[p_a[i, j, 2]], mode="markers",
                             marker=dict(size=5, color=colours[j]), name=who[j]),
                go.Surface(x=c[0], y=c[1], z=c[2], opacity=0.25, showscale=False,
                           colorscale=[[0, colours[j]], [1, colours[j]]],
                           name="Omega_a ball" if n == 1 else f"Omega_a ball, {who[j]}"),
            ]
        return traces

    static = [
        go.Scatter3d(x=p_d[:, 0], y=p_d[:, 1], z=p_d[:, 2], mode="lines",
                     line=dict(color=COLOURS["desired"], dash="dash", width=2), name="p_d"),
        go.Scatter3d(x=p[:, 0], y=p[:, 1], z=p[:, 2], mode="lines",
                     line=dict(color=COLOURS["vehicle"], width=4), name="flown"),
    ] + [
        go.Scatter3d(x=p_a[:, j, 0], y=p_a[:, j, 1], z=p_a[:, j, 2], mode="lines",
                     line=dict(color=colours[j], width=2), name=f"{who[j]} path")
        for j in range(n)
    ]
    n_static = len(static)
    fig = go.Figure(
        data=static + moving(idx[0]),
        frames=[go.Frame(data=moving(i), traces=list(range(n_static, n_static + 1 + 2 * n)), name=f"{t[i]:.2f}")
                for i in idx],
    )
    steps = [dict(method="animate", label=f"{t[i]:.1f}",
                  args=[[f"{t[i]:.2f}"], dict(mode="immediate", frame=dict(duration=0, redraw=True))]) for i in idx]
    fig.update_layout(
        title=f"{name}: the flight (altitude = -z); drag the slider",
        scene=dict(xaxis_title="x (m)", yaxis_title="y (m)", zaxis_title="altitude -z (m)", aspectmode="data"),
        sliders=[dict(active=0, steps=steps, currentvalue=dict(prefix="t = ", suffix=" s"))],
        updatemenus=[dict(type="buttons", showactive=False, buttons=[
            dict(label="play", method="animate",
                 args=[None, dict(frame=dict(duration=50, redraw=True), fromcurrent=True)])])],
    )
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.write_html(str(path), include_plotlyjs=True, full_html=True)
    return path


__all__ = ["require_plotly", "write_html"]
