"""Contact kinds (flat / point / line) and the contact inequalities (active set), docs/design.md §6."""

from __future__ import annotations

import copy

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import minimize

import castigliano as cg
from castigliano.exo2d import weight_shift
from castigliano.laws import LinearLaw
from castigliano.modelfile import model_from_spec
from conftest import random_stances, stance_q
from quadruped import standing_configuration, write_quadruped
from tolerances import EXACT, SOLVER

Status = cg.Status


def _exo(exo_spec: dict, kind: str, **extra: object) -> cg.RobotModel:
    spec = copy.deepcopy(exo_spec)
    for c in spec["contact"]:
        c["kind"] = kind
        if kind == "point":
            c.pop("sole", None)
        c.update(extra)
    return model_from_spec(spec)


# -- model file ------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("change", "key"),
    [
        ({"kind": "ball"}, "kind"),
        ({"kind": "point"}, "sole"),  # the exo2d contacts have soles
        ({"axis": [1.0, 0.0, 0.0]}, "axis"),  # an axis on a flat contact
        ({"kind": "line", "axis": [1.0, 0.0, 0.0]}, "axis"),  # planar lines roll about y
        ({"kind": "line", "axis": [0.0, 0.0, 0.0]}, "axis"),
        ({"friction": 0.0}, "friction"),
        ({"friction": "high"}, "friction"),
    ],
)
def test_bad_contact_keys_are_refused_by_name(exo_spec, change, key) -> None:
    spec = copy.deepcopy(exo_spec)
    spec["contact"][0].update(change)
    with pytest.raises(cg.ModelError) as exc:
        model_from_spec(spec)
    assert key in str(exc.value)


def test_kinds_load(exo_spec) -> None:
    m = _exo(exo_spec, "point", friction=0.6)
    assert [c.kind for c in m.contacts] == ["point", "point"] and m.contacts[0].friction == 0.6
    assert _exo(exo_spec, "line").contacts[1].kind == "line"
    assert cg.load_model("exo2d").contacts[0].kind == "flat" and cg.load_model("exo2d").contacts[0].friction == 1.0


# -- planar point feet: the lever rule -------------------------------------------------------------
@pytest.mark.parametrize("method", ["energy", "energy_linear", "fused", "pinv"])
def test_point_feet_at_rest_split_by_the_lever_rule(exo_spec, method) -> None:
    """Two point feet on the ground at rest: Fx1 + Fx2 = 0 (base x row) and both forces act at z = 0,
    so the pitch row decides the vertical split by the lever rule about the centre of mass,
    Fz_left = W (x_right - x_com) / (x_right - x_left) — whatever the springs."""
    m = _exo(exo_spec, "point")
    for px, lx, rx in ((0.0, -0.1, 0.15), (0.05, 0.1, -0.2), (-0.02, 0.0, 0.0 + 0.2)):
        q = stance_q(m, (px, 0.88, 0.05), lx, rx)
        r = cg.make_estimator(method, m).estimate(q, np.zeros(m.nv), np.zeros(m.nv))
        xc = pin.centerOfMass(m.pin, m.pin.createData(), q)[0]
        x_l, x_r = r.contact_point[0, 0], r.contact_point[1, 0]
        fz_left = m.weight * (x_r - xc) / (x_r - x_l)
        assert r.wrench[0, 1] == pytest.approx(fz_left, rel=1e-9)
        assert r.wrench[:, 1].sum() == pytest.approx(m.weight, rel=EXACT)
        assert np.all(r.wrench[:, 2] == 0.0)  # no moment unknowns: exactly 0
        assert r.wrench[0, 0] == pytest.approx(-r.wrench[1, 0], abs=1e-9 * m.weight)
        np.testing.assert_allclose(r.cop[:, 0], r.contact_point[:, 0], atol=EXACT)
        assert r.ok and not r.status & Status.CONSTRAINED
        if method != "pinv":
            assert r.null_space_dim == 1 and r.unresolved_dim == 0


# -- the quadruped ---------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def quadrupeds(tmp_path_factory):
    d = tmp_path_factory.mktemp("quadruped")
    return {kind: cg.load_model(write_quadruped(d, kind=kind)) for kind in ("point", "flat")}


