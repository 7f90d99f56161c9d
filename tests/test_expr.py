"""The expression compiler of scenario files (quadguard.scenario.expr): what it accepts
agrees with plain NumPy, what it rejects ends in an ExpressionError (never another
exception), and nothing from the text is executed."""

from __future__ import annotations

import builtins
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import quadguard  # noqa: F401  (float64)
from quadguard.errors import ScenarioError
from quadguard.scenario.expr import (
    MAX_LENGTH,
    MAX_NESTING,
    Expression,
    ExpressionAttackerLaw,
    ExpressionError,
    compile_expression,
    compile_vector,
    expression_params,
    parse,
    with_params,
)

VARS = ("x", "y")

# --- random valid expressions, with a NumPy twin -------------------------------------

_numbers = st.floats(min_value=-5.0, max_value=5.0, allow_nan=False, allow_infinity=False).map(
    lambda v: round(v, 3)
)


def _leaf():
    num = _numbers.map(lambda v: (f"({v!r})", lambda x, y, v=v: np.float64(v)))
    var = st.sampled_from(
        [("x", lambda x, y: x), ("y", lambda x, y: y), ("pi", lambda x, y: np.pi), ("k", lambda x, y: 0.7)]
    )
    return num | var


# bounded unary functions keep every random expression finite on the sample box
_UNARY = [
    ("sin({})", np.sin),
    ("cos({})", np.cos),
    ("tanh({})", np.tanh),
    ("atan({})", np.arctan),
    ("exp(-({})**2)", lambda a: np.exp(-(a**2))),
    ("sqrt(1 + ({})**2)", lambda a: np.sqrt(1 + a**2)),
    ("log(1 + ({})**2)", lambda a: np.log(1 + a**2)),
    ("abs({})", np.abs),
    ("-({})", lambda a: -a),
    ("tanh({})**3", lambda a: np.tanh(a) ** 3),
]
_BINARY = [
    ("({}) + ({})", lambda a, b: a + b),
    ("({}) - ({})", lambda a, b: a - b),
    ("({}) * ({})", lambda a, b: a * b),
    ("({}) / (2 + sin({}))", lambda a, b: a / (2 + np.sin(b))),
    ("min({}, {})", np.minimum),
    ("max({}, {})", np.maximum),
    ("hypot({}, {})", np.hypot),
    ("atan2({}, {})", np.arctan2),
]


def _extend(children):
    unary = st.tuples(st.sampled_from(_UNARY), children).map(
        lambda t: (t[0][0].format(t[1][0]), lambda x, y, f=t[0][1], g=t[1][1]: f(g(x, y)))
    )
    binary = st.tuples(st.sampled_from(_BINARY), children, children).map(
        lambda t: (
            t[0][0].format(t[1][0], t[2][0]),
            lambda x, y, f=t[0][1], a=t[1][1], b=t[2][1]: f(a(x, y), b(x, y)),
        )
    )
    return unary | binary


valid_expressions = st.recursive(_leaf(), _extend, max_leaves=12)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(valid_expressions, st.lists(st.tuples(_numbers, _numbers), min_size=1, max_size=5))
def test_random_valid_expressions_agree_with_numpy(expr, points):
    text, reference = expr
    try:
        f = compile_expression(text, VARS, {"k": 0.7})
    except ExpressionError as exc:
        # the only legitimate refusal of a valid-by-construction expression is a
        # resource limit (nesting, depth) of the random text
        assert "nested" in str(exc) or "parts" in str(exc) or "characters" in str(exc), str(exc)
        return
    xs = np.array([p[0] for p in points])
    ys = np.array([p[1] for p in points])
    got = np.asarray(f(jnp.asarray(xs), jnp.asarray(ys)))
    with np.errstate(all="ignore"):
        want = np.broadcast_to(np.asarray(reference(xs, ys), dtype=np.float64), xs.shape)
    assert got.shape == xs.shape
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9, err_msg=text)


