"""Several attackers (issue 11): N = 1 is today's law, and the N-attacker pieces.

The Lyapunov identity with one eta_a,i, What_i and deltahat_i per attacker is checked
for N = 1, 2, 3 in tests/test_composite_barrier.py; here: the one-attacker right-hand
side against the values the one-attacker code gave before the generalisation, the
nearest-threat distance, the per-attacker safety bounds, attacker laws that see each
other, and the scenario-file form."""

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from quadguard import scenarios
from quadguard.control import make_controller
from quadguard.control import barrier
from quadguard.errors import ScenarioError
import tomllib

from quadguard.scenario.file import build_scenario, dump_scenario, load
from quadguard.scenario.spec import Attacker, attacker_velocities, feasibility, nearest_distance
from quadguard.simulate import closed_loop_vector_field, initial_state

DATA = Path(__file__).resolve().parent / "data"
EXAMPLES = Path(__file__).resolve().parents[1] / "examples" / "multi"


# the golden values' keys: "default" was D1-D7 then, the `rows` variant now (D8 came later)
@pytest.mark.parametrize("variant,golden_key", [("rows", "default"), ("weighted", "weighted")])
def test_one_attacker_right_hand_side_is_the_one_attacker_code_to_the_ulp(variant, golden_key):
    """The jitted closed-loop right-hand side of the paper scenario, at its initial state
    and at a perturbed one, equals what the one-attacker code (commit 2340ba9, before
    attackers became a list) computed, to 4 ulp: the generalisation adds no rounding to
    N = 1 beyond the host's own. On the machine the values were made on (an Intel Xeon)
    the two agree bit for bit. XLA's CPU backend chooses its vector width and where it
    contracts a multiply-add by the host's instruction set, so on another CPU single ulps
    move: on an AMD EPYC (2026-12-18), 7 of the 96 elements of `rows` by up to 1.5 ulp,
    and 2 of the 78 of `weighted`. (A whole adaptive run agrees to ~1e-10 m: XLA fuses
    the solver loop's graph differently, which moves single ulps in the first steps.)"""
    sc = scenarios.paper()
    ctrl = make_controller("composite_barrier", variant)
    golden = np.load(DATA / "one_attacker_rhs.npz")
    f = jax.jit(lambda y: closed_loop_vector_field(jnp.asarray(0.3), y, (sc, ctrl)))
    # the initial state as the golden values were made from it: the first command (the
    # command filter's start) evaluated op by op, not jitted, which rounds differently
    with jax.disable_jit():
        y0 = initial_state(sc, ctrl)
    y1 = jax.tree_util.tree_map(lambda x: x + 0.0123 * jnp.cos(jnp.arange(x.size).reshape(x.shape) + 1.0), y0)
    for tag, y in (("dy0", y0), ("dy1", y1)):
        for i, leaf in enumerate(jax.tree_util.tree_leaves(f(y))):
            want = golden[f"{golden_key}-{tag}-{i}"]
            got = np.asarray(leaf).ravel()
            ulps = np.abs(got - want) / (np.finfo(np.float64).eps * np.maximum(np.abs(want), 1.0))
            assert np.all(ulps <= 4.0), f"leaf {i} ({tag}) differs by {ulps.max():.1f} ulp"


def test_nearest_distance_is_a_smooth_lower_bound_of_the_minimum():
    d = jnp.array([2.0, 3.5, 2.2])
    k = 10.0
    near = float(nearest_distance(d, k))
    assert min(d) - np.log(3) / k <= near < min(d)
    # one attacker: the distance itself, exactly (Mission.threat)
    mission = scenarios.paper().mission
    assert float(mission.threat(jnp.array([2.5]))) == 2.5
    g = jax.grad(nearest_distance)(d, k)  # softmin weights: positive, summing to one
    assert np.all(np.asarray(g) > 0) and float(jnp.sum(g)) == pytest.approx(1.0)


def _two_attackers(sc, offset=(0.0, 6.0, 0.0)):
    a0 = sc.attackers[0]
    return dataclasses.replace(sc, attackers=(a0, dataclasses.replace(a0, p_a0=a0.p_a0 + jnp.asarray(offset))))


def test_the_composite_barrier_has_one_safety_term_per_attacker():
    sc = _two_attackers(scenarios.paper())
    mission, s, p = sc.mission, jnp.asarray(1.0), jnp.array([0.3, 0.1, -0.2])
    p_a = sc.p_a0
    terms = barrier.barrier_terms(mission, s, p, p_a)
    geo = barrier.geometry(mission, s, p, p_a)
    assert terms.shape == (3,)
    np.testing.assert_allclose(terms[1:], 0.5 / (geo.d_a - geo.Omega_a) ** 2, rtol=1e-14)
    # G_1 = -grad_{p_a} V_p: row i is attacker i's
    bg = barrier.barrier_gradients(mission, s, p, p_a)
    assert bg.G_1.shape == (2, 3)
    assert float(barrier.margins(geo, mission.eps)["safety"]) == pytest.approx(float(jnp.min(geo.d_a - geo.Omega_a)))


