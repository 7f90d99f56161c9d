"""Writing a run to disk: ``summary.json`` and ``trajectory.csv``.

trajectory.csv has one row per saved time and the columns of :func:`csv_columns`: with
one attacker those of :data:`CSV_COLUMNS` (``x_a, y_a, z_a`` after ``z_d``, ``d_a,
Omega_a`` after ``v_d``); with ``N > 1`` attackers the attacker columns are numbered
and grouped per attacker where ``x_a`` was: ``x_a1, y_a1, z_a1, d_a1, Omega_a1, x_a2,
...``, and there is no ``d_a``/``Omega_a`` column.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from quadguard.simulate import SimulationResult

#: trajectory.csv columns with one attacker: (column name, signal, component or None);
#: the attacker signals ``p_a``, ``d_a``, ``Omega_a`` are those of the attacker (index 0
#: of their attacker axis). :func:`csv_columns` gives the layout for any number.
CSV_COLUMNS: tuple[tuple[str, str, int | None], ...] = (
    ("t", "t", None),
    ("x", "p", 0), ("y", "p", 1), ("z", "p", 2),
    ("vx", "v", 0), ("vy", "v", 1), ("vz", "v", 2),
    ("phi", "Theta", 0), ("theta", "Theta", 1), ("psi", "Theta", 2),
    ("phi_d", "Theta_d", 0), ("theta_d", "Theta_d", 1), ("psi_d", "Theta_d", 2),
    ("x_d", "p_d", 0), ("y_d", "p_d", 1), ("z_d", "p_d", 2),
    ("x_a", "p_a", 0), ("y_a", "p_a", 1), ("z_a", "p_a", 2),
    ("s", "s", None), ("sdot", "sdot", None), ("v_d", "v_d", None),
    ("d_a", "d_a", None), ("Omega_a", "Omega_a", None),
    ("d_e", "d_e", None), ("Omega_H", "Omega_H", None), ("eps", "eps", None),
    ("F", "F", None), ("tau_phi", "tau", 0), ("tau_theta", "tau", 1), ("tau_psi", "tau", 2),
    ("u_x", "u", 0), ("u_y", "u", 1), ("u_z", "u", 2),
)


def _clean(obj: Any) -> Any:
    """JSON-safe: non-finite floats become null, numpy scalars become Python."""
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if isinstance(obj, (np.floating, float)):
        x = float(obj)
        return x if math.isfinite(x) else None
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, np.ndarray):
        return _clean(obj.tolist())
    return obj


def atomic_write_text(path: Path, text: str) -> None:
    """Write via a temporary file in the same folder, then rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; give the file the usual mode
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_json(path: Path, data: dict) -> None:
    atomic_write_text(path, json.dumps(_clean(data), indent=2, allow_nan=False) + "\n")


#: the signals with an attacker axis (``p_a`` (T, N, 3), ``d_a`` and ``Omega_a`` (T, N))
ATTACKER_SIGNALS: tuple[str, ...] = ("p_a", "d_a", "Omega_a")


def csv_columns(n_attackers: int = 1) -> tuple[tuple[str, str, int | None, int | None], ...]:
    """The columns of trajectory.csv for ``n_attackers``: ``(column name, signal,
    attacker or None, component or None)``; see the module docstring."""
    if n_attackers < 1:
        raise ValueError(f"a run has at least one attacker; got {n_attackers}")
    out: list[tuple[str, str, int | None, int | None]] = []
    for name, key, comp in CSV_COLUMNS:
        if key not in ATTACKER_SIGNALS:
            out.append((name, key, None, comp))
        elif n_attackers == 1:
            out.append((name, key, 0, comp))
        elif key == "p_a" and comp == 0:  # every attacker's block where x_a was
            for i in range(n_attackers):
                k = i + 1
                out += [
                    (f"x_a{k}", "p_a", i, 0), (f"y_a{k}", "p_a", i, 1), (f"z_a{k}", "p_a", i, 2),
                    (f"d_a{k}", "d_a", i, None), (f"Omega_a{k}", "Omega_a", i, None),
                ]
    return tuple(out)


def _with_attacker_axis(key: str, arr) -> np.ndarray:
    """``p_a`` as (T, N, 3), ``d_a``/``Omega_a`` as (T, N); a signal saved before the
    attacker axis ((T, 3), (T,)) is one attacker."""
    arr = np.asarray(arr)
    if arr.ndim == (2 if key == "p_a" else 1):
        arr = arr[:, None]
    return arr


def n_attackers_of(result: SimulationResult) -> int:
    """How many attackers the run has (the attacker axis of ``d_a``)."""
    return int(_with_attacker_axis("d_a", result.signals["d_a"]).shape[1])


def trajectory_table(result: SimulationResult) -> tuple[list[str], np.ndarray]:
    """Header and rows of trajectory.csv (:func:`csv_columns` of the run's attackers)."""
    cols, names = [], []
    for name, key, attacker, comp in csv_columns(n_attackers_of(result)):
        arr = result.t if key == "t" else result.signals[key]
        if attacker is not None:
            arr = _with_attacker_axis(key, arr)[:, attacker]
        cols.append(arr if comp is None else arr[:, comp])
        names.append(name)
    return names, np.stack(cols, axis=1)


def write_trajectory_csv(path: Path, result: SimulationResult) -> None:
    names, rows = trajectory_table(result)
    lines = [",".join(names)]
    lines += [",".join(f"{x:.10g}" for x in row) for row in rows]
    atomic_write_text(path, "\n".join(lines) + "\n")


def read_trajectory_csv(run_dir: Path) -> tuple[str, np.ndarray, dict[str, np.ndarray]]:
    """Read back a run folder written by ``quadguard run``: the scenario's name (from
    summary.json), the saved times and the signals of :func:`csv_columns`, with the
    attacker axis of a SimulationResult (``p_a`` (T, N, 3), ``d_a`` and ``Omega_a`` (T, N),
    N = 1 for a file with ``x_a``)."""
    from quadguard.errors import QuadguardError

    run_dir = Path(run_dir)
    csv = run_dir / "trajectory.csv"
    if not csv.is_file():
        raise QuadguardError(f"{run_dir} holds no trajectory.csv; give a folder written by 'quadguard run --out DIR'")
    try:
        data = np.genfromtxt(csv, delimiter=",", names=True)
    except ValueError as exc:
        raise QuadguardError(f"{csv} is not a quadguard trajectory ({exc}); rerun 'quadguard run'") from None
    names = data.dtype.names or ()
    n = 1
    if "x_a" not in names:
        while f"x_a{n + 1}" in names:
            n += 1
    columns = csv_columns(n)
    missing = [c for c, *_ in columns if c not in names]
    if missing or data.size < 2:
        raise QuadguardError(f"{csv} lacks the columns {missing} or has under two rows; rerun 'quadguard run'")
    rows = data.size
    signals: dict[str, np.ndarray] = {}
    for col, key, attacker, comp in columns:
        if key == "t":
            continue
        shape: tuple[int, ...] = (rows,) + ((n,) if attacker is not None else ()) + ((3,) if comp is not None else ())
        arr = signals.setdefault(key, np.zeros(shape))
        index = (slice(None),) + ((attacker,) if attacker is not None else ()) + ((comp,) if comp is not None else ())
        arr[index] = np.asarray(data[col], dtype=float)
    try:
        name = json.loads((run_dir / "summary.json").read_text())["scenario"]
    except (OSError, ValueError, KeyError):
        name = run_dir.name
    return name, np.asarray(data["t"], dtype=float), signals
