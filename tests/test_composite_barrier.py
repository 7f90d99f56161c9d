"""The composite-barrier controller against the paper's Lyapunov steps.

The decisive check is an exact identity: along the closed loop with a perfect thrust
vector (F R e_z = u, so the attitude loop's lag is zero), an arbitrary true attacker
velocity pdot_a and disturbance N_1, Steps 1-2 and the timing law give

  d/dt (k_p V_p + V_v + V_s) = -k_p (K_e eta_e^2 + K_a eta_a^2) - K_v |z_v|^2 - K_s z_s^2
        - deltahat (k_p r(|G_1|) + r(|H_a^T z_v|) + r(|z_s v_d,da|)) - muhat_m r(|z_v|)
        + z_v^T (N_1 / m - dhat) - (pdot_a - What^T B_a)^T c          [+ k_p D1 term]

with c = k_p G_1 - H_a^T z_v - z_s v_d,da e_a, r(x) = x^2 / sqrt(x^2 + eps_r^2), k_p = 1
as printed (deviation D4 weights V_p), dhat = 0 as printed (deviation D8's disturbance
estimate otherwise), and for D1 the extra
lambda^2 (G_2^T a0 - N) / (|G_2|^2 + lambda^2).
The left side is computed by one independent forward-mode derivative of the three
functions along the state's actual velocity, so the identity checks h_s, H_p, H_a,
(d alpha_v / d What) What', the control law (24) and the timing law (27) at once.
"""

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from quadguard import scenarios

from quadguard.control import barrier
from quadguard.control.attitude import robust_gain
from quadguard.control import CompositeBarrier, CompositeBarrierState
from quadguard.control.observer import ObserverState
from quadguard.control.governor import GovernorState
from quadguard.model.rigid_body import E_Z, PlantState

SC = scenarios.paper()
KN = SC.knowledge
GAINS = SC.design.position
EPS_R = SC.design.eps_r
M_MASS, G = float(SC.plant.m), float(SC.plant.g)
VARIANTS = CompositeBarrier.variants()
_INIT = {}


@eqx.filter_jit
def _call(ctrl, plant, p_a, st):
    return ctrl(jnp.asarray(1.0), plant, p_a, st, KN)


@eqx.filter_jit
def _init(controller, sc):
    return controller.init(sc).attitude


def _attitude_init(controller):
    key = controller.variant
    if key not in _INIT:
        _INIT[key] = _init(controller, SC)
    return _INIT[key]


@eqx.filter_jit
def _path_point_and_margins(mission, s, p, p_a):
    geo = barrier.geometry(mission, s, p, p_a)
    return geo.p_d, barrier.margins(geo, mission.eps)


def random_state(seed, controller, n_attackers=1):
    """A random admissible state: every margin above 5 cm, ``n_attackers`` attackers
    (shapes ``(N, 3)``, ``(N, n, 3)``, ``(N,)``)."""
    r = np.random.default_rng(seed)
    mission = KN.mission
    while True:
        s = jnp.asarray(r.uniform(0.0, 10.0))
        p_a = jnp.asarray(r.normal(size=(n_attackers, 3)) * 3.0 + np.array([3.0, 0.0, -4.0]))
        p = jnp.asarray(r.normal(size=3) * 2.0)
        p_d, _ = _path_point_and_margins(mission, s, p, p_a)
        d = p - p_d
        p = p_d + d / jnp.linalg.norm(d) * r.uniform(0.07, 0.6)
        _, margins = _path_point_and_margins(mission, s, p, p_a)
        if all(float(v) > 0.05 for v in margins.values()):
            break
    n = SC.design.rbf.n
    N = n_attackers
    state = CompositeBarrierState(
        s=s,
        sdot=jnp.asarray(r.uniform(0.5, 2.5)),
        W_hat=jnp.asarray(r.normal(size=(N, n, 3)) * 0.5),
        delta_hat=jnp.asarray(r.uniform(0.0, 0.5, size=N)),
        mu_m_hat=jnp.asarray(r.uniform(0.0, 0.5)),
        attitude=_attitude_init(controller),
        observer=None
        if controller.attacker_velocity == "rbf"
        else ObserverState(
            p_a_hat=p_a + jnp.asarray(r.normal(size=(N, 3)) * 0.01),
            v_a_hat=jnp.asarray(r.normal(size=(N, 3))),
            a_a_hat=jnp.asarray(r.normal(size=(N, 3))),
        ),
    )
    plant = PlantState(
        p=p, v=jnp.asarray(r.normal(size=3)), Theta=jnp.asarray(r.normal(size=3) * 0.1), omega=jnp.zeros(3)
    )
    pa_dot = jnp.asarray(r.normal(size=(N, 3)))  # arbitrary true attacker velocities
    N1 = jnp.asarray(r.normal(size=3) * 0.2)
    if controller.disturbance is not None:  # D8: an arbitrary disturbance estimate
        state = eqx.tree_at(lambda st: st.zeta_d, state, jnp.asarray(r.normal(size=3)), is_leaf=lambda x: x is None)
    if controller.predicts:  # D9: an arbitrary predicted attacker velocity
        state = eqx.tree_at(
            lambda st: st.v_a_pred, state, jnp.asarray(r.normal(size=(N, 3))), is_leaf=lambda x: x is None
        )
    if controller.governor is not None:  # D10: an arbitrary governor factor in (0, 1)
        gov = GovernorState(
            g=jnp.asarray(r.uniform(0.05, 1.0)),
            v_a_f=jnp.asarray(r.normal(size=(N, 3))),
            misalignment=jnp.asarray(r.uniform(0.0, 0.05, size=N)),  # the pursuit gate partly open
        )
        state = eqx.tree_at(lambda st: st.governor, state, gov, is_leaf=lambda x: x is None)
    return plant, p_a, state, pa_dot, N1


