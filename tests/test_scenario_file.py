"""Scenario files (quadguard.scenario.file): the paper scenario round-trips through
its file form exactly, and every malformed, out-of-range, infeasible or hostile file
ends with exit code 2 and one clear line, with nothing from it executed."""

from __future__ import annotations

import re
import warnings
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import quadguard  # noqa: F401
from quadguard import cli, scenarios
from quadguard.errors import InfeasibleScenarioError, ScenarioError
from quadguard.scenario.expr import compile_expression, compile_vector, with_params
from quadguard.scenario.file import (
    ScenarioWarning,
    build_scenario,
    dump_scenario,
    load_scenario,
    load_scenario_file,
)

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


@pytest.fixture(scope="module")
def paper_text() -> str:
    return dump_scenario(scenarios.paper())


@pytest.fixture(scope="module")
def paper_from_file():
    return load_scenario(EXAMPLES / "paper.toml")


def _write(tmp_path: Path, text: str, name: str = "bad.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def _edit(text: str, old: str, new: str) -> str:
    """Replace one whole line (or fragment) that must be present exactly once."""
    assert text.count(old) == 1, old
    return text.replace(old, new)


def _check_rc(capsys, path: Path) -> tuple[int, str]:
    rc = cli.main(["scenario", "check", str(path)])
    err = capsys.readouterr().err
    return rc, err


# --- the paper scenario as a file ---------------------------------------------------


def test_examples_paper_is_the_builtin_text(paper_text):
    assert (EXAMPLES / "paper.toml").read_text() == paper_text


def test_dump_load_round_trip_is_exact(tmp_path, paper_text):
    sc = load_scenario(_write(tmp_path, paper_text, "paper.toml"))
    assert dump_scenario(sc) == paper_text
    # and once more through the file-built scenario, for the new examples too
    for path in sorted(EXAMPLES.glob("*.toml")):
        text = dump_scenario(load_scenario(path))
        again = dump_scenario(load_scenario(_write(tmp_path, text, path.name)))
        assert again == text, path.name


def _arrays(sc):
    """Every array leaf of a scenario outside its functions."""
    parts = (
        sc.mission.eps,
        sc.plant.m,
        sc.plant.J,
        sc.plant.g,
        sc.attacker.p_a0,
        sc.design,
        sc.initial,
        sc.obstacles,
    )
    return jax.tree_util.tree_leaves(eqx.filter(parts, eqx.is_array), is_leaf=lambda x: x is None)


def test_file_scenario_equals_builtin(paper_from_file):
    built = scenarios.paper()
    f = paper_from_file
    assert f.name == built.name and f.duration == built.duration and f.description == built.description
    assert f.solver == built.solver
    assert (f.initial.sdot0, f.initial.W_hat0) == (built.initial.sdot0, built.initial.W_hat0)
    a, b = _arrays(f), _arrays(built)
    assert len(a) == len(b) and len(a) > 20
    for x, y in zip(a, b):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))

    rng = np.random.default_rng(0)
    s = jnp.asarray(rng.uniform(0.0, 40.0, 64))
    d_a = jnp.asarray(rng.uniform(0.3, 20.0, 64))
    t = jnp.asarray(rng.uniform(0.0, 30.0, 64))
    Z = jnp.asarray(rng.normal(size=(64, 3)) * 5)
    pairs = [
        (f.mission.p_d, built.mission.p_d, (s, d_a)),
        (f.mission.v_d, built.mission.v_d, (s, d_a)),
        (f.mission.Omega_a, built.mission.Omega_a, (s,)),
        (f.mission.Omega_H, built.mission.Omega_H, (s, d_a)),
        (f.mission.psi_d, built.mission.psi_d, (t,)),
        (f.plant.N1, built.plant.N1, (t,)),
        (f.plant.N2, built.plant.N2, (t,)),
        (f.attacker.law, built.attacker.law, (Z,)),
    ]
    for fa, fb, args in pairs:
        va = jax.vmap(fa)(*args)
        vb = jax.vmap(fb)(*args)
        np.testing.assert_allclose(np.asarray(va), np.asarray(vb), rtol=1e-14, atol=1e-15)
        ga = jax.vmap(jax.jacfwd(fa, argnums=tuple(range(len(args)))))(*args)
        gb = jax.vmap(jax.jacfwd(fb, argnums=tuple(range(len(args)))))(*args)
        for x, y in zip(jax.tree_util.tree_leaves(ga), jax.tree_util.tree_leaves(gb)):
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-13, atol=1e-14)


