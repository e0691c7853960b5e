"""Contact modes from evidence (castigliano.modes): the evidence formula, the HMM, the policies."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pandas as pd
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from numba import njit
from scipy import integrate
from scipy.stats import multivariate_normal

import castigliano as cg
from castigliano import bench
from castigliano import modes as MD
from castigliano.pipeline import estimate_log
from castigliano.results import Status
from tolerances import EXACT, FD, SOLVER, rel_err


def _obs(y, H, R, prior_var) -> MD.Observations:  # type: ignore[no-untyped-def]
    S = y.shape[0]
    return MD.Observations(y, H, R, prior_var, tuple(f"r{i}" for i in range(y.shape[1])), np.ones(S, dtype=bool))


def test_evidence_is_the_gaussian_marginal_of_scipy() -> None:
    rng = np.random.default_rng(1)
    S, n_y, k, d = 5, 4, 2, 2
    H = rng.normal(size=(S, n_y, k * d))
    A = rng.normal(size=(S, n_y, n_y))
    R = A @ np.swapaxes(A, 1, 2) + 0.5 * np.eye(n_y)
    y = rng.normal(size=(S, n_y)) * 3
    pv = rng.uniform(0.5, 4.0, k * d)
    modes = MD.enumerate_modes(k)
    ev = MD.dynamic_log_evidence(_obs(y, H, R, pv), modes)
    for s in range(S):
        for i, m in enumerate(modes):
            cols = np.repeat(m, d)
            C = R[s] + H[s][:, cols] @ np.diag(pv[cols]) @ H[s][:, cols].T
            assert abs(ev[s, i] - multivariate_normal(np.zeros(n_y), C).logpdf(y[s])) < 1e-10


def test_evidence_equals_the_integral_over_the_unknown_wrench() -> None:
    """p(y | m) = ∫ N(y; H w, R) N(w; 0, P) dw, by quadrature for one contact with one component."""
    H = np.array([[[1.3], [-0.4]]])
    R = np.array([[[0.7, 0.2], [0.2, 0.5]]])
    y = np.array([[2.0, -0.3]])
    pv = np.array([2.5])
    ev = MD.dynamic_log_evidence(_obs(y, H, R, pv), np.array([[True]]))[0, 0]

    def integrand(w: float) -> float:
        return float(
            multivariate_normal(H[0, :, 0] * w, R[0]).pdf(y[0])
            * math.exp(-0.5 * w * w / pv[0])
            / math.sqrt(2 * math.pi * pv[0])
        )

    val, _ = integrate.quad(integrand, -40, 40, epsabs=1e-14, epsrel=1e-12)
    assert abs(ev - math.log(val)) < FD


def test_unilateral_evidence_equals_the_half_normal_integral() -> None:
    """(E1') for one contact with a normal force only: p(y | m) = ∫_0^∞ N(y; H f, R) 2 N(f; 0, P) df,
    by quadrature; a contact the data would have pull (f < 0) loses against the Gaussian marginal."""
    H = np.array([[[1.3], [-0.4]], [[-1.3], [0.4]]])
    R = np.tile(np.array([[0.7, 0.2], [0.2, 0.5]]), (2, 1, 1))
    y = np.array([[2.0, -0.3], [2.0, -0.3]])  # the second sample needs f < 0
    pv = np.array([2.5])
    obs = MD.Observations(y, H, R, pv, ("r0", "r1"), np.ones(2, dtype=bool), np.array([-1]), np.array([0.0]))
    ev = MD.dynamic_log_evidence(obs, np.array([[True]]))[:, 0]
    gauss = MD.dynamic_log_evidence(_obs(y, H, R, pv), np.array([[True]]))[:, 0]
    for s in range(2):

        def integrand(f: float, s: int = s) -> float:
            return float(
                multivariate_normal(H[s, :, 0] * f, R[s]).pdf(y[s])
                * 2.0
                * math.exp(-0.5 * f * f / pv[0])
                / math.sqrt(2 * math.pi * pv[0])
            )

        val, _ = integrate.quad(integrand, 0.0, 40.0, epsabs=1e-16, epsrel=1e-12)
        assert abs(ev[s] - math.log(val)) < FD
    assert ev[0] > gauss[0] and ev[1] < gauss[1] - 1.0


def test_wrench_cone_from_friction_and_sole(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """Tangential forces scale with μ, moments with the sole's reach; point contacts carry no moment."""
    from quadruped import write_quadruped

    model = cg.load_model("exo2d")
    normal, ratio = MD.wrench_cone(model)
    comps = model.wrench_components  # Fx, Fz, My
    for c, ct in enumerate(model.contacts):
        base = c * len(comps)
        assert normal[base + comps.index("Fz")] == -1 and (normal[base : base + len(comps)] != -1).sum() == 2
        assert ratio[base + comps.index("Fx")] == ct.friction
        assert abs(ratio[base + comps.index("My")] - np.abs(np.asarray(ct.sole)[:, 0]).max()) < EXACT
    quad = cg.load_model(write_quadruped(tmp_path, kind="point", friction=0.6))
    normal, ratio = MD.wrench_cone(quad)
    comps = quad.wrench_components
    for j, name in enumerate(comps):
        r = ratio[j :: len(comps)]
        assert np.all(r == (0.6 if name in ("Fx", "Fy") else 0.0))


def test_likelihood_weights_count_independent_samples() -> None:
    assert MD.independent_fraction(50.0, 1000.0) == pytest.approx(0.1)
    assert MD.independent_fraction(6.0, 1000.0) == pytest.approx(0.012)
    assert MD.independent_fraction(600.0, 1000.0) == 1.0 and MD.independent_fraction(None, 1000.0) == 1.0
    with pytest.raises(cg.InputError):
        MD.ModeOptions(kinematics_cutoff_hz=0.0)


@pytest.mark.parametrize("lifted", [None, 0])
def test_quadruped_modes(tmp_path, lifted) -> None:  # type: ignore[no-untyped-def]
    """A spatial quadruped on point feet (16 modes): the SEA loads of a split on all four feet, or on
    three with one foot resting unloaded on the ground, give that mode."""
    from quadruped import standing_configuration, write_quadruped

    model = cg.load_model(write_quadruped(tmp_path, kind="point"))
    q = standing_configuration(model)
    z = np.zeros(model.nv)
    names = list(model.contact_names)
    on = [n for i, n in enumerate(names) if i != lifted]
    est = cg.EnergyEstimator(model).estimate(q, z, z, contacts=on)
    defl = np.array([e.law.deflection(est.spring_load[i]) for i, e in enumerate(model.elements)], dtype=float)
    S = 50
    cm = MD.contact_modes(model, np.tile(q, (S, 1)), np.zeros((S, model.nv)), np.zeros((S, model.nv)), 1000.0,
                          np.tile(defl, (S, 1)))  # fmt: skip
    assert cm.modes.shape == (16, 4) and np.allclose(cm.posterior.sum(axis=1), 1.0)
    want = np.array([n in on for n in names])
    assert (cm.active == want).all(), cm.labels[int(cm.map_mode[0])]


def _brute_force(loglik: np.ndarray, T: np.ndarray, prior: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    S, M = loglik.shape
    lik = np.exp(loglik)
    post = np.zeros((S, M))
    filt = np.zeros((S, M))
    for path in itertools.product(range(M), repeat=S):
        p = prior[path[0]] * lik[0, path[0]]
        for t in range(1, S):
            p *= T[path[t - 1], path[t]] * lik[t, path[t]]
        post[np.arange(S), path] += p
    post /= post.sum(axis=1, keepdims=True)
    for t in range(S):  # filtered: paths over the first t + 1 samples
        for path in itertools.product(range(M), repeat=t + 1):
            p = prior[path[0]] * lik[0, path[0]]
            for u in range(1, t + 1):
                p *= T[path[u - 1], path[u]] * lik[u, path[u]]
            filt[t, path[t]] += p
        filt[t] /= filt[t].sum()
    return filt, post


def test_forward_backward_equals_the_enumeration_of_paths() -> None:
    rng = np.random.default_rng(3)
    S, M = 6, 3
    loglik = rng.normal(size=(S, M)) * 2
    T = rng.uniform(0.1, 1.0, (M, M))
    T /= T.sum(axis=1, keepdims=True)
    prior = np.array([0.2, 0.5, 0.3])
    filt, post = MD.forward_backward(loglik, T, prior)
    bf, bp = _brute_force(loglik, T, prior)
    assert rel_err(post, bp) < EXACT * 100
    assert rel_err(filt, bf) < EXACT * 100
    f = MD.ModeFilter(T, prior)  # the streaming filter is the forward pass
    assert rel_err(np.array([f.step(r) for r in loglik]), bf) < EXACT * 100


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.integers(1, 40),
    st.integers(1, 4),
    st.floats(1e-6, 0.5),
    st.integers(0, 2**31 - 1),
    st.floats(0.0, 1e4),
)
def test_hmm_probabilities_sum_to_one_without_nan(S: int, k: int, p: float, seed: int, scale: float) -> None:
    rng = np.random.default_rng(seed)
    modes = MD.enumerate_modes(k)
    T = MD.transition_matrix(modes, p)
    assert np.allclose(T.sum(axis=1), 1.0)
    ll = rng.normal(size=(S, len(modes))) * scale
    ll[rng.uniform(size=ll.shape) < 0.1] = -np.inf  # impossible modes, whole impossible rows too
    ll[rng.uniform(size=ll.shape) < 0.05] = np.nan  # missing evidence
    filt, post = MD.forward_backward(ll, T)
    for P in (filt, post):
        assert np.isfinite(P).all() and (P >= 0).all() and (P <= 1 + 1e-12).all()
        assert np.allclose(P.sum(axis=1), 1.0)


def test_mode_enumeration_and_its_cap() -> None:
    m = MD.enumerate_modes(2)
    assert m.tolist() == [[False, False], [True, False], [False, True], [True, True]]
    assert MD.enumerate_modes(4).shape == (16, 4)
    big = MD.enumerate_modes(10, max_modes=64)  # at most 2 contacts (1 + 10 + 45 = 56), plus all ten
    assert big.shape == (57, 10) and big.sum(axis=1).max() == 10 and np.sort(big.sum(axis=1))[-2] == 2
    assert len({r.tobytes() for r in big}) == len(big)
    idx = MD.mode_index(m, np.array([[True, True], [False, False], [False, True]]))
    assert idx.tolist() == [3, 0, 2]


def test_switch_probability_per_sample() -> None:
    assert abs(MD.switch_probability(2.0, 1000.0) - (1 - math.exp(-2e-3))) < EXACT
    with pytest.raises(cg.InputError):
        MD.transition_matrix(MD.enumerate_modes(2), 0.0)
    with pytest.raises(cg.InputError):
        MD.ModeOptions(switch_rate_hz=-1.0)
    with pytest.raises(cg.InputError):
        MD.ModeOptions(max_modes=1)


def _static(model: cg.RobotModel, loads: str, q: np.ndarray | None = None):  # type: ignore[no-untyped-def]
    """A static double stance (exo2d by default) with the measured deflections of the energy split
    ('both') or of all the weight on the right foot ('right'), through the SEA laws."""
    from conftest import stance_q

    q = stance_q(model, (0.0, 0.88, 0.0), -0.1, 0.1) if q is None else q
    z = np.zeros(model.nv)
    est = cg.EnergyEstimator(model).estimate(q, z, z, contacts=["left", "right"] if loads == "both" else ["right"])
    defl = np.array([e.law.deflection(est.spring_load[i]) for i, e in enumerate(model.elements)], dtype=float)
    defl[[not e.encoder for e in model.elements]] = np.nan
    S = 50
    return np.tile(q, (S, 1)), np.zeros((S, model.nv)), np.zeros((S, model.nv)), np.tile(defl, (S, 1))


@pytest.mark.parametrize("loads", ["both", "right"])
def test_the_measured_loads_decide_single_or_double_stance(model: cg.RobotModel, loads: str) -> None:
    """Both soles on the ground (kinematics cannot tell): the SEA loads say which foot carries."""
    Q, QD, QDD, defl = _static(model, loads)
    cm = MD.contact_modes(model, Q, QD, QDD, 1000.0, defl)
    want = [True, True] if loads == "both" else [False, True]
    assert (cm.active == want).all()
    assert np.allclose(cm.posterior.sum(axis=1), 1.0)
    # without the encoders the dynamics cannot tell, the kinematics (both feet down) decide
    cm0 = MD.contact_modes(model, Q, QD, QDD, 1000.0, None)
    assert (cm0.active == [True, True]).all()


@pytest.mark.parametrize("loads", ["both", "right"])
def test_spatial_biped_modes(tmp_path, loads: str) -> None:  # type: ignore[no-untyped-def]
    """The same on a spatial biped from a URDF (free flyer, 6 SEAs per leg, 6D foot wrenches)."""
    from biped import stance_configuration, write_biped

    model = cg.load_model(write_biped(tmp_path))
    q = stance_configuration(model, knee=0.5, lean=0.03, step=0.1)
    Q, QD, QDD, defl = _static(model, loads, q)
    cm = MD.contact_modes(model, Q, QD, QDD, 1000.0, defl)
    assert cm.observation_rows[:6] == tuple(f"base.{i}" for i in range(6)) and len(cm.observation_rows) == 18
    want = [True, True] if loads == "both" else [False, True]
    assert (cm.active == want).all() and np.allclose(cm.posterior.sum(axis=1), 1.0)


def test_a_foot_in_the_air_is_not_in_contact(model: cg.RobotModel) -> None:
    Q, QD, QDD, _ = _static(model, "right")
    ground = float(cg.Dynamics(model)(Q[0], QD[0], QDD[0]).contact_position[0, 2])
    cm = MD.contact_modes(model, Q, QD, QDD, 1000.0, None, MD.ModeOptions(ground_height=ground))
    assert (cm.kinematic_contact_probability > 0.5).all()
    opts = MD.ModeOptions(ground_height=ground - 0.03)  # the same feet seen 3 cm above the ground
    cm = MD.contact_modes(model, Q, QD, QDD, 1000.0, None, opts)
    assert (cm.kinematic_contact_probability < 1e-3).all()
    bad, _ = MD.contact_flag_check(cm, np.ones((Q.shape[0], 2), dtype=bool), 1e-3)
    assert bad.all()


# -- the pipeline on a short simulated step ---------------------------------------------------------------
@pytest.fixture(scope="module")
def short_step(model: cg.RobotModel) -> pd.DataFrame:
    """A short bench step (1 kHz, test_bench's ``step_run``): the right foot unloads, lifts 3 cm,
    lands and reloads; the rows from 0.4 s before lift-off to 0.4 s after touchdown."""
    cyc = bench.StepCycle("right", 0.3, unload=1.0, lift=0.6, hold=0.3, lower=0.6, load=1.0, height=0.03)
    sc = bench.Scenario("modes-test", "test: one short step", {"left": 0.0, "right": 0.0}, (0.04, 0.87, 0.05),
                        steps=(cyc,), duration=cyc.end + 0.3, settle=2.0)  # fmt: skip
    log = bench.simulate(model, sc, seed=5).log
    off = np.flatnonzero(log["true.contact.right"].to_numpy() < 0.5)
    return log.iloc[max(off[0] - 400, 0) : off[-1] + 400].reset_index(drop=True)


def test_detect_without_flags_follows_the_plates(model: cg.RobotModel, short_step: pd.DataFrame) -> None:
    log = short_step.drop(columns=["contact.left", "contact.right"])
    run = estimate_log(log, model, "energy", contacts="detect", odometry=False)
    t = run.table
    assert len(t) == len(log) and {"contact.left.p", "contact.right.p", "contact_mode"} <= set(t.columns)
    assert ((t["contact.right.p"] >= 0) & (t["contact.right.p"] <= 1)).all()
    plates = np.stack([log[f"meas.{c}.Fz"].to_numpy() > 20.0 for c in ("left", "right")], axis=1)
    assert plates[:, 1].mean() < 0.9  # the step is in the slice
    agree = (run.signals.contacts == plates).all(axis=1)
    assert agree.mean() > 0.97
    # check on a log without flags runs as detect
    run2 = estimate_log(log, model, "energy", contacts="check", odometry=False)
    assert (run2.signals.contacts == run.signals.contacts).all()


def test_check_flags_contradicting_rows(model: cg.RobotModel, short_step: pd.DataFrame) -> None:
    log = short_step.copy()
    clean = estimate_log(log, model, "energy", contacts="check", odometry=False).table
    loaded = np.flatnonzero(log["meas.right.Fz"].to_numpy() > 150)
    rows = loaded[len(loaded) // 2 - 40 : len(loaded) // 2 + 40]  # 0.16 s of a loaded right foot flagged off
    log.loc[rows, "contact.right"] = 0.0
    run = estimate_log(log, model, "energy", contacts="check", odometry=False)
    st_ = run.table["energy.status"].to_numpy()
    mis = (st_ & int(Status.CONTACT_MISMATCH)) != 0
    assert mis[rows].mean() > 0.9 and not run.table["energy.ok"].to_numpy()[rows[mis[rows]]].any()
    clean_mis = (clean["energy.status"].to_numpy() & int(Status.CONTACT_MISMATCH)) != 0
    assert clean_mis.mean() < 0.02  # the bench's own flags are (nearly) never contradicted
    assert "CONTACT_MISMATCH" in run.summary()
    trust = estimate_log(log, model, "energy", contacts="trust", odometry=False).table
    assert "contact_mode" not in trust.columns and not (trust["energy.status"] & int(Status.CONTACT_MISMATCH)).any()
    with pytest.raises(cg.InputError):
        estimate_log(log, model, "energy", contacts="maybe", odometry=False)


def test_the_smoother_in_blocks_equals_the_whole_log():
    """Forward over blocks carrying the last alpha, backward over them in reverse carrying the
    first beta: the same filtered and smoothed probabilities as one forward-backward pass."""
    from castigliano.modes import _backward_block, _forward_block, _likelihoods, forward_backward, posterior

    rng = np.random.default_rng(3)
    M, S = 4, 1000
    ll = rng.normal(0.0, 3.0, (S, M))
    ll[200:260, :] = -np.inf  # rows where every mode is impossible
    ll[500] = np.nan
    T = np.full((M, M), 0.01) + np.eye(M) * (1 - 0.01 * M)
    filt, post = forward_backward(ll, T)
    L = _likelihoods(np.where(np.isnan(ll), 0.0, ll))
    cuts = [0, 1, 137, 199, 200, 261, 500, 501, 999, S]
    alpha = np.empty((S, M))
    prev, first = np.full(M, 1.0 / M), True
    for a, b in itertools.pairwise(cuts):
        alpha[a:b] = _forward_block(L[a:b], T, prev, first)
        prev, first = alpha[b - 1].copy(), False
    beta = np.empty((S, M))
    for a, b in reversed(list(itertools.pairwise(cuts))):
        nxt = min(b, S - 1)
        beta[a:b] = _backward_block(L[a:b], T, L[nxt], beta[nxt] if b < S else np.ones(M), b == S)
    assert np.array_equal(alpha, filt)
    assert np.array_equal(posterior(alpha, beta), post)


def test_the_compiled_gaussian_evidence_equals_the_dense_formula():
    """``_gaussian_evidence`` (one compiled Cholesky per sample) against numpy's batched Cholesky and
    solves of ``C = R + H P Hᵀ``; a covariance that is not positive definite gives ``−inf``."""
    from castigliano.modes import _gaussian_evidence

    rng = np.random.default_rng(4)
    S, n, c = 200, 9, 6
    A = rng.normal(size=(S, n, n))
    R = np.einsum("sij,skj->sik", A, A) + np.eye(n)
    H, y, pv = rng.normal(size=(S, n, c)), rng.normal(size=(S, n)), rng.random(c) + 0.1
    C = R + np.einsum("sik,k,sjk->sij", H, pv, H)
    L = np.linalg.cholesky(C)
    z = np.linalg.solve(L, y[:, :, None])[:, :, 0]
    G = np.linalg.solve(L, H)
    ev_ref = -0.5 * (
        (z**2).sum(axis=1) + 2 * np.log(np.diagonal(L, axis1=1, axis2=2)).sum(axis=1) + n * math.log(2 * math.pi)
    )
    ev, mean, var = _gaussian_evidence(y, R, H, pv)
    assert rel_err(ev, ev_ref) < EXACT
    assert rel_err(mean, pv * np.einsum("sik,si->sk", G, z)) < EXACT
    assert rel_err(var, np.maximum(pv - pv**2 * (G**2).sum(axis=1), 0.0)) < EXACT
    R[0] = -np.eye(n)
    H[0] = 0.0
    assert _gaussian_evidence(y, R, H, pv)[0][0] == -np.inf


# -- the switching model (E4): the contact wrenches as a state ------------------------------------------


def test_information_rows_are_the_gaussian_sufficient_statistics() -> None:
    """``[yᵀR⁻¹y, HᵀR⁻¹y, upper(HᵀR⁻¹H)]`` per row, zeros on a row without finite terms."""
    rng = np.random.default_rng(7)
    S, n_y, D = 6, 5, 4
    A = rng.normal(size=(S, n_y, n_y))
    R = A @ np.swapaxes(A, 1, 2) + 0.3 * np.eye(n_y)
    H, y = rng.normal(size=(S, n_y, D)), rng.normal(size=(S, n_y))
    obs = _obs(y, H, R, np.ones(D))
    obs = MD.Observations(obs.y, obs.H, obs.R, obs.prior_var, obs.rows, np.array([True] * 5 + [False]))
    info = MD.information_rows(obs)
    iu = np.triu_indices(D)
    for s in range(5):
        Ri = np.linalg.inv(R[s])
        want = np.concatenate([[y[s] @ Ri @ y[s]], H[s].T @ Ri @ y[s], (H[s].T @ Ri @ H[s])[iu]])
        assert rel_err(info[s], want) < 1e-10
    assert not info[5].any()


def _one_mode_model(F: np.ndarray, Q: np.ndarray, onset: np.ndarray, stationary: np.ndarray) -> MD.SwitchingModel:
    """One contact with one (normal) component, always on."""
    return MD.SwitchingModel(on=np.array([[True]]), active=np.array([[True]]), normal=np.array([0]),
                             transition=F[None], noise=Q[None], stationary=stationary[None], onset=onset[None],
                             switch_probability=1e-3, weight=1.0)  # fmt: skip


def test_switching_filter_with_one_mode_is_a_kalman_filter() -> None:
    """One mode: the per-row log-likelihood is the Kalman filter's predictive density of the row
    (up to the row's constant), times the unilateral factor Φ(m_post/σ_post) / Φ(m_pred/σ_pred)."""
    from scipy.stats import norm

    rng = np.random.default_rng(2)
    F, Q = MD._gauss_markov(2.0, 50.0, 0.01)
    sm = _one_mode_model(F, Q, np.array([4.0, 9.0]), np.array([30.0, 80.0]))
    S, n_y = 40, 2
    H = rng.normal(size=(S, n_y, 1))
    R = np.tile(np.diag([0.5, 0.8]), (S, 1, 1))
    y = H[:, :, 0] * (3.0 + np.linspace(0, 2, S))[:, None] + rng.normal(size=(S, n_y)) * 0.7
    info = MD.information_rows(_obs(y, H, R, np.ones(1)))
    ll, alpha, surv, _ = MD.switching_forward(sm, info, np.zeros((S, 1)), MD.SwitchingState.initial(sm))
    m, P = np.zeros(2), np.diag([30.0, 80.0])
    G = np.array([[1.0, 0.0]])
    for t in range(S):
        if t:
            m, P = F @ m, F @ P @ F.T + Q
        Ht = H[t] @ G
        C = Ht @ P @ Ht.T + R[t]
        want = multivariate_normal(Ht @ m, C).logpdf(y[t])
        const = multivariate_normal(np.zeros(n_y), R[t]).logpdf(np.zeros(n_y))  # the row's constant
        K = P @ Ht.T @ np.linalg.inv(C)
        mp, Pp = m + K @ (y[t] - Ht @ m), P - K @ Ht @ P
        want += norm.logcdf(mp[0] / math.sqrt(Pp[0, 0])) - norm.logcdf(m[0] / math.sqrt(P[0, 0]))
        assert abs(ll[t, 0] + const - want) < 1e-8, t
        m, P = mp, Pp
    assert np.allclose(alpha, 1.0)


@pytest.mark.parametrize(("m", "P"), [((5.0, -40.0), ((4.0, 3.0), (3.0, 900.0))), ((0.5, 10.0), ((1.0, 0.0), (0.0, 100.0))),
                                      ((-1.0, 0.0), ((2.0, -1.0), (-1.0, 50.0))), ((200.0, 0.0), ((1e4, 0.0), (0.0, 1e4)))])
def test_lift_off_survival_is_the_bivariate_normal_probability(m, P) -> None:  # type: ignore[no-untyped-def]
    """``P(x_t >= 0 | x_{t−1} >= 0)`` by quadrature against scipy's bivariate normal CDF of (x_{t−1}, x_t)."""
    F, Q = MD._gauss_markov(3.0, 2e5, 0.002)
    m, P = np.array(m), np.array(P)
    got = MD._survival(m, P, 0, 1, F, Q, MD._GL_X, MD._GL_W)
    # (x_{t−1}, x_t): x_t = F[0] (x, ẋ) + u, u ~ N(0, Q[0, 0])
    a = F[0]
    mean = np.array([m[0], a @ m])
    cov = np.array([[P[0, 0], a @ P[:, 0]], [a @ P[:, 0], a @ P @ a + Q[0, 0]]])
    from scipy.stats import norm

    p_prev = norm.sf(0.0, m[0], math.sqrt(P[0, 0]))
    both_neg = multivariate_normal(mean, cov).cdf(np.zeros(2))  # P(x_{t−1} < 0, x_t < 0)
    p_cross = norm.cdf(0.0, mean[1], math.sqrt(cov[1, 1])) - both_neg  # P(x_{t−1} >= 0, x_t < 0)
    want = 1.0 - p_cross / p_prev
    assert abs(got - want) < 1e-5


def test_the_switching_smoother_in_blocks_equals_the_whole_log(model: cg.RobotModel) -> None:
    """The forward filter over blocks carrying its state, the backward pass over them carrying the next
    row's likelihood, survival and beta: bitwise the one-pass probabilities of ``modes_from_terms``."""
    rng = np.random.default_rng(5)
    modes = MD.enumerate_modes(2)
    sm = MD.switching_model(model, modes, MD.ModeOptions(), 1000.0)
    S, n_y, D = 600, 9, sm.active.shape[1]
    A = rng.normal(size=(S, n_y, n_y)) * 0.2
    R = A @ np.swapaxes(A, 1, 2) + np.eye(n_y)
    H = rng.normal(size=(S, n_y, D))
    load = np.where(np.arange(S)[:, None] < 300, 200.0, 0.0) * np.array([0, 1, 0, 0, 1, 0])[None]
    y = np.einsum("sij,sj->si", H, load) + rng.normal(size=(S, n_y))
    info = MD.information_rows(_obs(y, H, R, np.ones(D)))
    info[100:110] = 0.0  # rows without information
    kin = rng.normal(size=(S, 4))
    ll, alpha, surv, _ = MD.switching_forward(sm, info, kin, MD.SwitchingState.initial(sm))
    lik = MD._likelihoods(ll + kin)
    beta = MD._backward_block_tv(lik, surv, sm.on, sm.switch_probability, np.ones(4), np.ones((4, 2)), np.ones(4), True)
    post = MD.posterior(alpha, beta)
    cuts = [0, 1, 99, 100, 105, 299, 300, 301, 599, S]
    st = MD.SwitchingState.initial(sm)
    parts = []
    for a, b in itertools.pairwise(cuts):
        out = MD.switching_forward(sm, info[a:b], kin[a:b], st)
        st = out[3]
        parts.append(out[:3])
    for i, whole in enumerate((ll, alpha, surv)):
        assert np.array_equal(np.concatenate([p[i] for p in parts]), whole)
    bb = np.empty_like(beta)
    for a, b in reversed(list(itertools.pairwise(cuts))):
        nxt = min(b, S - 1)
        last = b == S
        bb[a:b] = MD._backward_block_tv(lik[a:b], surv[a:b], sm.on, sm.switch_probability, lik[nxt],
                                        surv[nxt] if not last else np.ones((4, 2)), bb[nxt] if not last else np.ones(4),
                                        last)  # fmt: skip
    assert np.array_equal(MD.posterior(alpha, bb), post)
    assert (MD.enumerate_modes(2)[np.argmax(post, axis=1)][:290] == [True, True]).all()


def _static_loads(model: cg.RobotModel, left_fz: float, S: int = 2000):  # type: ignore[no-untyped-def]
    """A static double stance of exo2d with ``left_fz`` [N] on the left foot (no tangential force, no
    moment), the rest on the right foot (from the base rows), as measured SEA deflections."""
    from conftest import stance_q

    q = stance_q(model, (0.0, 0.88, 0.0), -0.1, 0.1)
    z = np.zeros(model.nv)
    t = cg.Dynamics(model)(q, z, z)
    JT = t.jacobian.T  # (nv, k d)
    nb, d = model.n_base, model.wrench_dim
    w = np.zeros(2 * d)
    w[model.wrench_components.index("Fz")] = left_fz
    w[d:] = np.linalg.solve(JT[:nb, d:], t.tau[:nb] - JT[:nb, :d] @ w[:d])
    tau = t.tau - JT @ w
    defl = np.array([e.law.deflection(tau[nb + int(model.element_indices[i])]) if e.encoder else np.nan
                     for i, e in enumerate(model.elements)], dtype=float)  # fmt: skip
    return np.tile(q, (S, 1)), np.zeros((S, model.nv)), np.zeros((S, model.nv)), np.tile(defl, (S, 1))


def test_a_light_load_pays_the_price_of_its_unknowns_once(model: cg.RobotModel) -> None:
    """A foot resting with 12 N for 2 s (within ~1.5 claimed std of one sample's load): the per-sample
    evidence pays the Occam price of its wrench at every independent sample and calls it off; the
    switching model pays it once and keeps the contact. Unloaded, both call it off."""
    Q, QD, QDD, defl = _static_loads(model, 12.0)
    on = MD.contact_modes(model, Q, QD, QDD, 1000.0, defl)
    per_sample = MD.contact_modes(model, Q, QD, QDD, 1000.0, defl, MD.ModeOptions(wrench_state=False))
    assert (on.active[200:] == [True, True]).all()
    assert (per_sample.active == [False, True]).all()
    Q, QD, QDD, defl = _static_loads(model, 0.0)
    assert (MD.contact_modes(model, Q, QD, QDD, 1000.0, defl).active[200:] == [False, True]).all()


def test_the_losses_enter_the_measured_loads(model: cg.RobotModel) -> None:
    """The SEA rows carry ``law(a) + c ȧ − F tanh(q̇ / v) − b q̇`` (castigliano.measurement), with
    the losses' variance: a sliding bearing ``(σ_F F)²``, one at rest ``F²/3``."""
    from castigliano.measurement import FRICTION_SIGMA, loss_load

    el = next(e for e in model.elements if e.friction > 0 and e.viscous > 0)
    v = np.array([-1.0, -1e-4, 0.0, 0.3, 2.0])
    load, var = MD.loss_terms(el, None, v)
    e = model.elements.index(el)
    vel = np.zeros((len(v), len(model.elements)))
    vel[:, e] = v
    assert rel_err(load, loss_load(model, None, vel)[:, e]) < EXACT
    assert abs(var[2] - el.friction**2 / 3) < EXACT
    sliding = (FRICTION_SIGMA * el.friction) ** 2 + (0.25 * el.viscous * 2.0) ** 2
    assert abs(var[4] - sliding) < 1e-6 * sliding


def test_absurd_model_numbers_give_a_clear_error_or_no_information(model: cg.RobotModel, tmp_path) -> None:  # type: ignore[no-untyped-def]
    """A sole corner at 1e300 m: the wrench-state model says which contact (InputError); a bearing
    friction of 1e300 N m: that SEA row carries no information (no overflow, finite probabilities)."""
    from castigliano import reliability as R

    text = R._model_text()
    Q, QD, QDD, defl = _static_loads(model, 50.0, S=20)
    bad_sole = tmp_path / "sole.toml"
    bad_sole.write_text(text.replace("[[-0.07, -0.05], [0.19, -0.05]", "[[-0.07, -0.05], [1e300, -0.05]", 1))
    with pytest.raises(cg.InputError, match="left"):
        MD.contact_modes(cg.load_model(bad_sole), Q, QD, QDD, 1000.0, defl)
    bad_friction = tmp_path / "friction.toml"
    bad_friction.write_text(text.replace("friction = 0.4", "friction = 1e300", 1))
    cm = MD.contact_modes(cg.load_model(bad_friction), Q, QD, QDD, 1000.0, defl)
    assert np.isfinite(cm.posterior).all() and np.allclose(cm.posterior.sum(axis=1), 1.0)


# -- the switching chain's reference implementation (the cost's equality tests) ---------------------------


@njit(cache=True)
def _reference_switching_block(info, kin, on, active, normal, trans, noise, onset, p, w, gx, gw,
                     alpha0, mean, cov, first, ll_out, alpha_out, surv_out):  # pragma: no cover - numba  # fmt: skip
    """``castigliano.modes._switching_block`` as it was before its update was reduced to the components
    (git 23bf124^): the mixing, prediction and update on every mode's ``2n`` states with dense solves."""
    S = info.shape[0]
    M, D = active.shape
    k = on.shape[1]
    X = 2 * D
    surv = np.ones((M, k))
    T = np.empty((M, M))
    new_mean = np.zeros((M, X))
    new_cov = np.zeros((M, X, X))
    pred = np.empty(M)
    lam = np.zeros((D, D))
    eta = np.zeros(D)
    Fs = np.empty((2, 2))
    Qs = np.empty((2, 2))
    for t in range(S):
        # the row's information
        s0 = w * info[t, 0]
        q = 1 + D
        for a in range(D):
            eta[a] = w * info[t, 1 + a]
            for b in range(a, D):
                lam[a, b] = w * info[t, q]
                lam[b, a] = lam[a, b]
                q += 1
        # the transitions: each source mode's contacts survive with their lift-off hazard
        if first:
            for i in range(M):
                pred[i] = alpha0[i]
                for c in range(k):
                    surv[i, c] = 1.0
        else:
            for i in range(M):
                for c in range(k):
                    surv[i, c] = 1.0
                    if on[i, c]:
                        z = normal[c]
                        for a in range(2):
                            for b in range(2):
                                Fs[a, b] = trans[z, a, b]
                                Qs[a, b] = noise[z, a, b]
                        surv[i, c] = MD._survival(mean[i], cov[i], z, D + z, Fs, Qs, gx, gw)
            MD._transition_at(surv, on, p, T)
            for j in range(M):
                acc = 0.0
                for i in range(M):
                    acc += alpha0[i] * T[i, j]
                pred[j] = acc
        for c in range(k):
            for i in range(M):
                surv_out[t, i, c] = surv[i, c]
        # per target mode: mix, predict, update
        for j in range(M):
            mj = np.zeros(X)
            Pj = np.zeros((X, X))
            if first:
                for a in range(X):
                    mj[a] = mean[j, a]
                    for b in range(X):
                        Pj[a, b] = cov[j, a, b]
            else:
                mus = np.zeros(M)
                for i in range(M):
                    mus[i] = alpha0[i] * T[i, j] / pred[j] if pred[j] > 0.0 else 1.0 / M
                for i in range(M):
                    if mus[i] == 0.0:
                        continue
                    for c in range(D):
                        if active[j, c] and active[i, c]:
                            mj[c] += mus[i] * mean[i, c]
                            mj[D + c] += mus[i] * mean[i, D + c]
                for i in range(M):
                    mu = mus[i]
                    if mu == 0.0:
                        continue
                    for a in range(X):
                        ca = a if a < D else a - D
                        if not active[j, ca]:
                            continue
                        xa = mean[i, a] if active[i, ca] else 0.0
                        for b in range(X):
                            cb = b if b < D else b - D
                            if not active[j, cb]:
                                continue
                            xb = mean[i, b] if active[i, cb] else 0.0
                            if active[i, ca] and active[i, cb]:
                                pij = cov[i, a, b]
                            elif a == b:
                                pij = onset[ca, 0] if a < D else onset[ca, 1]
                            else:
                                pij = 0.0
                            Pj[a, b] += mu * (pij + (xa - mj[a]) * (xb - mj[b]))
                # predict: each active component's (x, ẋ) through its 2×2 transition
                for c in range(D):
                    if not active[j, c]:
                        continue
                    x0, x1 = mj[c], mj[D + c]
                    mj[c] = trans[c, 0, 0] * x0 + trans[c, 0, 1] * x1
                    mj[D + c] = trans[c, 1, 0] * x0 + trans[c, 1, 1] * x1
                for c in range(D):  # rows: P <- F P
                    if not active[j, c]:
                        continue
                    for b in range(X):
                        r0, r1 = Pj[c, b], Pj[D + c, b]
                        Pj[c, b] = trans[c, 0, 0] * r0 + trans[c, 0, 1] * r1
                        Pj[D + c, b] = trans[c, 1, 0] * r0 + trans[c, 1, 1] * r1
                for c in range(D):  # columns: P <- P Fᵀ
                    if not active[j, c]:
                        continue
                    for a in range(X):
                        c0, c1 = Pj[a, c], Pj[a, D + c]
                        Pj[a, c] = trans[c, 0, 0] * c0 + trans[c, 0, 1] * c1
                        Pj[a, D + c] = trans[c, 1, 0] * c0 + trans[c, 1, 1] * c1
                for c in range(D):
                    if active[j, c]:
                        Pj[c, c] += noise[c, 0, 0]
                        Pj[c, D + c] += noise[c, 0, 1]
                        Pj[D + c, c] += noise[c, 1, 0]
                        Pj[D + c, D + c] += noise[c, 1, 1]
            # update with the row's information (on the components; their rates follow)
            n = 0
            for c in range(D):
                if active[j, c]:
                    n += 1
            if n == 0:
                ll_out[t, j] = -0.5 * s0
                for a in range(X):
                    new_mean[j, a] = 0.0
                    for b in range(X):
                        new_cov[j, a, b] = 0.0
                continue
            idx = np.empty(2 * n, dtype=np.int64)
            h = 0
            for c in range(D):
                if active[j, c]:
                    idx[h] = c
                    idx[n + h] = D + c
                    h += 1
            nn = 2 * n
            Pa = np.empty((nn, nn))
            Lm = np.zeros((nn, nn))
            m = np.empty(nn)
            e = np.zeros(nn)
            for a in range(nn):
                m[a] = mj[idx[a]]
                for b in range(nn):
                    Pa[a, b] = Pj[idx[a], idx[b]]
            for a in range(n):
                e[a] = eta[idx[a]]
                for b in range(n):
                    Lm[a, b] = lam[idx[a], idx[b]]
            r = e - Lm @ m
            quad = s0 - 2.0 * (m @ e) + m @ (Lm @ m)
            Lc = np.zeros((nn, nn))
            U = np.zeros((nn, nn))
            B = np.eye(nn)
            ok = MD._cholesky_into(Pa, Lc)
            if ok:
                B = np.eye(nn) + Lc.T @ Lm @ Lc
                ok = MD._cholesky_into(B, U)
            if not ok:  # not positive definite (absurd inputs): the mode cannot explain the row
                ll_out[t, j] = -np.inf
                for a in range(X):
                    new_mean[j, a] = mj[a]
                    for b in range(X):
                        new_cov[j, a, b] = Pj[a, b]
                continue
            zv = np.linalg.solve(U, Lc.T @ r)
            logdet = 0.0
            for a in range(nn):
                logdet += 2.0 * math.log(U[a, a])
            val = -0.5 * (quad - zv @ zv + logdet)
            Ainv = Lc @ np.linalg.solve(B, Lc.T)
            Ainv = 0.5 * (Ainv + Ainv.T)
            mp = m + Ainv @ r
            # the normal forces are unilateral: the part of the posterior with x >= 0 against the prediction's
            for c in range(k):
                if on[j, c]:
                    z = normal[c]
                    for a in range(n):
                        if idx[a] == z:
                            sp = math.sqrt(max(Pa[a, a], 1e-300))
                            sq = math.sqrt(max(Ainv[a, a], 1e-300))
                            val += MD._log_ndtr(mp[a] / sq) - MD._log_ndtr(m[a] / sp)
            ll_out[t, j] = val
            for a in range(X):
                new_mean[j, a] = 0.0
                for b in range(X):
                    new_cov[j, a, b] = 0.0
            for a in range(nn):
                new_mean[j, idx[a]] = mp[a]
                for b in range(nn):
                    new_cov[j, idx[a], idx[b]] = Ainv[a, b]
        # the modes: alpha_t ∝ (alpha_{t−1} T_t) ⊙ exp(ll + kin)
        mx = -np.inf
        for j in range(M):
            v = ll_out[t, j] + kin[t, j]
            if v > mx:
                mx = v
        tot = 0.0
        for j in range(M):
            a_ = pred[j] * (math.exp(ll_out[t, j] + kin[t, j] - mx) if np.isfinite(mx) else 1.0)
            alpha0[j] = a_
            tot += a_
        if not (tot > 0.0):
            tot = 0.0
            for j in range(M):
                alpha0[j] = pred[j]
                tot += pred[j]
        for j in range(M):
            alpha0[j] /= tot
            alpha_out[t, j] = alpha0[j]
        for j in range(M):
            for a in range(X):
                mean[j, a] = new_mean[j, a]
                for b in range(X):
                    cov[j, a, b] = new_cov[j, a, b]
        first = False
    return first


def _reference_forward(sm: MD.SwitchingModel, info: np.ndarray, kin: np.ndarray):  # type: ignore[no-untyped-def]
    st = MD.SwitchingState.initial(sm)
    S = info.shape[0]
    M, k = sm.on.shape
    ll, alpha, surv = np.zeros((S, M)), np.zeros((S, M)), np.ones((S, M, k))
    _reference_switching_block(info, kin, sm.on, sm.active, sm.normal, sm.transition, sm.noise, sm.onset,
                               float(sm.switch_probability), float(sm.weight), MD._GL_X, MD._GL_W,
                               st.alpha, st.mean, st.cov, True, ll, alpha, surv)  # fmt: skip
    return ll, alpha, surv, st


def _switching_case(model: cg.RobotModel, S: int, seed: int):  # type: ignore[no-untyped-def]
    """Information rows of loads that move between the contacts (every 60 rows one of the modes, a
    normal force per active contact), rows without information, and kinematic log-likelihoods."""
    rng = np.random.default_rng(seed)
    modes = MD.enumerate_modes(len(model.contacts))
    sm = MD.switching_model(model, modes, MD.ModeOptions(), 1000.0)
    D = sm.active.shape[1]
    n_y = D + 3
    A = rng.normal(size=(S, n_y, n_y)) * 0.2
    R = A @ np.swapaxes(A, 1, 2) + np.eye(n_y)
    H = rng.normal(size=(S, n_y, D))
    which = rng.integers(1, modes.shape[0], size=S // 60 + 1)[np.arange(S) // 60]
    load = np.zeros((S, D))
    for c, z in enumerate(sm.normal):
        load[:, z] = np.where(modes[which, c], rng.uniform(20.0, 200.0), 0.0)
    y = np.einsum("sij,sj->si", H, load) + rng.normal(size=(S, n_y))
    info = MD.information_rows(_obs(y, H, R, np.ones(D)))
    info[100:110] = 0.0
    kin = rng.normal(size=(S, modes.shape[0]))
    return sm, np.ascontiguousarray(info), kin


@pytest.mark.parametrize("robot", ["exo2d", "quadruped"])
def test_the_switching_chain_equals_its_reference_implementation(robot: str, model: cg.RobotModel, tmp_path) -> None:  # type: ignore[no-untyped-def]
    """The reduced update (the components' ``n × n`` factor instead of the ``2n × 2n`` one, triangular
    solves instead of dense ones, negligible sources left out of the mixing) gives the reference's
    log-likelihoods and state to round-off (EXACT): the same model, other roundings. The probabilities
    to SOLVER: the mode probabilities are ``exp`` of log-likelihoods of up to ~10³ nats, whose round-off
    ``ε |ℓ|`` moves a probability ``p`` by ``ε |ℓ| p (1 − p)``, the survivals ``Φ``-like functions of
    ``m / σ`` of the state (up to ~10², times its round-off): here up to 2e-12."""
    from quadruped import write_quadruped

    m = model if robot == "exo2d" else cg.load_model(write_quadruped(tmp_path, kind="point"))
    sm, info, kin = _switching_case(m, 400, 11)
    ref = _reference_forward(sm, info, kin)
    new = MD.switching_forward(sm, info, kin, MD.SwitchingState.initial(sm))
    fin = np.isfinite(ref[0])
    assert fin.all() and np.isfinite(new[0]).all()
    assert rel_err(new[0], ref[0]) < EXACT
    assert np.max(np.abs(new[1] - ref[1])) < SOLVER  # filtered probabilities
    assert np.max(np.abs(new[2] - ref[2])) < SOLVER  # survival probabilities
    assert rel_err(new[3].mean, ref[3].mean) < EXACT and rel_err(new[3].cov, ref[3].cov) < EXACT
    M, k = sm.on.shape
    post = []
    for ll, alpha, surv, _ in (ref, new):
        lik = MD._likelihoods(ll + kin)
        beta = MD._backward_block_tv(lik, surv, sm.on, sm.switch_probability, np.ones(M), np.ones((M, k)), np.ones(M),
                                     True)  # fmt: skip
        post.append(MD.posterior(alpha, beta))
    assert np.max(np.abs(post[1] - post[0])) < SOLVER
    assert np.array_equal(np.argmax(post[1], axis=1), np.argmax(post[0], axis=1))


def test_labels_and_flag_check_by_set_codes(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """``mode_labels`` (a lookup by set code) and ``flag_contradictions`` (subsets by bit masks) equal
    their per-row definitions: the join per row, the subset test per contact."""
    from quadruped import write_quadruped

    rng = np.random.default_rng(3)
    for m in (cg.load_model("exo2d"), cg.load_model(write_quadruped(tmp_path, kind="point"))):
        k = len(m.contacts)
        names = m.contact_names
        modes = MD.enumerate_modes(k)
        flags = rng.random((500, k)) < 0.5
        want = ["+".join(n for n, a in zip(names, row, strict=True) if a) or "none" for row in flags]
        assert MD.mode_labels(m, flags) == want
        assert MD.mode_labels(m, modes) == ["+".join(n for n, a in zip(names, row, strict=True) if a) or "none"
                                            for row in modes]  # fmt: skip
        assert MD.mode_labels(m, np.zeros((0, k), dtype=bool)) == []
        post = rng.random((500, modes.shape[0]))
        post /= post.sum(axis=1, keepdims=True)
        kin_p = rng.random((500, k))
        bad, mass = MD.flag_contradictions(modes, post, kin_p, flags, 0.2)
        allowed = ~(modes[None, :, :] & ~flags[:, None, :]).any(axis=2)
        want_mass = (post * allowed).sum(axis=1)
        assert np.array_equal(mass, want_mass)
        assert np.array_equal(bad, (want_mass < 0.2) | (flags & (kin_p < 0.2)).any(axis=1))