def rows_r(x):
    """r(|x_i|) for each attacker's row x_i."""
    return robust_gain(jnp.sum(x**2, axis=-1), EPS_R)


def lyapunov_sum(controller, s, sdot, p, v, p_a, W, dh, vo=None, vp=None, gg=None):
    sf = controller.stabilising_function(KN, s, p, p_a, W, dh, vo, vp, gg)
    z_v = v - sf.alpha_v
    z_s = sdot - sf.sigma  # sigma = v_d(s, d_a) as printed; D7's path-speed reference
    return controller.k_p(KN) * sf.V_p + 0.5 * z_v @ z_v + 0.5 * z_s**2


@eqx.filter_jit
def _identity_sides(ctrl, plant, p_a, st, pa_dot, N1):
    out = ctrl(jnp.asarray(1.0), plant, p_a, st, KN)
    dst = out.state_dot
    pddot = G * E_Z - out.u / M_MASS + N1 / M_MASS  # perfect thrust vector: F R e_z = u
    primals = (st.s, st.sdot, plant.p, plant.v, p_a, st.W_hat, st.delta_hat)
    tangents = (st.sdot, dst.sdot, plant.v, pddot, pa_dot, dst.W_hat, dst.delta_hat)
    vo = None
    if st.observer is not None:  # D6: the observer's estimate is a state with a known rate
        vo = st.observer.v_a_hat
        primals, tangents = primals + (vo,), tangents + (dst.observer.v_a_hat,)
    vp = st.v_a_pred
    primals, tangents = primals + (vp,), tangents + (None if vp is None else dst.v_a_pred,)
    gg = None if st.governor is None else st.governor.g  # D10: the governor's factor is a state with a known rate
    if gg is not None:
        primals, tangents = primals + (gg,), tangents + (dst.governor.g,)
    _, lhs = jax.jvp(lambda *a: lyapunov_sum(ctrl, *a), primals, tangents)

    sf = ctrl.stabilising_function(KN, st.s, plant.p, p_a, st.W_hat, st.delta_hat, vo, vp, gg)
    ref = lambda q: ctrl.stabilising_function(KN, st.s, plant.p, q, st.W_hat, st.delta_hat, vo, vp, gg)  # noqa: E731
    H_a = -jax.jacfwd(lambda q: ref(q).alpha_v)(p_a)  # (3, N, 3)
    sig_pa = jax.jacfwd(lambda q: ref(q).sigma)(p_a)  # (N, 3); = -v_d,da e_a as printed
    z_v = plant.v - sf.alpha_v
    z_s = st.sdot - sf.sigma
    va_hat = ctrl.attacker_velocity_estimate(KN, plant.p, p_a, st.W_hat, vo)
    Delta = pa_dot - va_hat
    k_p = ctrl.k_p(KN)
    # D8: the velocity loop cancels the observed disturbance dhat, so z_v' carries
    # N_1/m - dhat where (24) as printed leaves N_1/m
    d_hat = jnp.zeros(3) if ctrl.disturbance is None else ctrl.disturbance.estimate(st.zeta_d, plant.v)
    w = jnp.einsum("jik,j->ik", H_a, z_v)  # H_a,i^T z_v, one row per attacker
    c = k_p * sf.G_1 - w + z_s * sig_pa
    rhs = (
        -k_p * (GAINS.K_e * sf.eta_e**2 + GAINS.K_a * jnp.sum(sf.eta_a**2))
        - GAINS.K_v * z_v @ z_v
        - GAINS.K_s * z_s**2
        - jnp.sum(st.delta_hat * (k_p * rows_r(sf.G_1) + rows_r(w) + rows_r(z_s * sig_pa)))
        - st.mu_m_hat * robust_gain(z_v @ z_v, EPS_R)
        + z_v @ (N1 / M_MASS - d_hat)
        - jnp.sum(Delta * c)
    )
    # Step 1's residual: what the stabilising function leaves of the demanded decrease
    # (zero as printed; the lambda^2 term of D1, checked on its own below; D7's bound)
    rhs = rhs + k_p * step1_residual(ctrl, sf, st.s, plant.p, p_a, va_hat, st.delta_hat, vp)
    return lhs, rhs


def terms_and_rate(ctrl, s, p, p_a, vp, sdot, pdot, pa_dot, va_hat):
    """The terms of V_p (D9's safety terms where the controller predicts) and their rate
    along (sdot, pdot, pa_dot) and, under D9, the prediction filter's known rate."""
    if vp is None:
        return jax.jvp(lambda s_, p_, q: barrier.barrier_terms(KN.mission, s_, p_, q), (s, p, p_a), (sdot, pdot, pa_dot))
    vp_dot = ctrl.lookahead(vp, va_hat)
    return jax.jvp(
        lambda s_, p_, q, w: barrier.barrier_terms(KN.mission, s_, p_, q, w, ctrl.lookahead),
        (s, p, p_a, vp),
        (sdot, pdot, pa_dot, vp_dot),
    )


def step1_residual(ctrl, sf, s, p, p_a, va_hat, delta_hat, vp=None):
    """R = V_p' + K_e eta_e^2 + K_a eta_a^2 + deltahat r(|G_1|) along sdot = sigma,
    pdot = alpha_v, pdot_a = vhat_a."""
    _, terms_dot = terms_and_rate(ctrl, s, p, p_a, vp, sf.sigma, sf.alpha_v, va_hat, va_hat)
    Vp_dot = jnp.sum(terms_dot)
    return Vp_dot + GAINS.K_e * sf.eta_e**2 + GAINS.K_a * jnp.sum(sf.eta_a**2) + jnp.sum(delta_hat * rows_r(sf.G_1))