_FORBIDDEN = [
    "__import__('os')",
    "__import__('os').system('true')",
    "x.real",
    "x.__class__",
    "x[0]",
    "lambda: 1",
    "[i for i in (1, 2)]",
    "{i for i in (1, 2)}",
    "(i for i in (1, 2))",
    "unknown",
    "open('f')",
    "eval('1')",
    "x if y else 1",
    "x < y",
    "x and y",
    "not x",
    "~x",
    "x // y",
    "x % y",
    "x @ y",
    "x ^ y",
    "'text'",
    "b'b'",
    "(x, y)",
    "[x]",
    "{}",
    "sin(x=1)",
    "sin(*x)",
    "x ** 100",
    "(y := 1)",
    "True",
    "None",
    "1j",
    "1e999",
    "f'{x}'",
    "sin",
    "s",
]


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(valid_expressions, st.sampled_from(_FORBIDDEN), st.sampled_from(["({}) + {}", "{} * ({})", "sin({1}) - ({0})"]))
def test_random_invalid_expressions_are_rejected(expr, bad, template):
    text = template.format(expr[0], bad)
    with pytest.raises(ExpressionError) as info:
        compile_expression(text, VARS, {"k": 0.7}, field="mission.v_d")
    msg = str(info.value)
    assert msg.startswith("field mission.v_d: ") and "; allowed: " in msg
    assert "\n" not in msg


@settings(max_examples=300, deadline=None)
@given(st.text(alphabet="xy0123456789.+-*/()eE_ ,sincoabqrtlmp[]'\"=<>:!@%^&|~lambdaimportfor", max_size=60))
def test_random_text_never_crashes(text):
    try:
        f = compile_expression(text, VARS)
    except ExpressionError as exc:
        assert "; allowed: " in str(exc)
    else:
        assert isinstance(f, Expression)


@pytest.mark.parametrize(
    "text, fragment",
    [
        ("__import__('os')", "function '__import__' is not allowed"),
        ("x.real", "attribute access"),
        ("lambda: 1", "lambdas not allowed"),
        ("[i for i in x]", "comprehensions not allowed"),
        ("x + z", "name 'z' is not allowed"),
        ("x ** 1e6", "exponent 1e+06 is too large"),
        ("10 ** 400", "exponent 400 is too large"),
        ("(" * (MAX_NESTING + 1) + "x" + ")" * (MAX_NESTING + 1), "brackets nested"),
        ("(" * 400 + "x" + ")" * 400, "brackets nested"),
        ("x" + "+x" * 150, "nested more than"),
        ("-" * 500 + "x", "nested more than"),
        ("x" * (MAX_LENGTH + 1), "characters long"),
        ("1e999", "not finite"),
        ("1/0", "division by zero"),
        ("log(0)", "evaluates to -inf"),
        ("exp(800)", "evaluates to inf"),
        ("x +", "syntax error"),
        ("", "empty"),
        ("sin(x, y)", "takes 1 argument"),
        ("x^2", "power is **"),
        ("π", "not allowed"),
    ],
)
def test_rejections_name_position_and_allowed(text, fragment):
    with pytest.raises(ExpressionError) as info:
        compile_expression(text, VARS, field="plant.N1[0]")
    msg = str(info.value)
    assert fragment in msg, msg
    assert msg.startswith("field plant.N1[0]: ")
    assert "; allowed: " in msg
    assert isinstance(info.value, ScenarioError)


def test_error_names_column():
    with pytest.raises(ExpressionError, match=r"in '2\*x \+ zz' at column 7: name 'zz'"):
        compile_expression("2*x + zz", VARS)


def test_nothing_is_executed(tmp_path, monkeypatch):
    marker = tmp_path / "pwned"
    with pytest.raises(ExpressionError):
        compile_expression(f"__import__('os').system('touch {marker}')", VARS)
    assert not marker.exists()

    # the compiler itself never calls eval or exec
    def refuse(*args, **kwargs):
        raise AssertionError("eval/exec called")

    monkeypatch.setattr(builtins, "eval", refuse)
    monkeypatch.setattr(builtins, "exec", refuse)
    f = compile_expression("2*sin(x) + y**2", VARS)
    assert float(f(1.0, 2.0)) == pytest.approx(2 * math.sin(1.0) + 4.0)