def test_show_paper_prints_the_file(capsys, paper_text):
    assert cli.main(["scenario", "show", "paper"]) == 0
    assert capsys.readouterr().out == paper_text


def test_show_file_normalises(capsys):
    assert cli.main(["scenario", "show", str(EXAMPLES / "helix.toml")]) == 0
    out = capsys.readouterr().out
    assert 'name = "helix"' in out and "[params]" in out


def test_check_prints_feasibility_figures(capsys):
    assert cli.main(["scenario", "check", str(EXAMPLES / "paper.toml")]) == 0
    out = capsys.readouterr().out
    assert "d_a = 10.1 m > Omega_a = 1 m" in out
    assert "Assumption 2.1" in out and out.rstrip().endswith("valid")


def test_python_callables_are_accepted(paper_from_file):
    """The same scenario with plain JAX functions in place of the expressions."""
    sc = eqx.tree_at(
        lambda s: (s.mission.Omega_a, s.mission.v_d),
        paper_from_file,
        (lambda s: 2.0 - jnp.exp(-0.1 * s), lambda s, d_a: 1.5 - jnp.exp(-0.5 * s) + 2.0 / d_a),
    )
    f1, f2 = quadguard.feasibility(sc), quadguard.feasibility(paper_from_file)
    assert f1 == f2
    with pytest.raises(ScenarioError, match="cannot write mission.v_d as a scenario file: it is a Python function"):
        dump_scenario(sc)


def test_params_are_sweepable_leaves(tmp_path):
    sc = load_scenario(EXAMPLES / "helix.toml")
    wide = with_params(sc, {"R": 4.0})
    p0 = np.asarray(sc.mission.p_d(0.0, 10.0))
    p1 = np.asarray(wide.mission.p_d(0.0, 10.0))
    assert p1[0] == pytest.approx(p0[0] + 1.0)
    assert "R = 4.0" in dump_scenario(wide)


def test_sweep_table_is_returned_flat(tmp_path, paper_text):
    text = paper_text + '\n[sweep]\n"plant.m" = "uniform(3.5, 4.5)"\ndesign.position.K_e = "choice(0.3, 0.4)"\n'
    loaded = load_scenario_file(_write(tmp_path, text))
    assert loaded.sweep == {"plant.m": "uniform(3.5, 4.5)", "design.position.K_e": "choice(0.3, 0.4)"}
    assert load_scenario_file(EXAMPLES / "paper.toml").sweep is None
    # dump writes the table back, and show prints it
    again = load_scenario_file(_write(tmp_path, dump_scenario(loaded.scenario, loaded.sweep), "again.toml"))
    assert again.sweep == loaded.sweep


def test_default_name_is_a_valid_name(tmp_path, paper_text):
    path = _write(tmp_path, _edit(paper_text, 'name = "paper"\n', ""), "my run (2).toml")
    sc = load_scenario(path)
    assert sc.name == "my_run__2_"
    assert load_scenario(_write(tmp_path, dump_scenario(sc), "x.toml")).name == sc.name


def test_numbers_are_constant_expressions(tmp_path, paper_text):
    text = _edit(paper_text, 'psi_d = "0"', "psi_d = 0.25")
    text = _edit(text, 'N2 = ["0.02*cos(0.1*t)", "0.02*cos(0.2*t)", "0.15*cos(0.2*t)"]', "N2 = [0, 0.5, -1]")
    sc = load_scenario(_write(tmp_path, text))
    assert float(sc.mission.psi_d(3.0)) == 0.25
    np.testing.assert_array_equal(np.asarray(sc.plant.N2(1.0)), [0.0, 0.5, -1.0])
    assert 'psi_d = "0.25"' in dump_scenario(sc)