#: every variant with one attacker (three random states; two for D10, whose factor g
#: enters only as a scale of v_d; D1-D8, the default without D11's scalar in the
#: preference, with the studies: the identity holds for any alpha_v); several attackers for the law
#: as printed, the default and D9: the per-attacker sums are one code path for every
#: variant (each case is a compilation of its own, the suite's largest cost)
# opt-in variants that are each a compilation of 30-50 s, run with `make test-studies`:
# D9 and D10; `unfiltered` and `raw-attacker`, whose arithmetic without a [sensing]
# table is the default's, and `delivery-gated`, whose position loop is the default's
# (D17 gates the attitude adaptation, tests/test_delivery_gate.py); and three of the earlier defaults, whose code paths the default
# suite keeps in the default (D7's rows with D6 and D8), `weighted` (the composite Step 1
# with D1, D4, D5) and `printed`: `rows` (D1-D7), `observer` (D1-D6), `regularised` (D1-D3)
IDENTITY_STUDIES = ("lookahead", "governed", "unfiltered", "raw-attacker", "delivery-gated", "rows", "observer", "regularised")
IDENTITY_CASES = [
    pytest.param(v, seed, 1, marks=pytest.mark.study) if v in IDENTITY_STUDIES else (v, seed, 1)
    for v in VARIANTS
    if v not in ("disturbance", "tube-cbf", "eta-rate", "eta-blend")  # D13, D14, D14b have their own identity tests below
    for seed in ((0, 1) if v == "governed" else (0, 1, 2))
] + [
    pytest.param("disturbance", 0, 1, marks=pytest.mark.study),
    ("default", 3, 2),
    ("default", 4, 2),
    ("default", 5, 3),
    # each (variant, N) is a compilation of its own: these run with `make test-studies`
    pytest.param("printed", 3, 2, marks=pytest.mark.study),
    pytest.param("lookahead", 3, 2, marks=pytest.mark.study),
    pytest.param("lookahead", 5, 3, marks=pytest.mark.study),
]


@pytest.mark.parametrize("variant,seed,n_attackers", IDENTITY_CASES)
def test_step1_step2_timing_law_identity(variant, seed, n_attackers):
    """The identity of the module docstring, with one (deltahat_i, What_i) and one
    eta_a,i per attacker: every attacker's terms sum."""
    ctrl = VARIANTS[variant]
    plant, p_a, st, pa_dot, N1 = random_state(seed, ctrl, n_attackers)
    lhs, rhs = _identity_sides(ctrl, plant, p_a, st, pa_dot, N1)
    scale = 1.0 + abs(float(lhs))
    assert abs(float(lhs - rhs)) / scale < 1e-9, (float(lhs), float(rhs))


COMPOSITE = [name for name, c in VARIANTS.items() if c.step1 == "composite"]


@pytest.mark.parametrize("variant", COMPOSITE)
@pytest.mark.parametrize("seed", range(5))
def test_stabilising_function_gives_the_demanded_decrease(variant, seed):
    """With pdot = alpha_v, sdot = v_d and the attacker moving as the network predicts,
    V_p' = -K_e eta_e^2 - K_a eta_a^2 - deltahat r(|G_1|)   (eq 18 into 17), plus the
    lambda^2 term of D1 for the default variant."""
    ctrl = VARIANTS[variant]
    plant, p_a, st, _, _ = random_state(50 + seed, ctrl, 1 + seed % 2)
    Vp_dot, expected = _composite_decrease(ctrl, plant, p_a, st)
    assert float(Vp_dot) == pytest.approx(float(expected), rel=1e-9, abs=1e-11)


@eqx.filter_jit
def _composite_decrease(ctrl, plant, p_a, st):
    """V_p' along pdot = alpha_v, sdot = v_d, pdot_a = What^T B_a, and the decrease that
    Step 1 demands (one program: op by op it is a few hundred small compilations)."""
    vo = None if st.observer is None else st.observer.v_a_hat
    sf = ctrl.stabilising_function(KN, st.s, plant.p, p_a, st.W_hat, st.delta_hat, vo)
    d_a = jnp.linalg.norm(plant.p - p_a, axis=-1)
    v_d = KN.mission.speed(st.s, d_a)
    va_hat = ctrl.attacker_velocity_estimate(KN, plant.p, p_a, st.W_hat, vo)
    _, Vp_dot = jax.jvp(
        lambda s, p, q: barrier.composite_barrier(KN.mission, s, p, q),
        (st.s, plant.p, p_a),
        (v_d, sf.alpha_v, va_hat),
    )
    expected = -GAINS.K_e * sf.eta_e**2 - GAINS.K_a * jnp.sum(sf.eta_a**2) - jnp.sum(st.delta_hat * rows_r(sf.G_1))
    if ctrl.feedforward:
        a0 = jax.jacfwd(KN.mission.path, argnums=0)(st.s, d_a) * v_d
        lam2 = ctrl.regularisation**2
        expected = expected + lam2 * (sf.G_2 @ a0 - sf.N) / (sf.G_2 @ sf.G_2 + lam2)
    return Vp_dot, expected


def _rho(gamma, K, c):
    """max over eta of (gamma + K) eta^2 - gamma |eta|^3 / c = 4 c^2 (gamma + K)^3 / (27 gamma^2)."""
    return 4.0 * c**2 * (gamma + K) ** 3 / (27.0 * gamma**2)


