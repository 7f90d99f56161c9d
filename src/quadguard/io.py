"""Writing a run to disk: ``summary.json`` and ``trajectory.csv``."""

from __future__ import annotations

import json
import math
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from quadguard.simulate import SimulationResult

#: trajectory.csv columns: (column name, signal, component or None)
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


def trajectory_table(result: SimulationResult) -> tuple[list[str], np.ndarray]:
    """Header and rows of trajectory.csv."""
    cols, names = [], []
    for name, key, comp in CSV_COLUMNS:
        arr = result.t if key == "t" else result.signals[key]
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
    summary.json), the saved times and the signals of :data:`CSV_COLUMNS`."""
    from quadguard.errors import QuadguardError

    run_dir = Path(run_dir)
    csv = run_dir / "trajectory.csv"
    if not csv.is_file():
        raise QuadguardError(f"{run_dir} holds no trajectory.csv; give a folder written by 'quadguard run --out DIR'")
    try:
        data = np.genfromtxt(csv, delimiter=",", names=True)
    except ValueError as exc:
        raise QuadguardError(f"{csv} is not a quadguard trajectory ({exc}); rerun 'quadguard run'") from None
    missing = [c for c, _, _ in CSV_COLUMNS if c not in (data.dtype.names or ())]
    if missing or data.size < 2:
        raise QuadguardError(f"{csv} lacks the columns {missing} or has under two rows; rerun 'quadguard run'")
    signals: dict[str, np.ndarray] = {}
    for col, key, comp in CSV_COLUMNS:
        if key == "t":
            continue
        if comp is None:
            signals[key] = np.asarray(data[col], dtype=float)
        else:
            signals.setdefault(key, np.zeros((data.size, 3)))[:, comp] = data[col]
    try:
        name = json.loads((run_dir / "summary.json").read_text())["scenario"]
    except (OSError, ValueError, KeyError):
        name = run_dir.name
    return name, np.asarray(data["t"], dtype=float), signals
