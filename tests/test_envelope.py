"""``quadguard envelope``: axes are parsed and checked on one line, every cell is a
sweep with the cell's values fixed, and the envelope's rates are those sweeps' rates."""

from __future__ import annotations

import json

import pytest

from quadguard import cli, scenarios
from quadguard.scenario.file import dump_scenario
from quadguard.study.envelope import EnvelopeError, parse_axis


def test_axes_are_parsed_and_bad_ones_refused(tmp_path, capsys):
    assert parse_axis("sensing.sigma_p_a=0, 0.01,0.05") == ("sensing.sigma_p_a", [0.0, 0.01, 0.05])
    for bad in ("sensing.sigma_p_a", "x=", "x=a,b", "x=1,1", "x=1,nan"):
        with pytest.raises(EnvelopeError):
            parse_axis(bad)
    rc = cli.main(["envelope", "--x", "nope", "--out", str(tmp_path / "e")])
    assert rc == 2 and "\n" not in capsys.readouterr().err.strip()
    # a path the scenario does not have is refused before anything runs
    rc = cli.main(["envelope", "--x", "plant.wings=1,2", "--n", "2", "--duration", "0.1", "--out", str(tmp_path / "e")])
    assert rc == 2 and "wings" in capsys.readouterr().err
    # a path into an optional table the scenario lacks says which table to add
    rc = cli.main(["envelope", "--x", "sensing.sigma_p_a=0,0.01", "--n", "2", "--out", str(tmp_path / "e")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "\n" not in err and "[sensing], with [control] rate_hz" in err


@pytest.mark.slow
def test_each_cell_is_a_sweep_with_its_values_fixed(tmp_path, capsys):
    text = dump_scenario(scenarios.paper(duration=0.2)).replace(
        "[solver]", "[control]\nrate_hz = 100.0\n\n[sensing]\nsigma_p = 0.0\n\n[solver]"
    )
    path = tmp_path / "s.toml"
    path.write_text(text)
    out = tmp_path / "env"
    rc = cli.main(["envelope", "--scenario", str(path), "--n", "2", "--x", "sensing.sigma_p=0,0.01", "--out", str(out), "--quiet"])
    capsys.readouterr()
    assert rc == 0
    env = json.loads((out / "envelope.json").read_text())
    assert [c["values"] for c in env["cells"]] == [[0.0], [0.01]]
    assert env["compilations"] == 1  # the cells differ only in a drawn value: one program serves both
    for c in env["cells"]:
        cell = out / "cells" / "_".join(map(str, c["index"]))
        report = json.loads((cell / "report.json").read_text())
        assert c["safety"] == report["rates"]["safety"]
        runs = (cell / "runs.csv").read_text().splitlines()
        assert len(runs) == 3 and runs[0].startswith('"run","sensing.sigma_p"')
        assert all(abs(float(r.split(",")[1]) - c["values"][0]) < 1e-12 for r in runs[1:])
    assert (out / "envelope_safety.png").stat().st_size > 0
    assert "| sensing.sigma_p |" in (out / "envelope.md").read_text()