def test_build_scenario_from_dict(paper_text):
    import tomllib

    sc, sweep = build_scenario(tomllib.loads(paper_text), "<dict>")
    assert sc.name == "paper" and sweep is None


def test_scenarios_load_resolves_files():
    sc = scenarios.load(str(EXAMPLES / "corridor.toml"), duration=2.0)
    assert sc.name == "corridor" and sc.duration == 2.0


# --- bad files: exit 2 and one line ------------------------------------------------------


BAD_EDITS = [
    # (id, old, new, fragments the message must contain)
    ("import", 'psi_d = "0"', "psi_d = \"__import__('os')\"", ["field mission.psi_d", "function '__import__' is not allowed"]),
    (
        "import-system",
        'psi_d = "0"',
        "psi_d = \"__import__('os').system('touch PWNED')\"",
        ["field mission.psi_d", "attribute access"],
    ),
    ("attribute", 'v_d = "1.5 - exp(-0.5*s) + 2.0/d_a"', 'v_d = "s.real"', ["field mission.v_d", "attribute access"]),
    ("lambda", 'Omega_a = "2.0 - exp(-0.1*s)"', 'Omega_a = "(lambda: 1)()"', ["field mission.Omega_a", "not allowed"]),
    (
        "comprehension",
        'Omega_a = "2.0 - exp(-0.1*s)"',
        'Omega_a = "sum([s for s in (1, 2)])"',
        ["field mission.Omega_a", "not allowed"],
    ),
    ("name", 'Omega_a = "2.0 - exp(-0.1*s)"', 'Omega_a = "2.0 - exp(-0.1*d_a)"', ["field mission.Omega_a", "name 'd_a' is not allowed", "allowed: variables s"]),
    ("time-in-path", '"0.25*s + 0.85/d_a + 0.6"', '"0.25*t + 0.85/d_a + 0.6"', ["field mission.p_d[0]", "name 't'"]),
    ("exponent", 'v_d = "1.5 - exp(-0.5*s) + 2.0/d_a"', 'v_d = "s**99999999"', ["field mission.v_d", "exponent", "too large"]),
    ("nesting", 'psi_d = "0"', 'psi_d = "' + "(" * 300 + "t" + ")" * 300 + '"', ["field mission.psi_d", "brackets nested"]),
    ("constant-inf", 'psi_d = "0"', 'psi_d = "exp(1000)"', ["field mission.psi_d", "evaluates to inf"]),
    ("missing-section", "[plant]  # the true vehicle; J, N1, N2 unknown to the controller\n", "[plant_notes]\n", ["unknown key 'plant_notes'", "did you mean 'plant'"]),
    ("wrong-type", "m = 4.0  # kg", 'm = "4"', ["field plant.m", "expected a number, got the string '4'", "> 0"]),
    ("wrong-type-bool", "eps = 0.05", "eps = true", ["field mission.eps", "expected a number, got the boolean true"]),
    ("wrong-type-expr", 'psi_d = "0"', "psi_d = true", ["field mission.psi_d", "expected a string, got the boolean true"]),
    ("wrong-type-expr-list", 'psi_d = "0"', 'psi_d = ["t"]', ["field mission.psi_d", "expected a string, got a list"]),
    ("wrong-length", "p_a0 = [1.0, -1.0, 10.0]", "p_a0 = [1.0, -1.0]", ["field attacker.p_a0", "a list of 3"]),
    ("typo", "K_e = 0.4", "K_ee = 0.4", ["field design.position.K_ee", "unknown key 'K_ee'", "did you mean 'K_e'"]),
    ("typo-case", "K_Theta = 0.95", "k_theta = 0.95", ["unknown key 'k_theta'", "did you mean 'K_Theta'"]),
    ("nan", "m = 4.0  # kg", "m = nan", ["field plant.m", "not a finite number"]),
    ("inf", "g = 9.81", "g = inf", ["field plant.g", "not a finite number"]),
    ("neg-inf-vector", "p_a0 = [1.0, -1.0, 10.0]", "p_a0 = [1.0, -inf, 10.0]", ["field attacker.p_a0[1]", "not a finite number"]),
    ("mass", "m = 4.0  # kg", "m = 0.0", ["field plant.m", "out of range (must be > 0"]),
    ("eps", "eps = 0.05", "eps = -0.05", ["field mission.eps", "out of range"]),
    ("gain", "K_v = 0.7", "K_v = 0", ["field design.position.K_v", "out of range"]),
    ("rate", "n_wa = 0.35", "n_wa = -1.0", ["field design.position.n_wa", "out of range"]),
    ("J-asym", "J = [[0.109, 0.0, 0.0]", "J = [[0.109, 0.01, 0.0]", ["field plant.J", "not symmetric"]),
    (
        "J-indefinite",
        "J = [[0.109, 0.0, 0.0], [0.0, 0.103, 0.0], [0.0, 0.0, 0.0625]]",
        "J = [[0.109, 0.0, 0.0], [0.0, -0.103, 0.0], [0.0, 0.0, 0.0625]]",
        ["field plant.J", "not positive definite"],
    ),
    ("rbf", "zeta = [2.0, 2.0, 2.0]", "zeta = [2.0, 2.0]", ["field design.rbf", "3 centres nu but 2 widths zeta"]),
    ("W_hat0", "# W_hat0 omitted: zeros", "W_hat0 = [[0.0, 0.0, 0.0]]", ["W_hat0 has 1 rows but there are 3 RBF centres"]),
    ("Theta0", "Theta0 = [0.0, 0.0, 0.5]", "Theta0 = [0.0, 1.6, 0.5]", ["field initial.Theta0", "pitch"]),
    ("solver", 'solver = "Tsit5"', 'solver = "Euler"', ["field solver.solver", "'Euler' is not a choice", "Tsit5"]),
    ("max_steps", "max_steps = 1000000", "max_steps = 1.5", ["field solver.max_steps", "expected an integer"]),
    ("horizon", "save_dt = 0.01", "save_dt = 1e-9", ["saved points"]),
    ("obstacle", "z_max = 3.0\n\n[[obstacles]]", "z_max = -20.0\n\n[[obstacles]]", ["field obstacles[0]", "z_min = -12 is not below z_max = -20"]),
    ("toml-syntax", "m = 4.0  # kg", "m = = 4.0", ["not valid TOML", "line"]),
    ("param-name", 'duration = 20.0  # horizon, s\n', 'duration = 20.0\n[params]\nsin = 1.0\n', ["field params", "taken by a function"]),
    ("param-nan", 'duration = 20.0  # horizon, s\n', 'duration = 20.0\n[params]\nk = nan\n', ["field params.k", "not a finite number"]),
    ("sweep-number", "max_steps = 1000000", 'max_steps = 1000000\n[sweep]\n"plant.m" = 4.0\n', ["field sweep", "not a string"]),
    ("name", 'name = "paper"', 'name = "../../etc"', ["field name", "characters outside"]),
    # t = 0: finite functions and feasibility
    ("nonfinite-at-0", 'Omega_a = "2.0 - exp(-0.1*s)"', 'Omega_a = "2.0 - log(s)"', ["field mission.Omega_a", "evaluates to", "at t = 0"]),
    ("derivative-at-0", 'Omega_a = "2.0 - exp(-0.1*s)"', 'Omega_a = "2.0 - sqrt(s)"', ["field mission.Omega_a", "derivative is not finite"]),
    ("safety", "p_a0 = [1.0, -1.0, 10.0]", "p_a0 = [0.3, 0.0, 0.0]", ["infeasible at t = 0", "d_a = 0.3 m must exceed Omega_a(s0) = 1 m"]),
    ("upper", 'Omega_H = "7.1*exp(-0.13*s) - 4.5/d_a + 1.0"', 'Omega_H = "2.0 + 0*d_a"', ["infeasible at t = 0", "must be below Omega_H"]),
    ("barrier", 'Omega_H = "7.1*exp(-0.13*s) - 4.5/d_a + 1.0"', 'Omega_H = "0.08 + 0*s*d_a"', ["infeasible at t = 0", "2 eps"]),
    ("lower", "p0 = [0.0, 0.0, 0.0]", "p0 = [0.7126, 0.7126, 2.6523]", ["infeasible at t = 0", "must exceed eps"]),
]


