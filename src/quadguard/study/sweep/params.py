"""What a sweep varies: parameter paths into a :class:`~quadguard.scenario.spec.Scenario`,
the distributions they are drawn from, and the sampling.

A *vary spec* is ``PATH=DIST`` (set the parameter to a draw) or ``PATH*=DIST``
(multiply its nominal value by one draw), for instance::

    attacker.p_a0[0]=uniform(0, 2)       # the attacker's start, x component
    attacker.p_a0=normal(0, 0.5)         # ... every component, drawn independently
    plant.N1.amplitude[2]=uniform(0, 0.3)
    plant.J*=uniform(0.8, 1.2)           # inertia mismatch: one factor scales J
    plant.J[0,0]=uniform(0.08, 0.14)
    design.position.K_v=grid(0.5, 1.0, 6)
    attacker.law.c[1]=choice(0.4, 0.55, 0.7)

``PATH`` is a chain of attribute names of the scenario pytree, each optionally
followed by an index: ``[i]`` into a tuple (``obstacles[0].radius``) or, at the end,
``[i]``/``[i,j]`` into an array leaf. Paths are checked against the real scenario
before anything is compiled (:func:`resolve`): an unknown name is a
:class:`~quadguard.errors.QuadguardError` that lists the valid names and suggests the
nearest one.

Distributions (:func:`parse_distribution`): ``uniform(a, b)``, ``loguniform(a, b)``,
``normal(mu, sigma)``, ``choice(v1, v2, ...)`` and ``grid(a, b, n)`` (``n`` evenly
spaced values from ``a`` to ``b``). In ``PATH=DIST`` mode every selected element gets
its own independent draw; in ``PATH*=DIST`` mode one draw per run scales the whole
selection (so a scaled ``J`` stays symmetric). Grids need a single selected element;
the runs walk through the Cartesian product of all grids (the first grid varies
slowest) and start over when ``n`` exceeds it.

Sampling is explicit and reproducible: run ``i``'s draw for a spec uses the key
``fold_in(fold_in(key(seed), crc32(PATH)), i)``. So a run's parameters depend only on
the seed, the spec and ``i`` - not on the chunk size, the order of the specs, or the
other specs - and ``quadguard sweep ... --rerun I`` reproduces them exactly.
"""

from __future__ import annotations

import ast
import dataclasses
import difflib
import math
import re
import zlib
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from quadguard.errors import QuadguardError
from quadguard.scenario.expr import expression_params, with_params

#: distribution name -> number of arguments (None: one or more)
DISTRIBUTIONS = {"uniform": 2, "loguniform": 2, "normal": 2, "choice": None, "grid": 3}

_SEGMENT = re.compile(r"^(?P<name>[A-Za-z_][A-Za-z0-9_]*)(?:\[(?P<index>[^\]]*)\])?$")


#: the optional scenario tables a path may need, and how to add them
_OPTIONAL_TABLES = {
    "sensing": "[sensing], with [control] rate_hz",
    "wind": "[wind], with [control] rate_hz",
    "plant.rotors": "[plant.rotors]",
}


class SweepSpecError(QuadguardError, ValueError):
    """A ``--vary`` spec (its path or its distribution) is malformed."""


# --- distributions -----------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Distribution:
    """A named distribution with its (numeric) arguments, e.g. ``uniform(0, 2)``."""

    kind: str
    args: tuple[float, ...]

    def __str__(self) -> str:
        return f"{self.kind}({', '.join(_fmt(a) for a in self.args)})"

    @property
    def is_grid(self) -> bool:
        return self.kind == "grid"

    @property
    def grid_values(self) -> np.ndarray:
        a, b, n = self.args
        return np.linspace(a, b, int(n))

    def sample(self, key: jax.Array, shape: tuple[int, ...]) -> jax.Array:
        """One draw of ``shape`` (not for grids, which are indexed, not drawn)."""
        a = self.args
        if self.kind == "uniform":
            return jax.random.uniform(key, shape, jnp.float64, a[0], a[1])
        if self.kind == "loguniform":
            u = jax.random.uniform(key, shape, jnp.float64, math.log(a[0]), math.log(a[1]))
            return jnp.exp(u)
        if self.kind == "normal":
            return a[0] + a[1] * jax.random.normal(key, shape, jnp.float64)
        if self.kind == "choice":
            idx = jax.random.randint(key, shape, 0, len(a))
            return jnp.asarray(a, jnp.float64)[idx]
        raise AssertionError(self.kind)


