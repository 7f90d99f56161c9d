"""A small, safe math language for scenario files, compiled to JAX functions.

A scenario file gives the path ``p_d(s, d_a)``, the constraint functions, the
attacker law and the disturbances as expression text such as
``"7.1*exp(-0.13*s) - 4.5/d_a + 1"``. This module turns such text into a JAX
function, so every derivative the controller needs (``jax.grad``, ``jax.jacfwd``)
still comes from automatic differentiation.

Nothing from the text is ever executed. The text is parsed with
``ast.parse(text, mode="eval")`` and every node is checked against a strict
whitelist; the checked tree is translated into nested tuples that a small
interpreter walks with ``jax.numpy`` operations. There is no ``eval``, ``exec`` or
``compile`` of user text.

The language:

* numbers (finite; ``1``, ``0.25``, ``1e-3``),
* ``+ - * / **``, unary ``-`` and ``+``, parentheses,
* the variables the field allows (``s`` and ``d_a`` for the path, ``t`` for the
  disturbances, ...), the constants ``pi`` and ``e``, and named parameters from the
  file's ``[params]`` table,
* calls of the whitelisted functions in :data:`FUNCTIONS` (``sin``, ``exp``,
  ``min``, ...) with positional arguments.

Everything else - attribute access, subscripts (but an attacker's distance ``d_a[i]``
where a field names one per attacker), other calls, keyword arguments,
lambdas, comprehensions, comparisons, strings - is rejected with an
:class:`ExpressionError` naming the position and what is allowed there.

Resource limits: at most :data:`MAX_LENGTH` characters, bracket nesting at most
:data:`MAX_NESTING` (checked on the text before parsing, so a deeply nested input
cannot overflow the parser), at most :data:`MAX_NODES` syntax nodes and depth
:data:`MAX_DEPTH`; a constant exponent must satisfy ``|exponent| <=``
:data:`MAX_CONSTANT_EXPONENT`; constant sub-expressions are folded in float64 and
must be finite.

A compiled :class:`Expression` is an ``eqx.Module``: its parameters are pytree
leaves (a sweep can vary them, :func:`with_params`), its source and syntax tree are
static.
"""

from __future__ import annotations

import ast
import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from quadguard.errors import ScenarioError

#: longest expression text accepted, characters
MAX_LENGTH = 1000
#: deepest bracket nesting accepted
MAX_NESTING = 20
#: most syntax nodes accepted in one expression
MAX_NODES = 400
#: deepest syntax tree accepted (operators chain without brackets, e.g. ``1+1+...``)
MAX_DEPTH = 100
#: bound on a constant exponent, ``x ** c`` needs ``|c| <= MAX_CONSTANT_EXPONENT``
MAX_CONSTANT_EXPONENT = 16.0


# --- the function whitelist --------------------------------------------------------


def _min(*xs):
    out = xs[0]
    for x in xs[1:]:
        out = jnp.minimum(out, x)
    return out


def _max(*xs):
    out = xs[0]
    for x in xs[1:]:
        out = jnp.maximum(out, x)
    return out


def _np_min(*xs):
    return min(xs)


def _np_max(*xs):
    return max(xs)


