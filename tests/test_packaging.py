"""The wheel is complete: built with ``python -m build``, installed into a fresh virtual
environment, its ``quadguard run`` works. The fresh environment borrows the
dependencies already installed here (one .pth line) instead of downloading them; the
quadguard it runs is the wheel's (checked)."""

import subprocess
import sys
import sysconfig
import venv
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_licence_is_apache_and_declared():
    text = (ROOT / "LICENSE").read_text()
    assert "Apache License" in text and "Version 2.0" in text
    assert 'license = "Apache-2.0"' in (ROOT / "pyproject.toml").read_text()


@pytest.mark.slow
def test_wheel_installs_and_runs_in_a_fresh_venv(tmp_path):
    pytest.importorskip("build")
    dist = tmp_path / "dist"
    subprocess.run([sys.executable, "-m", "build", "--wheel", "--outdir", str(dist), str(ROOT)],
                   check=True, capture_output=True, text=True)
    (wheel,) = dist.glob("quadguard-*.whl")
    env_dir = tmp_path / "fresh"
    venv.EnvBuilder(with_pip=True).create(env_dir)
    py = env_dir / "bin" / "python"
    site = subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                          check=True, capture_output=True, text=True).stdout.strip()
    Path(site, "borrowed-deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    subprocess.run([str(py), "-m", "pip", "install", "--quiet", "--no-deps", str(wheel)], check=True)
    where = subprocess.run([str(py), "-c", "import quadguard, quadguard.study.sweep.store; print(quadguard.__file__)"],
                           check=True, capture_output=True, text=True).stdout
    assert str(env_dir) in where, where
    out = tmp_path / "run"
    proc = subprocess.run([str(env_dir / "bin" / "quadguard"), "run", "--scenario", "paper", "--duration", "1",
                           "--no-figures", "--out", str(out)], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert (out / "summary.json").exists()
    meta = subprocess.run([str(py), "-c", "import importlib.metadata as m; print(m.metadata('quadguard')['License-Expression'])"],
                          capture_output=True, text=True).stdout
    assert "Apache-2.0" in meta