def _fmt(x: float) -> str:
    return str(int(x)) if float(x).is_integer() and abs(x) < 1e15 else repr(float(x))


def parse_distribution(text: str) -> Distribution:
    """``"uniform(0, 2)"`` -> ``Distribution("uniform", (0.0, 2.0))``, validated."""
    usage = (
        "write one of uniform(a, b), loguniform(a, b), normal(mu, sigma), "
        "choice(v1, v2, ...), grid(a, b, n)"
    )
    try:
        node = ast.parse(text.strip(), mode="eval").body
    except SyntaxError:
        raise SweepSpecError(f"cannot read the distribution '{text}'; {usage}") from None
    if not (isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and not node.keywords):
        raise SweepSpecError(f"cannot read the distribution '{text}'; {usage}")
    kind = node.func.id
    if kind not in DISTRIBUTIONS:
        near = difflib.get_close_matches(kind, DISTRIBUTIONS, n=1)
        hint = f" (did you mean '{near[0]}'?)" if near else ""
        raise SweepSpecError(f"unknown distribution '{kind}' in '{text}'{hint}; {usage}")
    args = []
    for arg in node.args:
        try:
            value = ast.literal_eval(arg)
        except ValueError:
            value = None
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise SweepSpecError(
                f"the arguments of '{text}' must be finite numbers; "
                f"'{ast.unparse(arg)}' is not"
            )
        args.append(float(value))
    want = DISTRIBUTIONS[kind]
    if want is not None and len(args) != want:
        raise SweepSpecError(f"{kind} takes {want} arguments, got {len(args)} in '{text}'; {usage}")
    if want is None and not args:
        raise SweepSpecError(f"choice needs at least one value, got '{text}'")
    if kind == "uniform" and not args[0] < args[1]:
        raise SweepSpecError(f"uniform(a, b) needs a < b; got '{text}'")
    if kind == "loguniform" and not 0 < args[0] < args[1]:
        raise SweepSpecError(f"loguniform(a, b) needs 0 < a < b; got '{text}'")
    if kind == "normal" and not args[1] > 0:
        raise SweepSpecError(f"normal(mu, sigma) needs sigma > 0; got '{text}'")
    if kind == "grid" and (not args[2].is_integer() or args[2] < 2 or args[0] == args[1]):
        raise SweepSpecError(f"grid(a, b, n) needs a != b and a whole number n >= 2; got '{text}'")
    return Distribution(kind, tuple(args))


# --- paths -------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Step:
    """One step of a path: an attribute, or an index into a tuple."""

    attr: str | None = None
    item: int | None = None


@dataclasses.dataclass(frozen=True)
class VarySpec:
    """One ``PATH=DIST`` / ``PATH*=DIST`` spec, resolved against a scenario.

    Attributes:
        path: the path as written (normalised: no spaces).
        steps: the walk from the scenario to the array leaf.
        index: index into the leaf (``None``: the whole leaf).
        scale: ``True`` for ``PATH*=DIST`` (multiply the nominal value).
        dist: the distribution.
        shape: shape of one draw (the selection's shape; ``()`` when scaling).
        nominal: the scenario's value of the selection (numpy).
        leaf_shape: shape of the whole array leaf.
        param: for ``params.NAME``, the name of a scenario-file parameter: every
            expression that uses it takes the drawn value (``quadguard.scenario.expr.with_params``).
    """

    path: str
    steps: tuple[Step, ...]
    index: tuple[int, ...] | None
    scale: bool
    dist: Distribution
    shape: tuple[int, ...]
    nominal: np.ndarray
    leaf_shape: tuple[int, ...]
    param: str | None = None

    @property
    def text(self) -> str:
        return f"{self.path}{'*=' if self.scale else '='}{self.dist}"

    @property
    def columns(self) -> list[str]:
        """Column names of this spec's values in the results table."""
        if self.scale:
            return [f"{self.path}*"]
        if not self.shape:
            return [self.path]
        return [f"{self.path}[{','.join(map(str, ix))}]" for ix in np.ndindex(*self.shape)]

    def get_leaf(self, scenario) -> Any:
        if self.param is not None:
            return expression_params(scenario)[self.param]
        obj = scenario
        for step in self.steps:
            obj = getattr(obj, step.attr) if step.attr is not None else obj[step.item]
        return obj

    def apply(self, scenario, value: jax.Array):
        """``scenario`` with this spec's selection set to (or scaled by) ``value``."""
        leaf = jnp.asarray(self.get_leaf(scenario))
        sel = leaf if self.index is None else leaf[self.index]
        new_sel = sel * value if self.scale else jnp.broadcast_to(value, sel.shape).astype(leaf.dtype)
        new = new_sel if self.index is None else leaf.at[self.index].set(new_sel)
        if self.param is not None:
            return with_params(scenario, {self.param: new})
        return eqx.tree_at(self.get_leaf, scenario, new)