@eqx.filter_jit
def _rows_and_residual(ctrl, plant, p_a, st):
    """What the row tests of D7 and D13 read, in one program (evaluated op by op, the same
    arithmetic costs a few hundred small compilations per shape): the stabilising
    function's terms' rates along sdot = sigma, pdot = alpha_v, pdot_a = vhat_a, the
    robust terms r(|G_1|) of each row, the tube barrier's gradients in s and p, the path
    tangent's norm and Step 1's residual."""
    vo, vp = st.observer.v_a_hat, st.v_a_pred
    sf = ctrl.stabilising_function(KN, st.s, plant.p, p_a, st.W_hat, st.delta_hat, vo, vp)
    va_hat = ctrl.attacker_velocity_estimate(KN, plant.p, p_a, st.W_hat, vo)
    _, terms_dot = terms_and_rate(ctrl, st.s, plant.p, p_a, vp, sf.sigma, sf.alpha_v, va_hat, va_hat)
    G1 = -jax.jacfwd(barrier.barrier_terms, argnums=3)(KN.mission, st.s, plant.p, p_a, vp, ctrl.lookahead)  # (1 + N, N, 3)
    G1_safe = jnp.sum(G1[1:], axis=0)  # the safety row's: of sum_i eta_a,i^2/2
    grad_e = jax.jacfwd(barrier.barrier_terms, argnums=(1, 2))(KN.mission, st.s, plant.p, p_a)
    w = jnp.sqrt(jnp.sum(jax.jacfwd(KN.mission.path, argnums=0)(st.s, jnp.linalg.norm(plant.p - p_a, axis=-1)) ** 2) + EPS_R**2)
    return dict(
        terms_dot=terms_dot, r_e=rows_r(G1[0]), r_a=rows_r(G1_safe), eta_e=sf.eta_e, eta_a=sf.eta_a,
        grad_s=grad_e[0][0], grad_p=grad_e[1][0], w=w, slack=sf.slack,
        R=step1_residual(ctrl, sf, st.s, plant.p, p_a, va_hat, st.delta_hat, vp),
    )


@pytest.mark.parametrize("variant", ["default", "lookahead"])  # D9's safety row is that of its look-ahead barrier
@pytest.mark.parametrize("yield_path_speed", [False, True])
@pytest.mark.parametrize("seed", range(6))
def test_per_barrier_rows_hold_and_bound_step1_as_theorem_5_1_needs(seed, yield_path_speed, variant):
    """D7: along sdot = sigma, pdot = alpha_v, pdot_a = vhat_a, the safety barrier obeys
    its row exactly as an inequality, d/dt(eta_a^2/2) <= gamma_a eta_a^2 (1 - |eta_a|/c_a)
    - deltahat r(|G_1,a|), the tracking barrier its own up to the reported slack, and the
    sum leaves Step 1 a residual R <= rho_e + rho_a + 2 eps_r deltahat + slack |row_e|,
    so that k_p V_p' <= -k_p (K_e eta_e^2 + K_a eta_a^2 + deltahat r(|G_1|)) + k_p rho':
    the form V' <= -kappa V + rho of Theorem 5.1."""
    ctrl = dataclasses.replace(VARIANTS[variant], yield_path_speed=yield_path_speed)
    n_att = 1 + seed % 3  # one, two or three attackers: one safety row for their sum
    plant, p_a, st, _, _ = random_state(300 + seed, ctrl, n_att)
    q = {k: np.asarray(v) for k, v in _rows_and_residual(ctrl, plant, p_a, st).items()}
    (g_e, g_a), (c_e, c_a) = ctrl.growth, ctrl.ceiling
    dh = np.asarray(st.delta_hat)
    r_e, r_a = float(dh @ q["r_e"]), float(dh @ q["r_a"])
    eta_e, eta_a = float(q["eta_e"]), float(np.linalg.norm(q["eta_a"]))
    Va_dot = float(np.sum(q["terms_dot"][1:]))
    Ve_dot = float(q["terms_dot"][0])
    assert Va_dot <= g_a * eta_a**2 * (1 - eta_a / c_a) - r_a + 1e-10
    grad_s, grad_p = q["grad_s"], q["grad_p"]
    g_s_col = (grad_s / float(q["w"])) ** 2 if yield_path_speed else 0.0
    row_e = float(np.sqrt(grad_p @ grad_p + g_s_col + EPS_R**2))
    slack = float(q["slack"]) * row_e
    assert Ve_dot <= g_e * eta_e**2 * (1 - abs(eta_e) / c_e) - r_e + slack + 1e-10
    R = float(q["R"])
    # the robust terms of the rows bound those of Step 1 within 2 eps_r per attacker
    bound = _rho(g_e, GAINS.K_e, c_e) + _rho(g_a, GAINS.K_a, c_a) + 2 * EPS_R * float(dh.sum()) + slack
    assert R <= bound + 1e-10, (R, bound)


@pytest.mark.parametrize("seed", [0, pytest.param(1, marks=pytest.mark.study)])  # seed 1: two attackers, a compilation of its own
def test_identity_holds_with_d13s_tube_row(seed):
    """D13 changes only the tube row's bound, so Step 1's alpha_v; the identity holds
    for any alpha_v, with D13's as with D7's."""
    ctrl = VARIANTS["tube-cbf"]
    assert ctrl == dataclasses.replace(VARIANTS["default"], tube_bound="cbf")
    plant, p_a, st, pa_dot, N1 = random_state(400 + seed, ctrl, 1 + seed)
    lhs, rhs = _identity_sides(ctrl, plant, p_a, st, pa_dot, N1)
    assert abs(float(lhs - rhs)) / (1.0 + abs(float(lhs))) < 1e-9, (float(lhs), float(rhs))