#: name -> (JAX implementation, NumPy implementation for constant folding,
#: smallest number of arguments, largest number of arguments or None for any)
FUNCTIONS: dict[str, tuple[Callable, Callable, int, int | None]] = {
    "sin": (jnp.sin, np.sin, 1, 1),
    "cos": (jnp.cos, np.cos, 1, 1),
    "tan": (jnp.tan, np.tan, 1, 1),
    "asin": (jnp.arcsin, np.arcsin, 1, 1),
    "acos": (jnp.arccos, np.arccos, 1, 1),
    "atan": (jnp.arctan, np.arctan, 1, 1),
    "atan2": (jnp.arctan2, np.arctan2, 2, 2),
    "sinh": (jnp.sinh, np.sinh, 1, 1),
    "cosh": (jnp.cosh, np.cosh, 1, 1),
    "tanh": (jnp.tanh, np.tanh, 1, 1),
    "exp": (jnp.exp, np.exp, 1, 1),
    "expm1": (jnp.expm1, np.expm1, 1, 1),
    "log": (jnp.log, np.log, 1, 1),
    "log1p": (jnp.log1p, np.log1p, 1, 1),
    "log10": (jnp.log10, np.log10, 1, 1),
    "sqrt": (jnp.sqrt, np.sqrt, 1, 1),
    "cbrt": (jnp.cbrt, np.cbrt, 1, 1),
    "abs": (jnp.abs, np.abs, 1, 1),
    "sign": (jnp.sign, np.sign, 1, 1),
    "hypot": (jnp.hypot, np.hypot, 2, 2),
    "min": (_min, _np_min, 2, None),
    "max": (_max, _np_max, 2, None),
    "clip": (jnp.clip, np.clip, 3, 3),
}

#: named constants every expression may use
CONSTANTS: dict[str, float] = {"pi": math.pi, "e": math.e}

_BINOPS: dict[type, tuple[str, str]] = {
    ast.Add: ("add", "+"),
    ast.Sub: ("sub", "-"),
    ast.Mult: ("mul", "*"),
    ast.Div: ("div", "/"),
    ast.Pow: ("pow", "**"),
}

_JAX_BINOPS: dict[str, Callable] = {
    "add": lambda a, b: a + b,
    "sub": lambda a, b: a - b,
    "mul": lambda a, b: a * b,
    "div": lambda a, b: a / b,
    "pow": lambda a, b: a**b,
}

#: names that are not free for ``[params]``
RESERVED_NAMES = frozenset(FUNCTIONS) | frozenset(CONSTANTS)


# --- errors ------------------------------------------------------------------------


class ExpressionError(ScenarioError):
    """An expression is malformed or uses something outside the whitelist.

    Attributes:
        field: the field the expression belongs to (e.g. ``mission.p_d[1]``).
        problem: what is wrong, with the position (``at column 7``).
        allowed: what is allowed there.
        source: the file, if known (prefixed to the message).
    """

    def __init__(self, problem: str, allowed: str, *, field: str = "", source: str = ""):
        self.problem = problem
        self.allowed = allowed
        self.field = field
        self.source = source
        super().__init__(self._text())

    def _text(self) -> str:
        head = f"{self.source}: " if self.source else ""
        where = f"field {self.field}: " if self.field else ""
        return f"{head}{where}{self.problem}; allowed: {self.allowed}"

    def located(self, *, field: str | None = None, source: str | None = None) -> ExpressionError:
        """The same error with the field and/or file filled in."""
        return ExpressionError(
            self.problem,
            self.allowed,
            field=self.field if field is None else field,
            source=self.source if source is None else source,
        )


# --- compilation -------------------------------------------------------------------

# A compiled node is a nested tuple (hashable, so it can be a static field):
#   ("const", float) | ("var", index) | ("param", name)
#   | ("neg", node) | ("bin", op, node, node) | ("call", name, (node, ...))


