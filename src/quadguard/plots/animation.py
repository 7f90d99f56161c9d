"""An animation of one run: the 3-D flight beside d_e(t) and d_a(t) with a time cursor.

Drawn in the frame of the figures (x, y, altitude = -z; the paper's z points down):

* the vehicle: its body axes b_1, b_2 (thin) and the four rotors of an X frame on the
  arms, turned by R(Theta) of eq (1); drawn enlarged (the factor is in the legend) so
  that it reads at the scale of the path;
* every attacker and its ball d_a,i = Omega_a,i(s) (each attacker in its own colour
  when there are several);
* p_d(s, d_a) with the tube d_e < Omega_H(s, d_a) around it, shown as the ring of radius
  Omega_H at the current p_d, normal to the path;
* the path flown so far, and the desired path;
* on the right, d_e(t) against Omega_H and eps, and d_a,i(t) against Omega_a,i of each
  attacker, with a cursor; the title gives the nearest threat's margin.

The writer is matplotlib's ``FFMpegWriter`` on the ffmpeg binary that ``imageio-ffmpeg``
bundles (no system ffmpeg), H.264 in an MP4; a ``.gif`` path, or a missing
imageio-ffmpeg, uses matplotlib's ``PillowWriter`` instead.
"""

from __future__ import annotations

import os
from pathlib import Path

import matplotlib
import numpy as np
from matplotlib.animation import FFMpegWriter, PillowWriter
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator

from quadguard.errors import QuadguardError
from quadguard.plots.style import COLOURS, DOUBLE_COLUMN, _styled, attacker_colour, per_attacker, to_figure_frame
from quadguard.simulate import SimulationResult


def _rotations(Theta: np.ndarray) -> np.ndarray:
    import jax

    from quadguard.model.rigid_body import rotation

    return np.asarray(jax.vmap(rotation)(np.asarray(Theta)))


def _unit_sphere_circles(n: int = 41) -> list[np.ndarray]:
    """Three great circles and two latitude rings of the unit sphere (n points each)."""
    th = np.linspace(0, 2 * np.pi, n)
    c, s, z = np.cos(th), np.sin(th), np.zeros(n)
    rings = [np.stack([c, s, z], 1), np.stack([c, z, s], 1), np.stack([z, c, s], 1)]
    for h in (-0.6, 0.6):
        r = np.sqrt(1 - h**2)
        rings.append(np.stack([r * c, r * s, np.full(n, h)], 1))
    return rings