@pytest.mark.parametrize(
    "seed,variant,preference",
    [
        (0, "eta-rate", "eta"),
        pytest.param(1, "eta-rate", "eta", marks=pytest.mark.study),  # two attackers, a compilation of its own
        pytest.param(0, "eta-blend", "blend", marks=pytest.mark.study),
    ],
)
def test_identity_holds_with_d14s_preference(seed, variant, preference):
    """D14 (and D14b) change only the tracking preference, which enters Step 1's
    objective and not its rows, so the identity holds with their alpha_v as with D7's."""
    ctrl = VARIANTS[variant]
    assert ctrl == dataclasses.replace(VARIANTS["default"], preference=preference)
    plant, p_a, st, pa_dot, N1 = random_state(410 + seed, ctrl, 1 + seed)
    lhs, rhs = _identity_sides(ctrl, plant, p_a, st, pa_dot, N1)
    assert abs(float(lhs - rhs)) / (1.0 + abs(float(lhs))) < 1e-9, (float(lhs), float(rhs))


@pytest.mark.parametrize("seed", range(2))
def test_d14b_is_d1_with_lambda_scaled_by_eta_e_over_its_norm(seed):
    """D14b takes, state by state, the less regularised of D11 and D14: D14's inverse on
    grad eta_e with lambda^2 / (1 + eta_e^2). That is D7's preference with
    lambda |eta_e| / sqrt(1 + eta_e^2): D14's lambda |eta_e| near the target, D11's own
    lambda far from it."""
    d14b = VARIANTS["eta-blend"]
    plant, p_a, st, _, _ = random_state(420 + seed, d14b, 1 + seed)
    vo = st.observer.v_a_hat
    sf = d14b.stabilising_function(KN, st.s, plant.p, p_a, st.W_hat, st.delta_hat, vo)
    e = abs(float(sf.eta_e))
    lam = d14b.regularisation * e / np.sqrt(1.0 + e**2)
    d1 = dataclasses.replace(VARIANTS["default"], regularisation=lam)
    ref = d1.stabilising_function(KN, st.s, plant.p, p_a, st.W_hat, st.delta_hat, vo)
    np.testing.assert_allclose(np.asarray(sf.alpha_v), np.asarray(ref.alpha_v), rtol=1e-11, atol=1e-12)


@pytest.mark.parametrize("seed", range(2))
def test_d14_is_d1_with_lambda_scaled_by_eta_e(seed):
    """D1's inverse on the normal eta_e grad eta_e with lambda^2 is, divided by eta_e, the
    inverse on grad eta_e with lambda^2 / eta_e^2 (the attackers' authority and the
    robust term divide alike). So D14 with lambda equals D7's preference with
    lambda |eta_e|, state by state: a check of D14's gradients of eta_e and of its robust
    term r(|G_1,e|) / eta_e written without the division."""
    d14 = VARIANTS["eta-rate"]
    plant, p_a, st, _, _ = random_state(420 + seed, d14, 1 + seed)
    vo = st.observer.v_a_hat
    sf = d14.stabilising_function(KN, st.s, plant.p, p_a, st.W_hat, st.delta_hat, vo)
    lam = d14.regularisation * abs(float(sf.eta_e))
    assert 0.01 < lam < 100.0
    d1 = dataclasses.replace(VARIANTS["default"], regularisation=lam)
    ref = d1.stabilising_function(KN, st.s, plant.p, p_a, st.W_hat, st.delta_hat, vo)
    np.testing.assert_allclose(np.asarray(sf.alpha_v), np.asarray(ref.alpha_v), rtol=1e-11, atol=1e-12)


def test_d14_removes_the_jump_of_step1s_answer_at_the_target():
    """What D14 answers (docs/deviations.md, D14): D1's regularisation on eta_e grad eta_e,
    lambda^2 / eta_e^2 on grad eta_e, takes the tracking preference back to a0 within
    |eta_e| < lambda / |grad eta_e| (a few mm of d_e) of the target, and with it D7's
    tube row turns active with its normal's sign. Across the target Step 1's answer then
    has a Jacobian in p, which Step 2 feeds into u as H_p v, 60 times its size on either
    side. With D14 it stays as it is on either side, and the tube row stays slack. The
    vehicle on a line through the path point at s = 12, an attacker 3 m off closing at
    1.2 m/s."""
    s = jnp.asarray(12.0)
    p_d0 = KN.mission.path(s, jnp.array([3.0]))
    u = jnp.array([0.3, -0.5, 0.8]) / jnp.linalg.norm(jnp.array([0.3, -0.5, 0.8]))
    w = jnp.cross(u, E_Z) / jnp.linalg.norm(jnp.cross(u, E_Z))
    p_a = (p_d0 + 3.0 * w)[None]
    va = jnp.array([[-1.0, 0.5, 0.3]])
    W, dh = jnp.zeros((1, KN.design.rbf.n, 3)), jnp.zeros(1)
    r = jnp.linspace(0.07, 0.13, 241)  # d_e through 2 eps = 0.1 m

    @eqx.filter_jit
    def scan(ctrl):
        def at(r_):
            p = p_d0 + r_ * u
            sf = ctrl.stabilising_function(KN, s, p, p_a, W, dh, va)
            H_p = jax.jacfwd(lambda q: ctrl.stabilising_function(KN, s, q, p_a, W, dh, va).alpha_v)(p)
            return jnp.linalg.norm(H_p, 2), sf.eta_e, sf.slack

        return jax.vmap(at)(r)

    H_d1, eta, slack_d1 = (np.asarray(x) for x in scan(VARIANTS["default"]))
    H_d14, eta_14, slack_d14 = (np.asarray(x) for x in scan(VARIANTS["eta-rate"]))
    assert eta.min() < -1.0 and eta.max() > 0.3  # the line crosses the target
    np.testing.assert_allclose(eta_14, eta)  # the same states (the preference is not in eta_e)
    ends = max(H_d1[0], H_d1[-1])
    assert H_d1.max() > 30.0 * ends and abs(eta[H_d1.argmax()]) < 0.05  # the jump, at the target
    assert slack_d1.max() > 0.01  # D7's tube row active there
    assert H_d14.max() <= 1.01 * max(H_d14[0], H_d14[-1])  # no jump
    assert slack_d14.max() < 1e-3