@pytest.mark.parametrize("case", BAD_EDITS, ids=[c[0] for c in BAD_EDITS])
def test_bad_file_exits_2_with_one_line(tmp_path, capsys, monkeypatch, paper_text, case):
    _, old, new, fragments = case
    monkeypatch.chdir(tmp_path)
    path = _write(tmp_path, _edit(paper_text, old, new))
    rc, err = _check_rc(capsys, path)
    assert rc == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    line = lines[0]
    assert line.startswith(f"quadguard: error: {path}: "), line
    for frag in fragments:
        assert frag in line, (frag, line)
    if "field " in line and "infeasible" not in line and "TOML" not in line:
        assert "; allowed: " in line, line
    assert "Traceback" not in err
    assert not (tmp_path / "PWNED").exists()


def test_run_with_bad_file_exits_2(tmp_path, capsys, paper_text):
    path = _write(tmp_path, _edit(paper_text, "K_e = 0.4", "K_ee = 0.4"))
    rc = cli.main(["run", "--scenario", str(path), "--out", str(tmp_path / "out"), "--no-figures"])
    err = capsys.readouterr().err
    assert rc == 2 and "did you mean 'K_e'" in err and len(err.strip().splitlines()) == 1


def test_missing_section_entirely(tmp_path, capsys, paper_text):
    start = paper_text.index("[attacker]")
    end = paper_text.index("[design]")
    path = _write(tmp_path, paper_text[:start] + paper_text[end:])
    rc, err = _check_rc(capsys, path)
    assert rc == 2
    assert "the scenario has no attacker; allowed: one [attacker] table, or an [[attackers]] list of them" in err