def _children(obj) -> list[str]:
    if dataclasses.is_dataclass(obj):
        return [f.name for f in dataclasses.fields(obj) if not f.metadata.get("static", False)]
    return []


def _unknown(path_so_far: str, name: str, obj) -> SweepSpecError:
    kids = _children(obj)
    near = difflib.get_close_matches(name, kids, n=1)
    hint = f" (did you mean '{near[0]}'?)" if near else ""
    where = f"'{path_so_far}'" if path_so_far else "the scenario"
    return SweepSpecError(
        f"unknown parameter '{name}' in {where}{hint}; valid names there: {', '.join(kids) or '(none)'}"
    )


def _parse_index(text: str, full: str) -> tuple[int, ...]:
    try:
        parts = tuple(int(p) for p in text.split(","))
    except ValueError:
        raise SweepSpecError(
            f"bad index '[{text}]' in '{full}'; write whole numbers like [2] or [0,0]"
        ) from None
    return parts


def resolve(scenario, path: str, dist: Distribution, scale: bool = False) -> VarySpec:
    """Check ``path`` against ``scenario`` and return the resolved spec.

    Raises:
        SweepSpecError: unknown name (with the valid names and a suggestion), a static
            field, a function, a ``None`` value, a bad index, or a grid on more than
            one element.
    """
    path = path.replace(" ", "")
    if not path:
        raise SweepSpecError("empty parameter path; write e.g. attacker.p_a0[0]=uniform(0, 2)")
    if path == "params" or path.startswith("params."):
        return _resolve_param(scenario, path, dist, scale)
    written = path  # the name the results table keeps
    if path == "attacker" or path.startswith("attacker.") or path.startswith("attacker["):
        # the one attacker of a one-attacker scenario: attackers[0]
        n = len(scenario.attackers)
        if n != 1:
            raise SweepSpecError(
                f"'{path}': this scenario has {n} attackers; name one, attackers[0] .. attackers[{n - 1}] "
                f"(e.g. attackers[1].{path.partition('.')[2] or 'p_a0[0]'})"
            )
        path = "attackers[0]" + path[len("attacker") :]
    segments = path.split(".")
    obj, steps, done = scenario, [], ""
    index: tuple[int, ...] | None = None
    for k, seg in enumerate(segments):
        m = _SEGMENT.match(seg)
        if m is None:
            raise SweepSpecError(
                f"cannot read '{seg}' in the path '{path}'; write names joined by dots, "
                "with an optional index, like plant.N1.amplitude[2]"
            )
        name, idx_text = m["name"], m["index"]
        if obj is None:
            raise SweepSpecError(
                f"'{done}' is not set in this scenario, so '{path}' has nothing to vary; "
                f"add its table to the scenario file ({_OPTIONAL_TABLES.get(done, 'see docs/scenario-files.md')})"
            )
        if not dataclasses.is_dataclass(obj):
            raise SweepSpecError(f"'{done}' has no parameters inside it; '{path}' goes too deep")
        fields = {f.name: f for f in dataclasses.fields(obj)}
        if name not in fields:
            raise _unknown(done, name, obj)
        if fields[name].metadata.get("static", False):
            extra = " (use --duration)" if name == "duration" else ""
            raise SweepSpecError(
                f"'{(done + '.' if done else '') + name}' is a static setting that fixes the compiled "
                f"program; it cannot vary within a sweep{extra}"
            )
        obj = getattr(obj, name)
        steps.append(Step(attr=name))
        done = (done + "." if done else "") + name
        if idx_text is not None:
            ix = _parse_index(idx_text, path)
            if isinstance(obj, tuple):
                if len(ix) != 1 or not -len(obj) <= ix[0] < len(obj):
                    raise SweepSpecError(f"'{done}' has {len(obj)} entries; index [{idx_text}] is out of range")
                obj = obj[ix[0]]
                steps.append(Step(item=ix[0]))
                done += f"[{ix[0]}]"
            else:
                if k != len(segments) - 1:
                    raise SweepSpecError(f"an array index must come last in '{path}'")
                index = ix
                done += f"[{idx_text}]"
    if obj is None:
        raise SweepSpecError(
            f"'{done}' is unset (None) in scenario '{scenario.name}', so it has no value to vary; "
            "give it a value in the scenario first"
        )
    if callable(obj) and not isinstance(obj, jax.Array):
        kids = _children(obj)
        if kids:
            raise SweepSpecError(f"'{done}' is a module; vary one of its parameters: {', '.join(done + '.' + c for c in kids)}")
        raise SweepSpecError(f"'{done}' is a function, not a numeric parameter; it cannot be varied")
    if dataclasses.is_dataclass(obj) or isinstance(obj, tuple):
        kids = _children(obj) if dataclasses.is_dataclass(obj) else [f"[{i}]" for i in range(len(obj))]
        raise SweepSpecError(f"'{done}' is not a number; vary one of: {', '.join(kids)}")
    leaf = np.asarray(obj)
    if not np.issubdtype(leaf.dtype, np.floating):
        raise SweepSpecError(f"'{done}' has dtype {leaf.dtype}; only real-valued parameters can vary")
    if index is not None:
        if len(index) > leaf.ndim or any(not -n <= i < n for i, n in zip(index, leaf.shape)):
            raise SweepSpecError(f"index [{','.join(map(str, index))}] is out of range for '{path}', whose shape is {leaf.shape}")
        index = tuple(i % n for i, n in zip(index, leaf.shape))
    nominal = leaf if index is None else leaf[index]
    shape = () if scale else tuple(nominal.shape)
    if dist.is_grid and shape != ():
        raise SweepSpecError(
            f"grid needs a single number but '{path}' selects shape {nominal.shape}; add an index such as [0]"
        )
    return VarySpec(
        path=written,
        steps=tuple(steps),
        index=index,
        scale=scale,
        dist=dist,
        shape=shape,
        nominal=np.array(nominal),
        leaf_shape=tuple(leaf.shape),
    )