@pytest.mark.parametrize("seed", range(6))
def test_d13s_tube_row_holds_and_bounds_step1_as_theorem_5_1_needs(seed):
    """D13: along sdot = sigma, pdot = alpha_v, pdot_a = vhat_a the tube barrier obeys
    its CBF row, d/dt(eta_e^2/2) <= gamma_e (c_e^2 - eta_e^2)/2 - deltahat r(|G_1,e|), up
    to the reported slack; the safety row is D7's; and Step 1's residual is bounded,
    R <= (K_e - gamma_e/2) eta_e^2 + gamma_e c_e^2/2 + rho_a + 2 eps_r deltahat + slack,
    which on |eta_e| <= c_e is at most rho_e' = gamma_e c_e^2/2 + max(0, K_e - gamma_e/2) c_e^2
    (docs/deviations.md, D13): the form V' <= -kappa V + rho of Theorem 5.1."""
    ctrl = VARIANTS["tube-cbf"]
    n_att = 1 + seed % 3
    plant, p_a, st, _, _ = random_state(300 + seed, ctrl, n_att)
    q = {k: np.asarray(v) for k, v in _rows_and_residual(ctrl, plant, p_a, st).items()}
    (g_e, g_a), (c_e, c_a) = ctrl.growth, ctrl.ceiling
    dh = np.asarray(st.delta_hat)
    r_e, r_a = float(dh @ q["r_e"]), float(dh @ q["r_a"])
    eta_e, eta_a = float(q["eta_e"]), float(np.linalg.norm(q["eta_a"]))
    assert float(np.sum(q["terms_dot"][1:])) <= g_a * eta_a**2 * (1 - eta_a / c_a) - r_a + 1e-10
    row_e = float(np.sqrt(q["grad_p"] @ q["grad_p"] + EPS_R**2))
    slack = float(q["slack"]) * row_e
    assert float(q["terms_dot"][0]) <= 0.5 * g_e * (c_e**2 - eta_e**2) - r_e + slack + 1e-10
    R = float(q["R"])
    K_e = float(GAINS.K_e)
    bound = (K_e - g_e / 2) * eta_e**2 + g_e * c_e**2 / 2 + _rho(g_a, GAINS.K_a, c_a) + 2 * EPS_R * float(dh.sum()) + slack
    assert R <= bound + 1e-10, (R, bound)
    if abs(eta_e) <= c_e:
        rho_e = g_e * c_e**2 / 2 + max(0.0, K_e - g_e / 2) * c_e**2
        assert bound <= rho_e + _rho(g_a, GAINS.K_a, c_a) + 2 * EPS_R * float(dh.sum()) + slack + 1e-10


def test_per_barrier_gives_up_the_tube_not_safety_when_the_two_conflict():
    """p_d between the vehicle and the attacker, the vehicle 5 cm inside Omega_H and
    0.3 m outside Omega_a, the attacker closing at 3 m/s: backing away leaves the tube,
    staying lets the attacker in. The safety row binds and holds with equality; the
    tracking row is what yields (slack > 0)."""
    ctrl = VARIANTS["default"]
    mission = KN.mission
    s = jnp.asarray(10.0)
    tangent = jax.jacfwd(mission.p_d, argnums=0)(s, jnp.asarray(3.0))
    u = jnp.cross(tangent, jnp.array([0.0, 0.0, 1.0]))
    u = u / jnp.linalg.norm(u)  # across the path
    h = float(mission.Omega_a(s)) + 0.3
    d_a = jnp.asarray(3.0)
    for _ in range(50):  # make p_d(s, d_a), Omega_H(s, d_a) and d_a consistent
        p_d = mission.p_d(s, d_a)
        r = mission.Omega_H(s, d_a) - 0.05
        p = p_d - r * u
        p_a = p + h * u
        d_a = jnp.linalg.norm(p - p_a)
    n = SC.design.rbf.n
    p_a = p_a[None]
    st = CompositeBarrierState(
        s=s, sdot=jnp.asarray(1.0), W_hat=jnp.zeros((1, n, 3)), delta_hat=jnp.zeros(1),
        mu_m_hat=jnp.asarray(0.0), attitude=_attitude_init(ctrl),
        observer=ObserverState(p_a_hat=p_a, v_a_hat=-3.0 * u[None], a_a_hat=jnp.zeros((1, 3))),
    )
    vo = st.observer.v_a_hat
    sf = ctrl.stabilising_function(KN, st.s, p, p_a, st.W_hat, st.delta_hat, vo)
    _, (_, Va_dot) = jax.jvp(
        lambda s_, p_, q: barrier.barrier_terms(mission, s_, p_, q), (s, p, p_a), (sf.sigma, sf.alpha_v, vo)
    )
    g_a, c_a = ctrl.growth[1], ctrl.ceiling[1]
    eta_a = float(sf.eta_a[0])
    assert float(Va_dot) == pytest.approx(g_a * eta_a**2 * (1 - eta_a / c_a), rel=1e-8)
    assert float(sf.slack) > 0.1, float(sf.slack)
    assert float(sf.alpha_v @ u) < -1.0  # it backs away from the closing attacker