def test_missing_key(tmp_path, capsys, paper_text):
    path = _write(tmp_path, _edit(paper_text, "m = 4.0  # kg\n", ""))
    rc, err = _check_rc(capsys, path)
    assert rc == 2 and "field plant.m: missing required key 'm'; allowed: a finite number > 0" in err


@pytest.mark.parametrize(
    "content, fragment",
    [
        (b"\xff\xfe\x00garbage", "not UTF-8"),
        (b"a = " + b"[" * 5000 + b"]" * 5000, "not valid TOML"),
        (b"x = 1\n" * 200_000, "larger than"),
        (b"", "missing"),
        (b"[[mission]]\n", "expected a table"),
    ],
    ids=["binary", "deep-toml", "huge", "empty", "array-of-tables"],
)
def test_hostile_files(tmp_path, capsys, content, fragment):
    path = tmp_path / "hostile.toml"
    path.write_bytes(content)
    rc, err = _check_rc(capsys, path)
    assert rc == 2, err
    assert len(err.strip().splitlines()) == 1 and fragment in err, err


def test_unreadable_paths(tmp_path, capsys):
    rc, err = _check_rc(capsys, tmp_path / "nope.toml")
    assert rc == 2 and "no such scenario file" in err
    rc, err = _check_rc(capsys, tmp_path)
    assert rc == 2 and "is a folder" in err


def test_errors_are_scenario_errors(tmp_path, paper_text):
    with pytest.raises(InfeasibleScenarioError):
        load_scenario(_write(tmp_path, _edit(paper_text, "p_a0 = [1.0, -1.0, 10.0]", "p_a0 = [0.3, 0.0, 0.0]")))
    with pytest.raises(ScenarioError):
        load_scenario(_write(tmp_path, _edit(paper_text, "m = 4.0  # kg", "m = -1")))