def _independent_energy_split(m: cg.RobotModel, q, qd, qdd) -> np.ndarray:
    """min 1/2 sum l_e^2 / k_e over the 3D foot forces subject to the six base rows (linear laws,
    linearized compatibility): the KKT system from Pinocchio's RNEA and frame Jacobians directly."""
    data = m.pin.createData()
    tau = pin.rnea(m.pin, data, q, qd, qdd)
    pin.computeJointJacobians(m.pin, data, q)
    pin.framesForwardKinematics(m.pin, data, q)
    J = np.vstack(
        [pin.getFrameJacobian(m.pin, data, c.frame_id, pin.LOCAL_WORLD_ALIGNED)[:3] for c in m.contacts]
    )  # (12, nv)
    idx = np.array([m.pin.joints[m.pin.getJointId(e.joint)].idx_v for e in m.elements])
    C = np.diag([1.0 / e.law.k for e in m.elements])
    G = J[:, idx]  # loads l = tau_c - G^T w
    A, b = J[:, :6].T, tau[:6]
    K = np.block([[G @ C @ G.T, A.T], [A, np.zeros((6, 6))]])
    rhs = np.concatenate([G @ C @ tau[idx], b])
    return np.linalg.solve(K, rhs)[:12].reshape(4, 3)


def test_quadruped_point_feet_resolve_and_match_an_independent_solution(quadrupeds) -> None:
    m = quadrupeds["point"]
    rng = np.random.default_rng(3)
    q0 = standing_configuration(m)
    r = cg.make_estimator("energy_linear", m).estimate(q0, np.zeros(m.nv), np.zeros(m.nv))
    assert r.wrench[:, 2].sum() == pytest.approx(m.weight, rel=EXACT)  # at rest: sum Fz = weight
    for _ in range(10):
        q = q0.copy()
        q[7:] += rng.normal(0.0, 0.1, m.nv - 6)
        qd, qdd = rng.normal(0.0, 0.3, m.nv), rng.normal(0.0, 1.0, m.nv)
        for method in ("energy_linear", "energy", "fused"):
            est = cg.make_estimator(method, m, constraints=False)
            r = est.estimate_batch(q[None], qd[None], qdd[None])[0]
            assert r.status & Status.CONVERGED and not r.status & Status.RANK_DEFICIENT
            assert r.null_space_dim == 6 and r.unresolved_dim == 0
            assert np.all(r.wrench[:, 3:] == 0.0)
            if method == "energy_linear":
                ref = _independent_energy_split(m, q, qd, qdd)
                assert np.abs(r.wrench[:, :3] - ref).max() <= SOLVER * np.abs(ref).max()


def test_quadruped_flat_feet_are_unresolved_at_every_state(quadrupeds) -> None:
    m = quadrupeds["flat"]
    rng = np.random.default_rng(4)
    q0 = standing_configuration(m)
    for _ in range(5):
        q = q0.copy()
        q[7:] += rng.normal(0.0, 0.1, m.nv - 6)
        est = cg.EnergyEstimator(m, geometry="linear", constraints=False)
        r = est.estimate(q, rng.normal(0, 0.3, m.nv), rng.normal(0, 1, m.nv))
        assert r.status & Status.RANK_DEFICIENT and r.unresolved_dim >= 6


def test_quadruped_exact_geometry_closes_point_feet(quadrupeds) -> None:
    """Exact geometry with point feet: only the foot positions close (the feet may rotate); at rest
    sum Fz = weight and the split is within the linearization's second-order effect of the linear one."""
    m = quadrupeds["point"]
    q = standing_configuration(m, knee=0.9)
    z = np.zeros(m.nv)
    exact = cg.EnergyEstimator(m).estimate_batch(q[None], z[None], z[None])
    lin = cg.EnergyEstimator(m, geometry="linear").estimate(q, z, z)
    assert exact.status[0] & Status.CONVERGED and not exact.status[0] & Status.RANK_DEFICIENT
    assert exact.wrench[0, :, 2].sum() == pytest.approx(m.weight, rel=EXACT)
    assert np.abs(exact.wrench[0] - lin.wrench).max() <= 0.05 * m.weight