def test_matrix_form_equals_kronecker_form_of_the_network_term():
    """G_1^T What^T B_a = (B_a (x) G_1)^T vec(What^T): the paper's (G_1 (x) B_a) must
    read (B_a (x) G_1) under w_a = vec(W_a^T) (docs/deviations.md)."""
    r = np.random.default_rng(3)
    W = r.normal(size=(3, 3))
    G1, B = r.normal(size=3), r.normal(size=3)
    vecWT = W.T.reshape(-1, order="F")  # column-stacking vec of W^T
    assert G1 @ W.T @ B == pytest.approx(np.kron(B, G1) @ vecWT)
    assert not np.isclose(G1 @ W.T @ B, np.kron(G1, B) @ vecWT)


@pytest.mark.parametrize("variant", ["weighted", "regularised"])  # the variants that learn What
def test_adaptive_weight_law_is_eq30_in_matrix_form(variant):
    """What' = -n_wa B_a c^T - sigma_wa What with c = k_p G_1 - H_a^T z_v - z_s v_d,da e_a
    (k_p = 1 as printed; D4 weights the G_1 term)."""
    ctrl = VARIANTS[variant]
    plant, p_a, st, _, _ = random_state(7, ctrl, 2)
    out = _call(ctrl, plant, p_a, st)
    sf = ctrl.stabilising_function(KN, st.s, plant.p, p_a, st.W_hat, st.delta_hat)
    E_a = plant.p - p_a
    d_a = jnp.linalg.norm(E_a, axis=-1)
    vd_da = jax.grad(KN.mission.speed, argnums=1)(st.s, d_a)  # (N,): through the nearest-threat distance
    H_a = -jax.jacfwd(lambda q: ctrl.stabilising_function(KN, st.s, plant.p, q, st.W_hat, st.delta_hat).alpha_v)(p_a)
    z_v = plant.v - sf.alpha_v
    z_s = st.sdot - KN.mission.speed(st.s, d_a)
    for i in range(2):  # attacker i's own network, What_i' = -n_wa B_a(Z_a,i) c_i^T - sigma_wa What_i
        c = ctrl.k_p(KN) * sf.G_1[i] - H_a[:, i].T @ z_v - z_s * vd_da[i] * E_a[i] / d_a[i]
        expected = -GAINS.n_wa * jnp.outer(SC.design.rbf.basis(E_a[i]), c) - GAINS.sigma_wa * st.W_hat[i]
        np.testing.assert_allclose(out.state_dot.W_hat[i], expected, rtol=1e-10, atol=1e-12)


def test_printed_and_default_variants_are_named():
    assert CompositeBarrier.printed().variant == "printed"
    assert CompositeBarrier().variant == "default"
    assert CompositeBarrier.regularised().variant == "regularised"
    assert CompositeBarrier(regularisation=0.5).variant == "custom"


def test_barrier_weight_of_the_default_is_K_v_K_e_eps_squared():
    """D4: k_p = K_v K_e eps^2, so that the velocity-loop mode near d_e = 2 eps,
    s^2 + (K_v + K_e) s + K_v K_e + k_p / eps^2, has damping ratio
    (K_v + K_e) / (2 sqrt(2 K_v K_e)) >= 1/sqrt(2) whatever the gains."""
    k_p = float(CompositeBarrier().k_p(KN))
    assert k_p == pytest.approx(float(GAINS.K_v * GAINS.K_e * KN.mission.eps**2), rel=1e-15)
    assert float(CompositeBarrier.regularised().k_p(KN)) == 1.0
    K_v, K_e, eps = float(GAINS.K_v), float(GAINS.K_e), float(KN.mission.eps)
    stiffness = K_v * K_e + k_p / eps**2
    zeta = (K_v + K_e) / (2.0 * np.sqrt(stiffness))
    assert zeta >= 1.0 / np.sqrt(2.0)
    # the linearisation: the barrier's curvature at its minimum d_e = 2 eps is 1/eps^2
    mission = KN.mission
    s, p_a = jnp.asarray(3.0), jnp.array([1e4, 1e4, -1e4])  # far: p_d(s, d_a) barely moves with p
    d_a = jnp.linalg.norm(p_a)
    direction = jnp.array([0.6, 0.0, 0.8])

    def V_along(x):  # V_p along a ray from p_d, at distance 2 eps + x
        p = mission.p_d(s, d_a) + (2 * mission.eps + x) * direction
        geo = barrier.geometry(mission, s, p, p_a)
        return 0.5 * barrier.eta_e(geo.d_e, geo.Omega_H, mission.eps) ** 2

    curvature = float(jax.grad(jax.grad(V_along))(0.0))
    assert curvature == pytest.approx(1.0 / eps**2, rel=1e-3)


# --- D11: the tracking preference regularised by the attackers' authority ----------