class _Checker:
    """Walks a parsed expression against the whitelist and builds the node tuples."""

    def __init__(self, text: str, variables: Sequence[str], params: Mapping[str, float], offset: int = 0):
        self.text = text
        self.offset = offset
        self.variables = tuple(variables)
        self.params = params
        self.used_params: set[str] = set()

    # what is allowed, for messages
    def allowed_names(self) -> str:
        parts = [f"variables {', '.join(self.variables)}" if self.variables else "no variables"]
        if self.params:
            parts.append(f"params {', '.join(sorted(self.params))}")
        parts.append("constants pi, e")
        return "; ".join(parts)

    def allowed_everything(self) -> str:
        return (
            "numbers, + - * / **, unary -, parentheses, "
            + self.allowed_names()
            + f"; functions {', '.join(FUNCTIONS)}"
        )

    def at(self, node: ast.AST) -> str:
        return _position(self.text, getattr(node, "col_offset", 0) + 1 + self.offset)

    def fail(self, node: ast.AST, problem: str, allowed: str | None = None):
        raise ExpressionError(f"{self.at(node)}: {problem}", allowed or self.allowed_everything())

    def visit(self, node: ast.AST):
        if isinstance(node, ast.Expression):
            return self.visit(node.body)
        if isinstance(node, ast.Constant):
            return self.constant(node)
        if isinstance(node, ast.Name):
            return self.name(node)
        if isinstance(node, ast.UnaryOp):
            return self.unary(node)
        if isinstance(node, ast.BinOp):
            return self.binop(node)
        if isinstance(node, ast.Call):
            return self.call(node)
        if isinstance(node, ast.Subscript) and isinstance(node.value, ast.Name) and f"{node.value.id}[1]" in self.variables:
            return self.indexed(node)
        self.reject(node)

    def indexed(self, node: ast.Subscript):
        """``d_a[i]``: one of an indexed family of variables (1-based)."""
        base = node.value.id
        family = [v for v in self.variables if v.startswith(base + "[")]
        k = node.slice
        if not (isinstance(k, ast.Constant) and isinstance(k.value, int) and not isinstance(k.value, bool)):
            self.fail(node, f"the index of {base}[...] must be a whole number", f"{family[0]} ... {family[-1]}")
        name = f"{base}[{k.value}]"
        if name not in self.variables:
            self.fail(node, f"{name} does not exist", f"{family[0]} ... {family[-1]} (one per attacker, from 1)")
        return ("var", self.variables.index(name))

    def reject(self, node: ast.AST):
        kinds = {
            ast.Attribute: "attribute access ('.')",
            ast.Subscript: "subscripts ('[...]')",
            ast.Lambda: "lambdas",
            ast.ListComp: "comprehensions",
            ast.SetComp: "comprehensions",
            ast.DictComp: "comprehensions",
            ast.GeneratorExp: "comprehensions",
            ast.Compare: "comparisons",
            ast.BoolOp: "'and'/'or'",
            ast.IfExp: "conditional expressions",
            ast.List: "lists",
            ast.Tuple: "tuples",
            ast.Set: "sets",
            ast.Dict: "dicts",
            ast.JoinedStr: "strings",
            ast.Starred: "'*' unpacking",
            ast.NamedExpr: "assignment (':=')",
            ast.Await: "'await'",
            ast.Yield: "'yield'",
            ast.YieldFrom: "'yield'",
            ast.Slice: "slices",
        }
        what = kinds.get(type(node), f"'{type(node).__name__}' syntax")
        self.fail(node, f"{what} not allowed")

    def constant(self, node: ast.Constant):
        v = node.value
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            kind = "strings" if isinstance(v, (str, bytes)) else f"the constant {v!r}"
            self.fail(node, f"{kind} not allowed", "finite real numbers")
        try:
            x = float(v)
        except OverflowError:
            x = math.inf
        if not math.isfinite(x):
            self.fail(node, f"the number {_short(self.text, node)} is not finite", "finite real numbers")
        return ("const", x)

    def name(self, node: ast.Name):
        n = node.id
        if n in self.variables:
            return ("var", self.variables.index(n))
        if n in self.params:
            self.used_params.add(n)
            return ("param", n)
        if n in CONSTANTS:
            return ("const", CONSTANTS[n])
        hint = ""
        if n in FUNCTIONS:
            hint = f" ('{n}' is a function: call it, {n}(...))"
        self.fail(node, f"name '{n}' is not allowed here{hint}", self.allowed_names())

    def unary(self, node: ast.UnaryOp):
        if isinstance(node.op, ast.UAdd):
            return self.visit(node.operand)
        if not isinstance(node.op, ast.USub):
            op = {ast.Not: "'not'", ast.Invert: "'~'"}.get(type(node.op), "this operator")
            self.fail(node, f"unary {op} not allowed", "unary - and +")
        child = self.visit(node.operand)
        return self.fold(node, ("neg", child))

    def binop(self, node: ast.BinOp):
        if type(node.op) not in _BINOPS:
            sym = {
                ast.FloorDiv: "//",
                ast.Mod: "%",
                ast.MatMult: "@",
                ast.BitAnd: "&",
                ast.BitOr: "|",
                ast.BitXor: "^",
                ast.LShift: "<<",
                ast.RShift: ">>",
            }.get(type(node.op), "?")
            self.fail(node, f"operator '{sym}' not allowed", "+ - * / ** (power is **, not ^)")
        op = _BINOPS[type(node.op)][0]
        left = self.visit(node.left)
        right = self.visit(node.right)
        if op == "pow" and right[0] == "const" and abs(right[1]) > MAX_CONSTANT_EXPONENT:
            self.fail(
                node.right,
                f"exponent {right[1]:g} is too large",
                f"constant exponents with |exponent| <= {MAX_CONSTANT_EXPONENT:g}",
            )
        if op == "pow" and right[0] == "const" and float(right[1]).is_integer():
            # integer powers: lax.integer_pow, exact and differentiable at negative bases
            right = ("const", int(right[1]))
        return self.fold(node, ("bin", op, left, right))

    def call(self, node: ast.Call):
        if not isinstance(node.func, ast.Name):
            self.visit(node.func)  # reports what the callee is (a lambda, an attribute, ...)
            self.fail(node, "only calls of whitelisted functions by name are allowed")
        fname = node.func.id
        if fname not in FUNCTIONS:
            self.fail(node, f"function '{fname}' is not allowed", f"functions {', '.join(FUNCTIONS)}")
        if node.keywords:
            self.fail(node.keywords[0].value, f"keyword arguments to {fname}() not allowed", "positional arguments")
        _, _, lo, hi = FUNCTIONS[fname]
        n = len(node.args)
        if n < lo or (hi is not None and n > hi):
            want = f"{lo}" if lo == hi else (f"{lo} or more" if hi is None else f"{lo} to {hi}")
            self.fail(node, f"{fname}() takes {want} argument(s), got {n}", f"{fname}() with {want} argument(s)")
        args = tuple(self.visit(a) for a in node.args)
        return self.fold(node, ("call", fname, args))

    def fold(self, node: ast.AST, tree: tuple):
        """Fold a node whose children are all constants into one (finite) constant."""
        children = tree[2:] if tree[0] == "bin" else (tree[2] if tree[0] == "call" else (tree[1],))
        if not all(c[0] == "const" for c in children):
            return tree
        vals = [np.float64(c[1]) for c in children]
        with np.errstate(all="ignore"):
            if tree[0] == "neg":
                x = -vals[0]
            elif tree[0] == "bin":
                a, b = vals
                x = {
                    "add": lambda: a + b,
                    "sub": lambda: a - b,
                    "mul": lambda: a * b,
                    "div": lambda: a / b,
                    "pow": lambda: np.power(a, b),
                }[tree[1]]()
            else:
                x = FUNCTIONS[tree[1]][1](*vals)
        x = float(x)
        if tree[0] == "bin" and tree[1] == "div" and vals[1] == 0:
            self.fail(node, "division by zero", "non-zero constant divisors")
        if not math.isfinite(x):
            self.fail(
                node,
                f"the constant part '{_short(self.text, node)}' evaluates to {x}",
                "constant parts that evaluate to finite numbers",
            )
        return ("const", x)