# -- line contacts ---------------------------------------------------------------------------------
def test_line_contacts_carry_no_moment_about_their_axis(tmp_path) -> None:
    from biped import stance_configuration, write_biped

    path = write_biped(tmp_path)
    text = path.read_text().replace('frame = "left_sole"', 'frame = "left_sole"\nkind = "line"\naxis = [0.0, 1.0, 0.0]')
    text = text.replace('frame = "right_sole"', 'frame = "right_sole"\nkind = "line"')
    path.write_text(text)
    m = cg.load_model(path)
    q = stance_configuration(m, knee=0.5, heading=0.4, step=0.1)
    rng = np.random.default_rng(1)
    qd, qdd = rng.normal(0, 0.2, m.nv), rng.normal(0, 0.5, m.nv)
    for method in ("energy_linear", "energy", "pinv"):
        r = cg.make_estimator(method, m, constraints=False).estimate_batch(q[None], qd[None], qdd[None])[0]
        axis = np.array([-np.sin(0.4), np.cos(0.4), 0.0])  # the sole's y axis in the world
        assert np.abs(r.wrench[:, 3:] @ axis).max() <= EXACT * np.abs(r.wrench).max()
        assert r.equilibrium_residual <= EXACT * m.weight
        assert not r.status & Status.BASE_UNBALANCED


# -- inequality constraints ------------------------------------------------------------------------
def _linear_exo(model: cg.RobotModel) -> cg.RobotModel:
    laws = {e.joint: LinearLaw(float(e.law.stiffness(0.0))) for e in model.elements}
    return model.with_laws(laws)


def _qp_reference(m: cg.RobotModel, q, qd, qdd, active) -> tuple[np.ndarray, float]:
    """The constrained energy problem of the linear laws (linearized compatibility), solved by SLSQP
    from Pinocchio's terms directly: min 1/2 l^T C l, l = tau_c - G^T w, base rows, and per active
    contact Fz >= 0, |Fx| <= mu Fz, heel Fz <= -cos(theta) My <= toe Fz (the sole in the foot frame)."""
    data = m.pin.createData()
    tau = pin.rnea(m.pin, data, q, qd, qdd)
    pin.computeJointJacobians(m.pin, data, q)
    pin.framesForwardKinematics(m.pin, data, q)
    cols, ineq = [], []
    for i, c in enumerate(m.contacts):
        if active[i]:
            cols.append(pin.getFrameJacobian(m.pin, data, c.frame_id, pin.LOCAL_WORLD_ALIGNED)[[0, 2, 4]])
    J = np.vstack(cols)
    n = J.shape[0]
    k = 0
    for i, c in enumerate(m.contacts):
        if not active[i]:
            continue
        cth = data.oMf[c.frame_id].rotation[0, 0]
        heel, toe = c.sole[:, 0].min(), c.sole[:, 0].max()
        for row in ([0, 1, 0], [-1, c.friction, 0], [1, c.friction, 0], [0, -heel, -cth], [0, toe, cth]):
            g = np.zeros(n)
            g[3 * k : 3 * k + 3] = row
            ineq.append(g)  # g . w >= 0
        k += 1
    idx = np.array([m.pin.joints[m.pin.getJointId(e.joint)].idx_v for e in m.elements])
    cc = np.array([1.0 / e.law.k for e in m.elements])
    G, tc = J[:, idx], tau[idx]

    def f(w):
        l_ = tc - G.T @ w
        return 0.5 * l_ @ (cc * l_), -G @ (cc * l_)

    cons = [{"type": "eq", "fun": lambda w: J[:, :3].T @ w - tau[:3], "jac": lambda w: J[:, :3].T}]
    cons.append({"type": "ineq", "fun": lambda w: np.array(ineq) @ w, "jac": lambda w: np.array(ineq)})
    w0 = np.linalg.lstsq(J[:, :3].T, tau[:3], rcond=None)[0]
    sol = minimize(f, w0, jac=True, constraints=cons, method="SLSQP", options={"ftol": 1e-15, "maxiter": 1000})
    # the problem is infeasible when the base rows force a violation (e.g. a base push beyond what
    # friction can hold): SLSQP then ends outside its constraints; NaN tells the caller
    feasible = sol.success and np.min(np.array(ineq) @ sol.x) >= -1e-6 * m.weight
    return sol.x, float(sol.fun) if feasible else float("nan")


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), accel=st.floats(0.5, 15.0))
def test_active_set_equals_an_independent_constrained_solve(model, seed, accel) -> None:
    m = _linear_exo(model)
    Q, QD, QDD = random_stances(m, 1, seed=seed)
    rng = np.random.default_rng(seed)
    QDD = QDD * accel / 1.5 + rng.normal(0, accel, QDD.shape) * (np.arange(m.nv) < 3)  # strong base pushes
    est = cg.EnergyEstimator(m, geometry="linear", tol=1e-12)
    r = est.estimate_batch(Q, QD, QDD)[0]
    if r.status & (Status.TENSILE_CONTACT | Status.COP_OUTSIDE_SOLE | Status.BASE_UNBALANCED):
        return  # the base rows force a violation: no feasible point (checked elsewhere)
    w_ref, f_ref = _qp_reference(m, Q[0], QD[0], QDD[0], [True, True])
    if np.isnan(f_ref):
        return  # no feasible point (friction cannot hold the base rows' horizontal force)
    free = cg.EnergyEstimator(m, geometry="linear", tol=1e-12, constraints=False).estimate_batch(Q, QD, QDD)[0]
    if np.any((free.wrench[:, 1] < 0) & (w_ref.reshape(-1, 3)[:, 1] > 1e-6 * m.weight)):
        return  # a contact the free solution pulls on, which the optimum keeps: the known limit below
    w = r.wrench.ravel()
    f = 0.5 * np.sum(r.spring_load**2 / np.array([e.law.k for e in m.elements]))
    assert f <= f_ref * (1 + 1e-9) + 1e-9  # the active-set point is at least as good ...
    assert np.abs(w - w_ref).max() <= 1e-5 * m.weight  # ... and it is the (unique) minimizer
    # feasible, and the constraints it made exact have multipliers of the right sign (KKT)
    assert np.all(r.wrench[:, 1] >= -1e-9 * m.weight)
    assert np.all(np.abs(r.wrench[:, 0]) <= r.wrench[:, 1] * 1.0 + 1e-9 * m.weight)