def test_gradient_matches_finite_differences():
    f = compile_expression("7.1*exp(-0.13*x) - 4.5/y + 1 + 0.25*x*y**2 + tanh(x - y)", VARS)
    x0, y0 = 1.3, 2.7
    g = jax.grad(f, argnums=(0, 1))(x0, y0)
    h = 1e-6
    fd_x = (f(x0 + h, y0) - f(x0 - h, y0)) / (2 * h)
    fd_y = (f(x0, y0 + h) - f(x0, y0 - h)) / (2 * h)
    np.testing.assert_allclose([g[0], g[1]], [fd_x, fd_y], rtol=1e-7)
    assert np.all(np.isfinite(np.asarray(jax.hessian(f)(x0, y0))))


def test_integer_powers_are_exact_and_differentiable_at_negative_base():
    f = compile_expression("x**3 - x**-2 + x**0", VARS[:1])
    assert float(f(-2.0)) == -8.0 - 0.25 + 1.0
    assert float(jax.grad(f)(-2.0)) == pytest.approx(3 * 4.0 - 2 * 0.125)


def test_broadcasting_and_constants():
    zero = compile_expression("0", ("t",))
    assert zero(jnp.zeros(5)).shape == (5,)
    assert float(compile_expression("pi + e", ())()) == pytest.approx(math.pi + math.e)
    v = compile_vector(["x", "2*x", "0"], ("x",))
    assert v(jnp.arange(4.0)).shape == (4, 3)
    np.testing.assert_array_equal(np.asarray(v(1.5)), [1.5, 3.0, 0.0])


def test_expression_is_a_pytree_of_its_params():
    f = compile_expression("a*sin(w*t)", ("t",), {"a": 2.0, "w": 0.5, "unused": 1.0})
    assert sorted(f.params) == ["a", "w"]
    leaves = jax.tree_util.tree_leaves(f)
    assert len(leaves) == 2
    # vmap over a batch of amplitudes: the params are ordinary leaves
    batch = eqx.tree_at(
        lambda e: (e.params["a"], e.params["w"]), f, (jnp.array([1.0, 2.0, 3.0]), jnp.full(3, 0.5))
    )
    out = eqx.filter_vmap(lambda e: e(1.0))(batch)
    np.testing.assert_allclose(np.asarray(out), np.array([1.0, 2.0, 3.0]) * np.sin(0.5))
    # jit works with the module as an argument
    assert float(eqx.filter_jit(lambda e, t: e(t))(f, 1.0)) == pytest.approx(2 * np.sin(0.5))


def test_with_params_and_expression_params():
    law = ExpressionAttackerLaw(compile_vector(["-k*Z_x/d_a", "-k*Z_y/d_a", "-k*Z_z/d_a"], ("Z_x", "Z_y", "Z_z", "d_a"), {"k": 1.0}))
    tree = {"law": law, "other": compile_expression("k + 1", ("t",), {"k": 1.0})}
    assert float(expression_params(tree)["k"]) == 1.0
    fast = with_params(tree, {"k": 3.0})
    np.testing.assert_allclose(np.asarray(fast["law"](jnp.array([3.0, 0.0, 4.0]))), [-1.8, 0.0, -2.4])
    assert float(fast["other"](0.0)) == 4.0
    with pytest.raises(ScenarioError, match="no expression uses the parameter"):
        with_params(tree, {"kk": 1.0})


def test_parse_returns_used_params():
    tree, used = parse("a*x + b", ("x",), {"a": 1.0, "b": 2.0, "c": 3.0})
    assert used == {"a", "b"}
    assert tree[0] == "bin"