def test_feasibility_names_the_attacker_that_starts_inside_its_ball():
    sc = scenarios.paper()
    sc = _two_attackers(sc, offset=tuple(np.asarray(sc.initial.p0 - sc.attackers[0].p_a0) + np.array([0.5, 0.0, 0.0])))
    safety = [p for p in feasibility(sc).problems if p.startswith("safety")]
    assert len(safety) == 1 and "for attacker 2" in safety[0]


def test_attackers_that_see_each_other_get_their_relative_positions():
    class Flock:
        sees_others = True

        def __call__(self, Z_a, Z_o):
            return jnp.sum(Z_o, axis=0)  # towards the others

    attackers = (Attacker(law=Flock(), p_a0=jnp.zeros(3)), Attacker(law=Flock(), p_a0=jnp.array([1.0, 2.0, 3.0])))
    p_a = jnp.stack([a.p_a0 for a in attackers])
    v = attacker_velocities(attackers, jnp.zeros(3), p_a)
    np.testing.assert_allclose(v, [[1.0, 2.0, 3.0], [-1.0, -2.0, -3.0]])


@pytest.mark.parametrize("name", ["pincer", "swarm", "decoy"])
def test_multi_attacker_example_is_valid_feasible_and_round_trips(name):
    path = EXAMPLES / f"{name}.toml"
    sc = load(path)
    assert sc.n_attackers == {"pincer": 2, "swarm": 3, "decoy": 2}[name]
    feas = feasibility(sc)
    assert not feas.problems and len(feas.d_a_i) == sc.n_attackers
    again, _ = build_scenario(tomllib.loads(dump_scenario(sc)), "again.toml")
    p = jnp.array([0.5, -0.2, 0.1])
    np.testing.assert_array_equal(
        attacker_velocities(again.attackers, p, again.p_a0), attacker_velocities(sc.attackers, p, sc.p_a0)
    )
    np.testing.assert_array_equal(again.mission.bounds_a(1.0, sc.n_attackers), sc.mission.bounds_a(1.0, sc.n_attackers))


def _file(attackers: str, mission_extra: str = "", omega_a: str = 'Omega_a = "1.0"\n') -> dict:
    base = (EXAMPLES / "pincer.toml").read_text()
    head, rest = base.split("[[attackers]]", 1)
    tail = rest[rest.index("[design]") :]
    head = head.replace('Omega_a = "1.0 - 0.3*exp(-0.2*s)"  # safety bound, every attacker: d_a,i > Omega_a(s)\n', omega_a)
    head = head.replace("sharpness = 10.0", "sharpness = 10.0\n" + mission_extra)
    return tomllib.loads(head + attackers + tail)


TWO = """
[[attackers]]
v_a = ["0", "0", "0"]
p_a0 = [3.0, -7.0, -1.5]

[[attackers]]
v_a = ["0", "0", "0"]
p_a0 = [3.0, 7.0, -2.5]
"""


def test_a_mission_may_name_each_attackers_distance():
    data = _file(TWO)
    data["mission"]["Omega_H"] = "3.0 + 0.1*d_a[1] - 0.2*d_a[2]"
    sc, _ = build_scenario(data, "two.toml")
    assert sc.mission.each_distance
    d = jnp.array([2.0, 3.0])
    assert float(sc.mission.bound_H(0.0, d)) == pytest.approx(3.0 + 0.2 - 0.6)
    data["mission"]["Omega_H"] = "3.0 + d_a[3]"
    with pytest.raises(ScenarioError, match=r"d_a\[3\] does not exist"):
        build_scenario(data, "two.toml")


def test_each_attacker_may_have_its_own_safety_bound_and_one_is_required():
    data = _file(TWO.replace('p_a0 = [3.0, 7.0, -2.5]\n', 'p_a0 = [3.0, 7.0, -2.5]\nOmega_a = "1.5"\n'), omega_a="")
    with pytest.raises(ScenarioError, match=r"no safety bound for attacker\(s\) 1"):
        build_scenario(data, "two.toml")
    data["attackers"][0]["Omega_a"] = "0.5"
    sc, _ = build_scenario(data, "two.toml")
    np.testing.assert_allclose(sc.mission.bounds_a(0.0, 2), [0.5, 1.5])


def test_attacker_and_attackers_together_are_refused():
    data = _file(TWO)
    data["attacker"] = data["attackers"][0]
    with pytest.raises(ScenarioError, match=r"both \[attacker\] and \[\[attackers\]\]"):
        build_scenario(data, "two.toml")