def test_a_contact_the_free_solution_pulls_on_may_be_needed_by_the_optimum(model) -> None:
    """The free solution pulls on the right foot (Fz = -4 N) and violates its friction far more;
    releasing the foot first (the rule before) ended at a feasible point of 4x the energy, while
    the constrained optimum keeps it at Fz = 25 N with its friction at the limit (|Fx| = mu Fz):
    the most violated row goes first (hypothesis found the state: seed 4513, accel 6)."""
    m = _linear_exo(model)
    Q, QD, QDD = random_stances(m, 1, seed=4513)
    rng = np.random.default_rng(4513)
    QDD = QDD * 6.0 / 1.5 + rng.normal(0, 6.0, QDD.shape) * (np.arange(m.nv) < 3)
    r = cg.EnergyEstimator(m, geometry="linear", tol=1e-12).estimate_batch(Q, QD, QDD)[0]
    _, f_ref = _qp_reference(m, Q[0], QD[0], QDD[0], [True, True])
    f = 0.5 * np.sum(r.spring_load**2 / np.array([e.law.k for e in m.elements]))
    assert f <= f_ref * (1 + 1e-9) + 1e-9


@pytest.mark.xfail(
    strict=True,
    reason="known limit of the greedy active set (docs/design.md §6): a released contact is not re-admitted "
    "with its friction at the limit",
)
def test_a_strongly_pulled_contact_may_still_be_needed_by_the_optimum(model) -> None:
    """The free solution pulls on the right foot by 69 N; the active set releases it (13.2 J), the
    constrained optimum keeps it at Fz = 22 N with |Fx| = mu Fz (8.7 J). Hypothesis found it
    (seed 6120, accel 8) after the most-violated-first rule had fixed the case above."""
    m = _linear_exo(model)
    Q, QD, QDD = random_stances(m, 1, seed=6120)
    rng = np.random.default_rng(6120)
    QDD = QDD * 8.0 / 1.5 + rng.normal(0, 8.0, QDD.shape) * (np.arange(m.nv) < 3)
    r = cg.EnergyEstimator(m, geometry="linear", tol=1e-12).estimate_batch(Q, QD, QDD)[0]
    _, f_ref = _qp_reference(m, Q[0], QD[0], QDD[0], [True, True])
    f = 0.5 * np.sum(r.spring_load**2 / np.array([e.law.k for e in m.elements]))
    assert f <= f_ref * (1 + 1e-9) + 1e-9