def _position(text: str, column: int) -> str:
    """``in '4.5/q + s' at column 5``: the expression (shortened) and a 1-based position."""
    shown = text if len(text) <= 60 else text[:57] + "..."
    shown = "".join(ch if ch.isprintable() else " " for ch in shown)
    if column <= 0 or column > len(text):
        return f"in '{shown}' at the end"
    return f"in '{shown}' at column {column}"


def _short(text: str, node: ast.AST, n: int = 40) -> str:
    seg = ast.get_source_segment(text.lstrip(), node) or "?"
    return seg if len(seg) <= n else seg[: n - 3] + "..."


def _nesting(text: str) -> int:
    depth = best = 0
    for ch in text:
        if ch in "([{":
            depth += 1
            best = max(best, depth)
        elif ch in ")]}":
            depth -= 1
    return best


def _tree_depth_and_size(root: ast.AST) -> tuple[int, int]:
    """Depth and node count, iteratively (a deep tree must not overflow the stack)."""
    best = count = 0
    stack = [(root, 1)]
    while stack:
        node, d = stack.pop()
        count += 1
        best = max(best, d)
        if count > MAX_NODES or best > MAX_DEPTH:
            break
        stack.extend((c, d + 1) for c in ast.iter_child_nodes(node))
    return best, count