def _resolve_param(scenario, path: str, dist: Distribution, scale: bool) -> VarySpec:
    """``params.NAME``: a named constant of a scenario file's ``[params]`` table."""
    known = expression_params(scenario)
    name = path[len("params.") :]
    if not known:
        raise SweepSpecError(
            f"'{path}': scenario '{scenario.name}' has no named parameters (only scenario files "
            "with a [params] table do); vary a scenario field instead"
        )
    if name not in known:
        near = difflib.get_close_matches(name, list(known), n=1)
        hint = f" (did you mean '{near[0]}'?)" if near else ""
        raise SweepSpecError(
            f"unknown parameter '{name}' in 'params'{hint}; valid names there: {', '.join(sorted(known))}"
        )
    nominal = np.asarray(known[name])
    return VarySpec(
        path=path,
        steps=(Step(attr="params"), Step(attr=name)),
        index=None,
        scale=scale,
        dist=dist,
        shape=() if scale else tuple(nominal.shape),
        nominal=np.array(nominal),
        leaf_shape=tuple(nominal.shape),
        param=name,
    )


def parse_vary(scenario, text: str) -> VarySpec:
    """Parse and resolve one ``PATH=DIST`` or ``PATH*=DIST`` spec."""
    if "=" not in text:
        raise SweepSpecError(f"cannot read --vary '{text}'; write PATH=DIST, e.g. attacker.p_a0[0]=uniform(0, 2)")
    path, dist_text = text.split("=", 1)
    path = path.strip()
    scale = path.endswith("*")
    if scale:
        path = path[:-1]
    return resolve(scenario, path, parse_distribution(dist_text), scale=scale)