def _kkt_multipliers(m, est, q, qd, qdd, r) -> np.ndarray:
    """Multipliers of the constraints active at ``r`` (energy_linear, linear laws): least squares of
    [A; C_act]^T mu = G a (stationarity of the Lagrangian); returns those of C_act and the residual."""
    from castigliano.estimators import _kernel as K

    t = est.dynamics(q, qd, qdd)
    act = np.ones(2, dtype=bool)
    cand = np.zeros((40, 6))
    block = np.zeros(40, dtype=np.int64)
    n = K._candidate_rows(act, 3, 1, 2, -1, est._contact_model, t.contact_rotation, est._sole_hull,
                          est._wscale, cand, block)  # fmt: skip
    w_hat = r.wrench.ravel() / est._wscale
    rows = [cand[i] for i in range(n) if block[i] < 0 and abs(cand[i] @ w_hat) <= 1e-7 * m.weight]
    Jw = t.jacobian * est._wscale[:, None]  # (6, nv) scaled
    A = Jw[:, :3].T
    G = Jw[:, 3 + est._eidx]
    grad = G @ r.deflection  # = -dPsi/dw_hat
    M = np.vstack([A, np.array(rows)] if rows else [A])
    mu, *_ = np.linalg.lstsq(M.T, grad, rcond=None)
    resid = np.abs(M.T @ mu - grad).max() / max(np.abs(grad).max(), 1e-300)
    return mu[3:], resid  # multipliers of g . w_hat <= 0: grad Psi + A^T nu + C^T lambda = 0, grad Psi = -G a


def test_kkt_multipliers_have_the_right_sign(model) -> None:
    m = _linear_exo(model)
    Q, QD, QDD = random_stances(m, 200, seed=11)
    QDD[:, :3] += np.random.default_rng(11).normal(0.0, 8.0, (200, 3))  # strong base pushes
    est = cg.EnergyEstimator(m, geometry="linear", tol=1e-12)
    r = est.estimate_batch(Q, QD, QDD)
    seen = 0
    for i in np.flatnonzero(r.status & Status.CONSTRAINED):
        ri = r[i]
        if ri.wrench[:, 1].min() < 1e-6 * m.weight:  # a released contact: a block, not single rows
            continue
        lam, resid = _kkt_multipliers(m, est, Q[i], QD[i], QDD[i], ri)
        assert resid <= 1e-8 and np.all(lam >= -1e-9 * np.abs(lam).max())
        seen += 1
    assert seen >= 5


def test_constraints_switch_off_to_the_old_behaviour(model) -> None:
    _, Q, QD, QDD = weight_shift(model, duration=0.2, rate=100.0)
    on = cg.EnergyEstimator(model).estimate_batch(Q, QD, QDD)
    off = cg.EnergyEstimator(model, constraints=False).estimate_batch(Q, QD, QDD)
    con = (on.status & Status.CONSTRAINED) != 0
    assert con.any() and not (off.status & Status.CONSTRAINED).any()
    assert np.array_equal(on.wrench[~con], off.wrench[~con])  # feasible samples: not changed at all
    assert (off.status[con] & Status.TENSILE_CONTACT).any()
    # where the constraints could be met, the result pulls on no contact
    met = con & ~(on.status & (Status.TENSILE_CONTACT | Status.BASE_UNBALANCED)).astype(bool)
    assert met.any() and np.all(on.wrench[met][:, :, 1] >= -1e-6 * model.weight)
    with pytest.raises(cg.InputError):
        cg.EnergyEstimator(model, constraints="yes")  # type: ignore[arg-type]