def _collinear_text(paper_text: str, offset: float) -> str:
    """Attacker start on (or near) the line through p0 and p_d(s0, d_a0)."""
    # Omega_a, Omega_H and p_d independent of d_a, so the line is fixed: p_d(0) = (0.6, 0.6, 2.5)
    text = _edit(paper_text, '"0.25*s + 0.85/d_a + 0.6"', '"0.25*s + 0.6"')
    text = _edit(text, '"3.5*sin(0.2*s) + 0.85/d_a + 0.6"', '"3.5*sin(0.2*s) + 0.6"')
    text = _edit(text, '"-0.4*s + 1.15/d_a + 2.5"', '"-0.4*s + 2.5"')
    text = _edit(text, 'Omega_H = "7.1*exp(-0.13*s) - 4.5/d_a + 1.0"', 'Omega_H = "7.1*exp(-0.13*s) + 1.0"')
    # p0 = 0, so the attacker at -k p_d(0) (+ a sideways offset) is behind the vehicle
    return _edit(text, "p_a0 = [1.0, -1.0, 10.0]", f"p_a0 = [{-1.2 + offset}, {-1.2 - offset}, -5.0]")


def test_avoidability_fails_when_collinear(tmp_path, capsys, paper_text):
    rc, err = _check_rc(capsys, _write(tmp_path, _collinear_text(paper_text, 0.0)))
    assert rc == 2 and "Assumption 2.1 fails at t = 0" in err, err


def test_avoidability_warns_when_nearly_collinear(tmp_path, capsys, paper_text):
    path = _write(tmp_path, _collinear_text(paper_text, 0.1))
    rc = cli.main(["scenario", "check", str(path)])
    out = capsys.readouterr().out
    assert rc == 0 and "warning: Assumption 2.1 nearly fails" in out and "nearly fails" in out
    with pytest.warns(ScenarioWarning, match="nearly fails"):
        load_scenario(path)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        load_scenario(EXAMPLES / "paper.toml")  # no warning for the paper


def test_error_line_shape_is_documented_format(tmp_path, paper_text):
    path = _write(tmp_path, _edit(paper_text, 'psi_d = "0"', 'psi_d = "0.1*t + q"'))
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    assert re.fullmatch(
        rf"{re.escape(str(path))}: field mission\.psi_d: in '0\.1\*t \+ q' at column 9: name 'q' is not allowed here; "
        r"allowed: variables t; constants pi, e",
        str(info.value),
    ), str(info.value)


def test_dump_refuses_batched_and_python_functions():
    sc = scenarios.paper()
    batched = eqx.tree_at(lambda s: s.plant.m, sc, jnp.array([4.0, 5.0]))
    with pytest.raises(ScenarioError, match="batched"):
        dump_scenario(batched)
    odd = eqx.tree_at(lambda s: s.mission.psi_d, sc, lambda t: 0.0 * t)
    with pytest.raises(ScenarioError, match="mission.psi_d"):
        dump_scenario(odd)


def test_dump_strings_are_escaped(tmp_path, paper_text):
    import dataclasses

    sc = dataclasses.replace(load_scenario(EXAMPLES / "paper.toml"), description='a "quoted"\\ line\nand tab\t\x01')
    text = dump_scenario(sc)
    back = load_scenario(_write(tmp_path, text))
    assert back.description == sc.description


def test_expressions_with_params_in_python():
    """The Python API builds the same functions the file does."""
    v = compile_vector(["R*cos(w*s)", "R*sin(w*s)", "-c*s"], ("s", "d_a"), {"R": 3.0, "w": 0.2, "c": 0.1})
    np.testing.assert_allclose(np.asarray(v(5.0, 1.0)), [3 * np.cos(1.0), 3 * np.sin(1.0), -0.5])
    e = compile_expression("2 - exp(-0.1*s)", ("s",))
    assert float(jax.grad(e)(0.0)) == pytest.approx(0.1)