def check_unique(specs: list[VarySpec]) -> None:
    """Refuse two specs that touch the same element (their order would matter)."""
    touched: dict[tuple, list[tuple[np.ndarray, str]]] = {}
    for spec in specs:
        mask = np.zeros(spec.leaf_shape, dtype=bool)
        if spec.index is None:
            mask[...] = True
        else:
            mask[spec.index] = True
        for other, text in touched.get(spec.steps, []):
            if np.any(other & mask):
                raise SweepSpecError(f"'{spec.text}' and '{text}' both vary {spec.path.split('[')[0]}; keep one")
        touched.setdefault(spec.steps, []).append((mask, spec.text))


# --- sampling ----------------------------------------------------------------------


def path_key(seed: int, path: str) -> jax.Array:
    """The PRNG key of one path: ``fold_in(key(seed), crc32(path))``."""
    return jax.random.fold_in(jax.random.key(seed), zlib.crc32(path.encode()) & 0xFFFFFFFF)


def grid_indices(specs: list[VarySpec], run_indices: np.ndarray) -> dict[int, np.ndarray]:
    """For each grid spec (by position), the grid index of every run (mixed radix,
    first grid slowest, cycling)."""
    grids = [(k, len(s.dist.grid_values)) for k, s in enumerate(specs) if s.dist.is_grid]
    total = int(np.prod([n for _, n in grids])) if grids else 1
    rest = np.asarray(run_indices) % total
    out = {}
    for k, n in grids:
        total //= n
        out[k] = rest // total
        rest = rest % total
    return out


def sample(specs: list[VarySpec], seed: int, run_indices: np.ndarray) -> list[np.ndarray]:
    """The drawn values of every spec for the given runs: one array per spec, of
    shape ``(len(run_indices), *spec.shape)``."""
    run_indices = np.asarray(run_indices, dtype=np.int64)
    grid_ix = grid_indices(specs, run_indices)
    out = []
    for k, spec in enumerate(specs):
        if spec.dist.is_grid:
            out.append(spec.dist.grid_values[grid_ix[k]])
            continue
        base = path_key(seed, spec.path)
        draw = jax.vmap(lambda i, spec=spec, base=base: spec.dist.sample(jax.random.fold_in(base, i), spec.shape))
        out.append(np.asarray(draw(jnp.asarray(run_indices, dtype=jnp.uint32))))
    return out


def apply_all(scenario, specs: list[VarySpec], values) -> Any:
    """``scenario`` with every spec applied (``values`` as from :func:`sample`, one run)."""
    for spec, value in zip(specs, values):
        scenario = spec.apply(scenario, value)
    return scenario


#: the seeded random sources of a scenario (each optional)
_NOISE_SOURCES = ("sensing", "wind")


def with_run_noise(scenario, run_index) -> Any:
    """Run ``run_index``'s own noise: the seed of each random source the scenario has
    (sensor noise, turbulence) folded with the run index, so that the runs of a sweep
    see independent noise, each reproducible from the file's seeds and its index (a
    scenario without any is returned as is)."""
    for name in _NOISE_SOURCES:
        source = getattr(scenario, name)
        if source is None:
            continue
        key = jax.random.fold_in(jax.random.PRNGKey(source.seed), jnp.asarray(run_index, dtype=jnp.uint32))
        seed = jax.random.bits(key, (), dtype=jnp.uint32)
        scenario = eqx.tree_at(lambda s, name=name: getattr(s, name).seed, scenario, seed)
    return scenario


def value_columns(specs: list[VarySpec], values: list[np.ndarray]) -> dict[str, np.ndarray]:
    """Table columns (one per selected element) of sampled values."""
    cols = {}
    for spec, v in zip(specs, values):
        flat = np.asarray(v).reshape(v.shape[0], -1)
        for j, name in enumerate(spec.columns):
            cols[name] = flat[:, j]
    return cols


__all__ = [
    "DISTRIBUTIONS",
    "Distribution",
    "SweepSpecError",
    "VarySpec",
    "apply_all",
    "with_run_noise",
    "check_unique",
    "parse_distribution",
    "parse_vary",
    "path_key",
    "resolve",
    "sample",
    "value_columns",
]