def _ring_basis(tangent: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    t = tangent / (np.linalg.norm(tangent) + 1e-12)
    a = np.array([0.0, 0.0, 1.0]) if abs(t[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    e1 = np.cross(t, a)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(t, e1)


def animate(result: SimulationResult, path: str | os.PathLike, **options) -> Path:
    """Write the animation of ``result`` to ``path`` (``.mp4``, or ``.gif``); see
    :func:`animate_signals` for the options."""
    return animate_signals(result.scenario.name, np.asarray(result.t), result.signals, path, **options)


def animate_run_dir(run_dir: str | os.PathLike, path: str | os.PathLike | None = None, **options) -> Path:
    """The animation of a run folder written by ``quadguard run`` (its trajectory.csv),
    to ``path`` (default ``RUN_DIR/flight.mp4``)."""
    from quadguard import io

    run_dir = Path(run_dir)
    name, t, signals = io.read_trajectory_csv(run_dir)
    return animate_signals(name, t, signals, path or run_dir / "flight.mp4", **options)


@_styled
def animate_signals(
    name: str,
    t: np.ndarray,
    S,
    path: str | os.PathLike,
    *,
    fps: int = 15,
    speed: float = 1.0,
    dpi: int = 120,
    arm_m: float = 0.25,
) -> Path:
    """Write the animation of one run to ``path`` (``.mp4``, or ``.gif``) and return the
    path written (``.gif`` when no ffmpeg is available).

    Args:
        name: the scenario's name (for the title).
        t, S: saved times and signals (``p``, ``p_a``, ``p_d``, ``Theta``, ``d_e``,
            ``Omega_H``, ``eps``, ``d_a``, ``Omega_a``), as in a SimulationResult
            (``p_a`` (T, N, 3), ``d_a`` and ``Omega_a`` (T, N); (T, 3) and (T,) are one attacker).
        fps: frames per second of the video.
        speed: seconds of flight per second of video.
        arm_m: the vehicle's arm length, m (drawn enlarged).
    """
    path = Path(path)
    if path.suffix.lower() not in (".mp4", ".gif"):
        raise QuadguardError(f"the animation is written as .mp4 or .gif; got '{path.name}'")
    if not (fps >= 1 and speed > 0):
        raise QuadguardError(f"fps must be >= 1 and speed > 0; got fps={fps}, speed={speed}")
    t = np.asarray(t)
    if t.size < 2:
        raise QuadguardError("the run has fewer than two saved times; there is nothing to animate")
    n_frames = max(2, int(np.ceil((t[-1] - t[0]) / speed * fps)) + 1)
    frame_t = np.linspace(t[0], t[-1], n_frames)
    idx = np.clip(np.searchsorted(t, frame_t), 0, t.size - 1)

    p, p_d = to_figure_frame(S["p"]), to_figure_frame(S["p_d"])
    p_a = to_figure_frame(per_attacker(S["p_a"], vector=True))  # (T, N, 3)
    d_a, Om_a = per_attacker(S["d_a"]), per_attacker(S["Omega_a"])  # (T, N)
    n = p_a.shape[1]
    colours = [attacker_colour(i, n) for i in range(n)]
    R = _rotations(S["Theta"])
    flip = np.diag([1.0, 1.0, -1.0])
    pts = np.concatenate([p, p_a.reshape(-1, 3), p_d])
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    span = np.maximum(hi - lo, 0.25 * (hi - lo).max()) * 1.1 + 1.0  # true aspect, no flat axis
    centre, half = (lo + hi) / 2, span / 2
    scale = max(1.0, 0.03 * span.max() / arm_m)  # the vehicle spans ~6% of the view
    arm = arm_m * scale
    arms_body = arm * np.array([[1, 1, 0], [1, -1, 0], [-1, -1, 0], [-1, 1, 0]]) / np.sqrt(2)
    circle = np.stack([np.cos(np.linspace(0, 2 * np.pi, 17)), np.sin(np.linspace(0, 2 * np.pi, 17)), np.zeros(17)], 1)
    rotor_r = 0.35 * arm
    tangent = np.gradient(p_d, axis=0)
    sphere = _unit_sphere_circles()

    # even pixel sizes: H.264 with yuv420p needs them
    w_in, h_in = (2 * round(x * dpi / 2) / dpi for x in (DOUBLE_COLUMN * 1.03, DOUBLE_COLUMN * 0.44))
    fig = Figure(figsize=(w_in, h_in), dpi=dpi)
    FigureCanvasAgg(fig)
    gs = fig.add_gridspec(2, 2, width_ratios=[1.5, 1.0], left=0.0, right=0.98, top=0.92, bottom=0.13, hspace=0.12)
    ax = fig.add_subplot(gs[:, 0], projection="3d")
    ax_e = fig.add_subplot(gs[0, 1])
    ax_a = fig.add_subplot(gs[1, 1], sharex=ax_e)
    ax_e.tick_params(labelbottom=False)
    for a in (ax_e, ax_a):
        a.xaxis.set_major_locator(MaxNLocator(5))
        a.yaxis.set_major_locator(MaxNLocator(4))

    ax.plot(*p_d.T, color=COLOURS["desired"], lw=0.8, ls="--", label="p_d")
    (flown,) = ax.plot([], [], [], color=COLOURS["vehicle"], lw=1.2, label="flown")
    att_traces, att_dots = [], []
    for i, c in enumerate(colours):
        att_traces.append(ax.plot([], [], [], color=c, lw=0.8, alpha=0.6)[0])
        att_dots.append(ax.plot([], [], [], "o", color=c, ms=4, label="attacker" if n == 1 else f"attacker {i + 1}")[0])
    (ring,) = ax.plot([], [], [], color=COLOURS["bound"], lw=1.0, label="d_e = Omega_H ring")
    arm_lines = [ax.plot([], [], [], color="0.15", lw=1.2)[0] for _ in range(2)]
    rotor_lines = [ax.plot([], [], [], color=c, lw=1.0)[0] for c in ("C3", "C3", "C0", "C0")]
    balls = [[ax.plot([], [], [], color=c, lw=0.6, alpha=0.6)[0] for _ in sphere] for c in colours]
    ax.set_xlim(centre[0] - half[0], centre[0] + half[0])
    ax.set_ylim(centre[1] - half[1], centre[1] + half[1])
    ax.set_zlim(centre[2] - half[2], centre[2] + half[2])
    ax.set_box_aspect(tuple(span / span.max()), zoom=1.05)
    for axis in (ax.xaxis, ax.yaxis, ax.zaxis):
        axis.set_major_locator(MaxNLocator(4))
    ax.tick_params(labelsize=6)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("altitude -z (m)")
    ax.legend(loc="upper left", fontsize=7, frameon=False, title=f"vehicle drawn x{scale:.0f}", title_fontsize=7)
    title = fig.suptitle("", x=0.5, y=0.985, fontsize=8)

    ax_e.plot(t, S["d_e"], color=COLOURS["vehicle"], lw=1.0, label="d_e")
    ax_e.plot(t, S["Omega_H"], color=COLOURS["bound"], lw=1.0, ls="--", label="Omega_H")
    ax_e.axhline(float(np.asarray(S["eps"]).ravel()[0]), color=COLOURS["eps"], lw=0.8, ls=":", label="eps")
    ax_e.set_ylabel("tracking (m)")
    ax_e.legend(fontsize=7, frameon=False, loc="upper right")
    common = bool(np.allclose(Om_a, Om_a[:, :1], rtol=0.0, atol=1e-12, equal_nan=True))
    for i, c in enumerate(colours):
        ax_a.plot(t, d_a[:, i], color=c, lw=1.0, label="d_a" if n == 1 else f"d_a,{i + 1}")
        if not common:
            ax_a.plot(t, Om_a[:, i], color=c, lw=1.0, ls="--", label=f"Omega_a,{i + 1}")
    if common:
        ax_a.plot(t, Om_a[:, 0], color=COLOURS["bound"], lw=1.0, ls="--", label="Omega_a")
    ax_a.set_ylabel("safety (m)")
    ax_a.set_xlabel("t (s)")
    ax_a.legend(fontsize=7, frameon=False, loc="upper right", ncol=1 if n == 1 else 2)
    nearest = np.min(d_a - Om_a, axis=1)  # the nearest threat's margin
    cursors = [a.axvline(t[0], color="0.3", lw=0.8) for a in (ax_e, ax_a)]

    def draw(k: int) -> None:
        i = idx[k]
        flown.set_data_3d(*p[: i + 1].T)
        for j in range(n):
            att_traces[j].set_data_3d(*p_a[: i + 1, j].T)
            att_dots[j].set_data_3d([p_a[i, j, 0]], [p_a[i, j, 1]], [p_a[i, j, 2]])
        e1, e2 = _ring_basis(tangent[i])
        th = np.linspace(0, 2 * np.pi, 40)
        rr = p_d[i] + S["Omega_H"][i] * (np.outer(np.cos(th), e1) + np.outer(np.sin(th), e2))
        ring.set_data_3d(*rr.T)
        Rw = flip @ R[i] @ flip  # body axes in the figures' frame
        tips = p[i] + arms_body @ Rw.T
        for j, line in enumerate(arm_lines):
            a, b = tips[j], tips[j + 2]
            line.set_data_3d([a[0], b[0]], [a[1], b[1]], [a[2], b[2]])
        for j, line in enumerate(rotor_lines):
            c = tips[j] + rotor_r * circle @ Rw.T
            line.set_data_3d(*c.T)
        for j in range(n):
            r_a = float(Om_a[i, j])
            for line, circ in zip(balls[j], sphere):
                line.set_data_3d(*(p_a[i, j] + r_a * circ).T)
        for c in cursors:
            c.set_xdata([t[i], t[i]])
        title.set_text(
            f"{name}: t = {t[i]:5.2f} s,  {'d_a - Omega_a' if n == 1 else 'min_i d_a,i - Omega_a,i'} = {nearest[i]:.2f} m,"
            f"  Omega_H - d_e = {S['Omega_H'][i] - S['d_e'][i]:.2f} m"
        )

    path.parent.mkdir(parents=True, exist_ok=True)
    out, ffmpeg = path, None
    if path.suffix.lower() == ".mp4":
        try:
            import imageio_ffmpeg

            ffmpeg = imageio_ffmpeg.get_ffmpeg_exe()
        except (ImportError, RuntimeError):
            out = path.with_suffix(".gif")
    with matplotlib.rc_context({"animation.ffmpeg_path": ffmpeg} if ffmpeg else {}):
        if ffmpeg:
            writer = FFMpegWriter(fps=fps, codec="libx264", extra_args=["-pix_fmt", "yuv420p"])
        else:
            writer = PillowWriter(fps=fps)
        with writer.saving(fig, str(out), dpi=dpi):
            for k in range(n_frames):
                draw(k)
                writer.grab_frame()
    return out


__all__ = ["animate", "animate_run_dir", "animate_signals"]