def parse(text: str, variables: Sequence[str], params: Mapping[str, float] | None = None):
    """Check ``text`` against the whitelist and return ``(tree, used_params)``.

    Raises:
        ExpressionError: naming the position and what is allowed there.
    """
    params = dict(params or {})
    if not isinstance(text, str):
        raise ExpressionError(f"expected expression text, got {type(text).__name__}", "a string")
    if len(text) > MAX_LENGTH:
        raise ExpressionError(f"expression is {len(text)} characters long", f"at most {MAX_LENGTH} characters")
    if not text.strip():
        raise ExpressionError("expression is empty", "a math expression, e.g. '2 - exp(-0.1*s)'")
    bad = next((i for i, ch in enumerate(text) if not (ch.isascii() and (ch.isprintable() or ch in "\n\t"))), None)
    if bad is not None:
        raise ExpressionError(
            f"{_position(text, bad + 1)}: character {text[bad]!r} is not allowed", "printable ASCII text"
        )
    nesting = _nesting(text)
    if nesting > MAX_NESTING:
        raise ExpressionError(f"brackets nested {nesting} deep", f"nesting at most {MAX_NESTING} deep")
    # line breaks and tabs are spaces (a long expression may span lines in the file);
    # the replacement is one-for-one, so positions stay those of the original text
    text = text.replace("\n", " ").replace("\t", " ").replace("\r", " ")
    lead = len(text) - len(text.lstrip())  # eval mode rejects leading blanks as an indent
    checker = _Checker(text, variables, params, offset=lead)
    try:
        root = ast.parse(text[lead:], mode="eval")
    except SyntaxError as exc:
        msg = (exc.msg or "invalid syntax").split(" (")[0]
        where = _position(text, exc.offset + lead if exc.offset else 0)
        raise ExpressionError(f"{where}: syntax error, {msg}", checker.allowed_everything()) from None
    except (RecursionError, MemoryError, ValueError):
        raise ExpressionError("expression is too complex to parse", f"at most {MAX_DEPTH} nested operations") from None
    depth, size = _tree_depth_and_size(root)
    if size > MAX_NODES:
        raise ExpressionError(f"expression has more than {MAX_NODES} parts", f"at most {MAX_NODES} syntax nodes")
    if depth > MAX_DEPTH:
        raise ExpressionError(
            f"expression is nested more than {MAX_DEPTH} operations deep",
            f"at most {MAX_DEPTH} nested operations (split a long sum with brackets)",
        )
    tree = checker.visit(root)
    return tree, frozenset(checker.used_params)


def _evaluate(tree: tuple, args: tuple, params: Mapping[str, Array]):
    kind = tree[0]
    if kind == "const":
        return tree[1]
    if kind == "var":
        return args[tree[1]]
    if kind == "param":
        return params[tree[1]]
    if kind == "neg":
        return -_evaluate(tree[1], args, params)
    if kind == "bin":
        a = _evaluate(tree[2], args, params)
        b = _evaluate(tree[3], args, params)
        if tree[1] == "pow" and isinstance(b, int):
            return jax.lax.integer_pow(jnp.asarray(a, dtype=jnp.float64), b)
        return _JAX_BINOPS[tree[1]](a, b)
    if kind == "call":
        return FUNCTIONS[tree[1]][0](*(_evaluate(c, args, params) for c in tree[2]))
    raise AssertionError(f"unknown node {kind}")  # unreachable: parse() builds the tree