@pytest.mark.parametrize("method", ["energy", "energy_linear", "fused"])
def test_streaming_equals_batch_with_constraints(model, method) -> None:
    _, Q, QD, QDD = weight_shift(model, duration=0.2, rate=100.0)
    batch = cg.make_estimator(method, model).estimate_batch(Q, QD, QDD)
    assert (batch.status & Status.CONSTRAINED).any()
    stream = cg.make_estimator(method, model).stream()
    for i in range(Q.shape[0]):
        r = stream.step(Q[i], QD[i], QDD[i])
        np.testing.assert_array_equal(r.wrench, batch.wrench[i])
        assert int(r.status) == int(batch.status[i])


@pytest.mark.slow
def test_bench_log_unchanged_where_feasible() -> None:
    """config2 (bench log): every row that violates no contact inequality is bit-identical with and
    without constraints (the unconstrained track carries the warm start and the closure gap) — for
    the energy methods; the fused estimator's running statistics (F6) and Gauss-Newton warm start
    remember the constrained samples, so its feasible rows' wrenches agree to 1e-8 of the weight,
    and its joint loads and stds (F6) follow the learned dynamics variance (which a constrained
    sample's innovations move for about the window, 200 samples)."""
    import pandas as pd

    from castigliano.pipeline import estimate_log

    path = "/work/logs/config2.parquet"
    pytest.importorskip("pyarrow")
    try:
        log = pd.read_parquet(path)
    except FileNotFoundError:
        pytest.skip("bench log not generated")
    m = cg.load_model("exo2d")
    methods = ["energy", "energy_linear", "fused"]
    on = estimate_log(log, m, methods, odometry=False).table
    off = estimate_log(log, m, methods, estimator_options={"constraints": False}, odometry=False).table
    for meth in methods:
        con = (on[f"{meth}.status"].to_numpy() & int(Status.CONSTRAINED)) != 0
        for c in (c for c in on.columns if c.startswith(f"{meth}.") and on[c].dtype.kind in "fiub"):
            a, b = on[c].to_numpy()[~con], off[c].to_numpy()[~con]
            if c == f"{meth}.status":
                continue
            if meth == "fused":  # the wrench; the loads and stds (F6) follow the learned statistics
                if c.split(".")[-1] in m.wrench_components:
                    assert np.nanmax(np.abs(a - b)) <= 1e-8 * m.weight, c
            else:
                assert np.array_equal(a, b, equal_nan=True), c


def test_fused_on_one_point_foot_keeps_its_base_rows(quadrupeds) -> None:
    """A spatial robot on one point foot has more known rows (6 base rows) than unknowns (3): no
    base-row correction (F7) exists there (the pseudo-inverse columns need as many unknowns as
    rows; an unchecked QR read past its arrays before), so the fused estimate is the soft-base-free
    one, finite, whatever ``soft_base``."""
    m = quadrupeds["point"]
    q = standing_configuration(m)
    z = np.zeros(m.nv)
    active = np.zeros(len(m.contacts), dtype=bool)
    active[0] = True
    energy = cg.EnergyEstimator(m, constraints=False).estimate(q, z, z, contacts=active)
    meas = np.where([e.encoder for e in m.elements], energy.deflection + 1e-4, np.nan)
    soft = cg.FusedEstimator(m, constraints=False).estimate(q, z, z, contacts=active, measured_deflection=meas)
    hard = cg.FusedEstimator(m, constraints=False, soft_base=False).estimate(
        q, z, z, contacts=active, measured_deflection=meas
    )
    assert np.all(np.isfinite(soft.wrench)) and np.array_equal(soft.wrench, hard.wrench)


def test_the_null_space_qr_refuses_more_rows_than_unknowns() -> None:
    from castigliano.estimators import _kernel as K

    Ah = np.arange(6.0).reshape(3, 2) + np.eye(3, 2)
    ok, N = K._householder_nullspace.py_func(Ah, np.ones(3), 1e-12, np.empty(2))
    assert not ok and N.shape == (2, 0)
