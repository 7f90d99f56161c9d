"""A self-contained interactive page of one run: the 3-D flight with a time slider.

Needs the optional ``plotly`` (``pip install 'quadguard[html]'``); the page embeds
plotly.js, so it opens offline. Drawn in the figures' frame (altitude = -z).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from quadguard.errors import QuadguardError
from quadguard.plots.style import COLOURS, to_figure_frame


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
    """Write ``path`` (.html): the desired path, the flown path, the attacker's path, and
    a slider that places the vehicle, the attacker and its Omega_a ball at each time."""
    go = require_plotly()
    t = np.asarray(t)

    p, p_a, p_d = to_figure_frame(S["p"]), to_figure_frame(S["p_a"]), to_figure_frame(S["p_d"])
    idx = np.unique(np.linspace(0, t.size - 1, min(frames, t.size)).astype(int))
    u, v = np.meshgrid(np.linspace(0, 2 * np.pi, 16), np.linspace(0, np.pi, 9))
    sphere = np.stack([np.cos(u) * np.sin(v), np.sin(u) * np.sin(v), np.cos(v)])

    def moving(i):
        r = float(S["Omega_a"][i])
        c = p_a[i][:, None, None] + r * sphere
        return [
            go.Scatter3d(x=[p[i, 0]], y=[p[i, 1]], z=[p[i, 2]], mode="markers",
                         marker=dict(size=5, color=COLOURS["vehicle"]), name="vehicle"),
            go.Scatter3d(x=[p_a[i, 0]], y=[p_a[i, 1]], z=[p_a[i, 2]], mode="markers",
                         marker=dict(size=5, color=COLOURS["attacker"]), name="attacker"),
            go.Surface(x=c[0], y=c[1], z=c[2], opacity=0.25, showscale=False,
                       colorscale=[[0, COLOURS["attacker"]], [1, COLOURS["attacker"]]], name="Omega_a ball"),
        ]

    static = [
        go.Scatter3d(x=p_d[:, 0], y=p_d[:, 1], z=p_d[:, 2], mode="lines",
                     line=dict(color=COLOURS["desired"], dash="dash", width=2), name="p_d"),
        go.Scatter3d(x=p[:, 0], y=p[:, 1], z=p[:, 2], mode="lines",
                     line=dict(color=COLOURS["vehicle"], width=4), name="flown"),
        go.Scatter3d(x=p_a[:, 0], y=p_a[:, 1], z=p_a[:, 2], mode="lines",
                     line=dict(color=COLOURS["attacker"], width=2), name="attacker path"),
    ]
    n_static = len(static)
    fig = go.Figure(
        data=static + moving(idx[0]),
        frames=[go.Frame(data=moving(i), traces=list(range(n_static, n_static + 3)), name=f"{t[i]:.2f}") for i in idx],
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