class Expression(eqx.Module):
    """One compiled scalar expression, a JAX function of its ``variables``.

    ``Expression("2 - exp(-k*s)", ("s",), {"k": 0.1})(s)``. Differentiable with
    ``jax.grad``, jittable and vmappable; broadcasting over array arguments.

    Attributes:
        params: the named parameters the expression uses (pytree leaves).
        source: the expression text.
        variables: the argument names, in call order.
        tree: the checked syntax tree (static).
    """

    params: dict[str, Float[Array, ""]]
    source: str = eqx.field(static=True)
    variables: tuple[str, ...] = eqx.field(static=True)
    tree: tuple = eqx.field(static=True)

    def __call__(self, *args) -> Float[Array, "..."]:
        if len(args) != len(self.variables):
            raise TypeError(
                f"expression '{self.source}' takes {len(self.variables)} argument(s) "
                f"({', '.join(self.variables)}), got {len(args)}"
            )
        args = tuple(jnp.asarray(a, dtype=jnp.float64) for a in args)
        out = jnp.asarray(_evaluate(self.tree, args, self.params), dtype=jnp.float64)
        shape = jnp.broadcast_shapes(*(a.shape for a in args)) if args else ()
        return jnp.broadcast_to(out, jnp.broadcast_shapes(out.shape, shape))


def compile_expression(
    text: str,
    variables: Sequence[str],
    params: Mapping[str, float] | None = None,
    *,
    field: str = "",
) -> Expression:
    """Compile expression text to an :class:`Expression`.

    Args:
        text: the expression, e.g. ``"7.1*exp(-0.13*s) - 4.5/d_a + 1"``.
        variables: the names it may use as arguments, in call order.
        params: named constants it may use; only those it uses are kept.
        field: the field name, for error messages.

    Raises:
        ExpressionError: the text is malformed or outside the whitelist.
    """
    params = dict(params or {})
    try:
        tree, used = parse(text, variables, params)
    except ExpressionError as exc:
        raise exc.located(field=field) from None
    return Expression(
        params={k: jnp.asarray(params[k], dtype=jnp.float64) for k in sorted(used)},
        source=text,
        variables=tuple(variables),
        tree=tree,
    )


class VectorExpression(eqx.Module):
    """A 3-vector of expressions of the same variables, ``f(*args) -> R^3``."""

    components: tuple[Expression, ...]

    def __call__(self, *args) -> Float[Array, "... 3"]:
        return jnp.stack([c(*args) for c in self.components], axis=-1)

    @property
    def sources(self) -> tuple[str, ...]:
        return tuple(c.source for c in self.components)


def compile_vector(
    texts: Sequence[str],
    variables: Sequence[str],
    params: Mapping[str, float] | None = None,
    *,
    field: str = "",
) -> VectorExpression:
    """Compile one expression per component into a :class:`VectorExpression`."""
    return VectorExpression(
        components=tuple(
            compile_expression(t, variables, params, field=f"{field}[{i}]") for i, t in enumerate(texts)
        )
    )


#: variables of an attacker law: the components of Z_a = p - p_a, and d_a = |Z_a|;
#: then what it sees of the other attackers (zero when there are none):
#: C = (C_x, C_y, C_z), from this attacker to the others' centroid, d_c = |C|, and
#: R = (R_x, R_y, R_z) = sum_j (p_a,i - p_a,j) / |p_a,i - p_a,j|^3, the separation push
ATTACKER_VARIABLES = ("Z_x", "Z_y", "Z_z", "d_a", "C_x", "C_y", "C_z", "d_c", "R_x", "R_y", "R_z")
#: the variables through which a law sees the other attackers
OTHERS_VARIABLES = frozenset(ATTACKER_VARIABLES[4:])


