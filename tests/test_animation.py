"""The animation and the interactive view write real files: frames counted, sizes sane."""

import json
import subprocess
import sys

import numpy as np
import pytest

from quadguard import io
from quadguard.errors import QuadguardError
from quadguard.plots.animation import animate, animate_run_dir


@pytest.fixture(scope="module")
def short_run(paper_short_run):
    return paper_short_run


def test_mp4_has_one_frame_per_step_of_the_requested_rate(short_run, tmp_path):
    imageio_ffmpeg = pytest.importorskip("imageio_ffmpeg")
    out = animate(short_run, tmp_path / "flight.mp4", fps=10, speed=1.0)
    assert out.suffix == ".mp4"
    frames, seconds = imageio_ffmpeg.count_frames_and_secs(str(out))
    assert frames == int(np.ceil(2.0 * 10)) + 1
    assert seconds == pytest.approx(frames / 10, abs=0.15)
    assert 5_000 < out.stat().st_size < 5_000_000
    with open(out, "rb") as fh:
        assert fh.read(12)[4:8] == b"ftyp"  # an ISO media file


def test_gif_fallback_and_speed(short_run, tmp_path):
    out = animate(short_run, tmp_path / "flight.gif", fps=5, speed=2.0)
    from PIL import Image

    with Image.open(out) as im:
        assert im.n_frames == int(np.ceil(2.0 / 2.0 * 5)) + 1
        assert im.size[0] > 400 and im.size[0] % 2 == 0 and im.size[1] % 2 == 0


def test_run_dir_round_trip_and_bad_input(short_run, tmp_path):
    io.write_trajectory_csv(tmp_path / "trajectory.csv", short_run)
    io.write_json(tmp_path / "summary.json", {"scenario": "paper"})
    header = (tmp_path / "trajectory.csv").read_text().splitlines()[0].split(",")
    assert header == [c for c, _, _ in io.CSV_COLUMNS]  # one attacker: x_a, ..., d_a, Omega_a as ever
    name, t, S = io.read_trajectory_csv(tmp_path)
    assert name == "paper" and t.size == short_run.t.size
    np.testing.assert_allclose(S["p"], short_run.signals["p"], rtol=1e-9, atol=1e-12)
    # read back with the attacker axis of a SimulationResult: (T, 1, 3) and (T, 1)
    assert S["p_a"].shape == (t.size, 1, 3) and S["d_a"].shape == S["Omega_a"].shape == (t.size, 1)
    np.testing.assert_allclose(S["p_a"], short_run.signals["p_a"], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(S["Omega_a"], short_run.signals["Omega_a"], rtol=1e-9)
    out = animate_run_dir(tmp_path, tmp_path / "again.gif", fps=2)
    assert out.exists()
    with pytest.raises(QuadguardError, match="holds no trajectory.csv"):
        animate_run_dir(tmp_path / "nothing")
    with pytest.raises(QuadguardError, match=".mp4 or .gif"):
        animate(short_run, tmp_path / "flight.avi")


def test_html_is_self_contained_with_a_slider(short_run, tmp_path):
    pytest.importorskip("plotly")
    from quadguard.plots.html import write_html

    out = write_html("paper", short_run.t, short_run.signals, tmp_path / "flight.html", frames=20)
    text = out.read_text()
    assert "<html>" in text and "sliders" in text and "Omega_a ball" in text
    assert "cdn.plot.ly" not in text.split("<body>")[0]  # plotly.js is embedded, not fetched
    assert out.stat().st_size > 1_000_000


def test_cli_animate_refuses_a_folder_without_a_run(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "quadguard.cli", "animate", str(tmp_path)], capture_output=True, text=True
    )
    assert proc.returncode == 2
    assert proc.stderr.strip().count("\n") == 0 and "trajectory.csv" in proc.stderr