def _aligned_state(s=3.84, beyond=0.52, d_e=1.6, side=0.0):
    """The paper's mission with the path point on the line from the vehicle to the
    attacker, ``beyond`` m short of the attacker and ``d_e`` m from the vehicle (the
    geometry where issue-sweep run 19 stopped under D10 without D11); ``side`` m moves
    the attacker off that line."""
    u = jnp.array([-0.67, -0.12, -0.73])
    u = u / jnp.linalg.norm(u)
    t = jnp.cross(u, jnp.array([0.0, 0.0, 1.0]))
    t = t / jnp.linalg.norm(t)
    d_a = jnp.sqrt((d_e + beyond) ** 2 + side**2)
    p_d = KN.mission.path(jnp.asarray(s), d_a[None])
    p = p_d + d_e * u
    p_a = (p_d - beyond * u + side * t)[None]
    return jnp.asarray(s), p, p_a


def _tube_gradients(s, p, p_a):
    """``G_2,e = grad_p (eta_e^2/2)`` and ``G_1,e = -grad_{p_a} (eta_e^2/2)``."""
    tube = lambda p_, pa_: barrier.barrier_terms(KN.mission, s, p_, pa_)[0]
    G2, dpa = jax.grad(tube, argnums=(0, 1))(p, p_a)
    return G2, -dpa


def test_the_vehicle_loses_its_authority_over_the_tube_where_the_path_point_lies_towards_the_attacker():
    """The cause D11 answers. Moving towards p_d lowers d_e but, when the attacker lies
    beyond p_d, also lowers d_a, and the paper's tube narrows as d_a falls
    (Omega_H = ... - 4.5/d_a): the two effects on eta_e cancel in grad_p, not in
    grad_{p_a}. So the attacker moves the tube barrier several times more than the
    vehicle can, and D7's preference, which compensates the attacker's share
    G_1,e^T vhat_a, asks for a velocity of that ratio times the attacker's speed. With
    the attacker well off that line the vehicle keeps its authority."""
    G2, G1 = _tube_gradients(*_aligned_state(side=0.2))
    assert float(jnp.linalg.norm(G1)) > 3.0 * float(jnp.linalg.norm(G2))
    G2, G1 = _tube_gradients(*_aligned_state(beyond=-0.5, side=2.0))
    assert float(jnp.linalg.norm(G1)) < float(jnp.linalg.norm(G2))


@pytest.mark.parametrize("mu", [0.25, 1.0, 4.0])
def test_the_authority_regularised_preference_compensates_at_most_half_the_attackers_speed(mu):
    """D11: alpha = a0 + G (n - G^T a0) / (|G|^2 + lambda^2 + mu |G_1|^2). Its part that
    answers the attackers' share n = G_1^T vhat_a has norm
    |G| |G_1^T vhat_a| / (|G|^2 + lambda^2 + mu |G_1|^2) <= |vhat_a| / (2 sqrt(mu))
    (Cauchy-Schwarz, then 2 sqrt(mu) |G| |G_1| <= |G|^2 + mu |G_1|^2), however large the
    attackers' authority |G_1| / |G|; without D11 (mu = 0) it grows with that ratio."""
    ctrl = dataclasses.replace(CompositeBarrier(), attacker_authority=mu)
    rng = np.random.default_rng(11)
    worst_with, worst_without = 0.0, 0.0
    for _ in range(200):
        G = rng.normal(size=3) * 10.0 ** rng.uniform(-2, 1)
        G_1 = rng.normal(size=6) * 10.0 ** rng.uniform(-2, 2)  # two attackers' blocks side by side
        v = rng.normal(size=6)
        n = G_1 @ v
        a = ctrl._d1(jnp.zeros(3), jnp.asarray(G), jnp.asarray(n), mu * (G_1 @ G_1))
        worst_with = max(worst_with, float(jnp.linalg.norm(a)) / np.linalg.norm(v))
        a0 = ctrl._d1(jnp.zeros(3), jnp.asarray(G), jnp.asarray(n))
        worst_without = max(worst_without, float(jnp.linalg.norm(a0)) / np.linalg.norm(v))
    assert worst_with <= 0.5 / np.sqrt(mu) + 1e-12
    assert worst_without > 2.0 / np.sqrt(mu)


def test_d11_lowers_the_acceleration_the_attackers_motion_asks_and_nothing_where_it_is_far():
    """Near the aligned geometry (the attacker 0.2 m off the line, climbing at the vehicle
    at 1.5 m/s, as in run 19) the velocity reference's rate along the attacker's motion,
    |H_a vhat_a|, which (24) feeds forward into u, is a third lower with D11 (the tube
    row, not the preference, then answers the attacker's share: the slack grows). With
    the attacker far (|G_1,e| ~ 0) the reference is D1-D8's to round-off."""
    new, old = CompositeBarrier(), CompositeBarrier.disturbance_observed()
    assert new.attacker_authority == 1.0 and old.attacker_authority == 0.0
    s, p, p_a = _aligned_state(side=0.2)
    va = jnp.array([[0.0, 0.0, -1.5]])
    W, dh = jnp.zeros((1, KN.design.rbf.n, 3)), jnp.zeros(1)

    @eqx.filter_jit
    def jac(ctrl, q):
        return jax.jacfwd(lambda q_: ctrl.stabilising_function(KN, s, p, q_, W, dh, va).alpha_v)(q)

    def rate(ctrl, q):
        return float(jnp.linalg.norm(jac(ctrl, q).reshape(3, 3) @ va[0]))

    assert rate(new, p_a) < 0.75 * rate(old, p_a)
    far = p_a + jnp.array([[0.0, 0.0, 60.0]])
    np.testing.assert_allclose(
        new.stabilising_function(KN, s, p, far, W, dh, va).alpha_v,
        old.stabilising_function(KN, s, p, far, W, dh, va).alpha_v,
        rtol=1e-6,
        atol=1e-9,
    )