def reads_variables(tree, indices: frozenset) -> bool:
    """Whether the syntax tree reads one of the variables numbered ``indices``."""
    if isinstance(tree, tuple) and tree and tree[0] == "var":
        return tree[1] in indices
    return isinstance(tree, (tuple, list)) and any(reads_variables(c, indices) for c in tree if isinstance(c, (tuple, list)))


class ExpressionAttackerLaw(eqx.Module):
    """An attacker law ``v_a(Z_a)`` from three expressions of :data:`ATTACKER_VARIABLES`.

    A law that uses ``C_*``, ``d_c`` or ``R_*`` sees the other attackers
    (``sees_others``) and is called ``law(Z_a, Z_o)``, ``Z_o`` the others' positions
    relative to this one, one row each."""

    v_a: VectorExpression

    @property
    def sees_others(self) -> bool:
        idx = frozenset(ATTACKER_VARIABLES.index(v) for v in OTHERS_VARIABLES)
        return any(reads_variables(c.tree, idx) for c in self.v_a.components)

    def __call__(self, Z_a: Float[Array, "3"], Z_o: Float[Array, "M 3"] | None = None) -> Float[Array, "3"]:
        d_a = jnp.linalg.norm(Z_a)
        if Z_o is None or Z_o.shape[0] == 0:
            C, R = jnp.zeros(3), jnp.zeros(3)
        else:
            C = jnp.mean(Z_o, axis=0)
            r = jnp.linalg.norm(Z_o, axis=-1)
            R = -jnp.sum(Z_o / (r**3)[:, None], axis=0)
        d_c = jnp.sqrt(C @ C + 1e-300)
        args = (Z_a[0], Z_a[1], Z_a[2], d_a, C[0], C[1], C[2], d_c, R[0], R[1], R[2])
        return self.v_a(*args[: len(self.v_a.components[0].variables)])  # a law of Z_x .. d_a only takes 4


def with_params(tree: Any, values: Mapping[str, Any]) -> Any:
    """Set the named parameters of every :class:`Expression` inside ``tree``.

    ``with_params(scenario, {"omega": 0.3})`` gives the scenario with every
    expression that uses ``omega`` evaluated at 0.3. Names no expression uses are an
    error (a typo would otherwise pass silently).
    """
    seen: set[str] = set()

    def update(x):
        if isinstance(x, Expression):
            new = dict(x.params)
            for k in new:
                if k in values:
                    new[k] = jnp.asarray(values[k], dtype=jnp.float64)
                    seen.add(k)
            return eqx.tree_at(lambda e: e.params, x, new)
        return x

    out = jax.tree_util.tree_map(update, tree, is_leaf=lambda x: isinstance(x, Expression))
    unknown = sorted(set(values) - seen)
    if unknown:
        raise ScenarioError(f"no expression uses the parameter(s) {', '.join(unknown)}")
    return out


def expression_params(tree: Any) -> dict[str, Array]:
    """All named parameters used by the expressions inside ``tree``, name -> value.

    Raises:
        ScenarioError: two expressions hold different values for one name.
    """
    out: dict[str, Array] = {}
    for x in jax.tree_util.tree_leaves(tree, is_leaf=lambda x: isinstance(x, Expression)):
        if isinstance(x, Expression):
            for k, v in x.params.items():
                if k in out and not np.array_equal(np.asarray(out[k]), np.asarray(v)):
                    raise ScenarioError(f"parameter '{k}' has different values in different expressions")
                out[k] = v
    return out


__all__ = [
    "ATTACKER_VARIABLES",
    "CONSTANTS",
    "FUNCTIONS",
    "MAX_CONSTANT_EXPONENT",
    "MAX_DEPTH",
    "MAX_LENGTH",
    "MAX_NESTING",
    "MAX_NODES",
    "RESERVED_NAMES",
    "Expression",
    "ExpressionAttackerLaw",
    "ExpressionError",
    "VectorExpression",
    "compile_expression",
    "compile_vector",
    "expression_params",
    "parse",
    "with_params",
]
