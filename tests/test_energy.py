"""The energy estimator: the properties of docs/design.md, an independent NLP solution,
closed forms, invariances, contact states and rank deficiency."""

from __future__ import annotations

import copy

import numpy as np
import pinocchio as pin
import pytest
import scipy.linalg
from hypothesis import given, settings
from hypothesis import strategies as st

import castigliano as cg
from castigliano.estimators.nlp import NlpEstimator
from castigliano.modelfile import model_from_spec
from conftest import random_stances, stance_q
from tolerances import EXACT, NLP, SOLVER, rel_err


@pytest.fixture(autouse=True)
def _unconstrained(monkeypatch: pytest.MonkeyPatch) -> None:
    """These tests check the unconstrained solve (docs/design.md §2) on random states, many of which
    pull on a foot: contact inequalities are off here (tested in test_contacts.py)."""
    from castigliano.estimators.base import Estimator

    monkeypatch.setitem(Estimator.__init__.__kwdefaults__, "constraints", False)


Z = None  # zero velocity placeholder, set per model


def zeros(model: cg.RobotModel) -> np.ndarray:
    return np.zeros(model.nv)


def linearized(model: cg.RobotModel, scale: float = 1.0) -> cg.RobotModel:
    """Every law replaced by a linear one with its small-deflection stiffness (times scale)."""
    laws = {}
    for e in model.elements:
        k = e.law.k[1] if isinstance(e.law, cg.CubicLaw) else e.law.k
        laws[e.joint] = cg.LinearLaw(scale * k)
    return model.with_laws(laws)


# ---- agreement with an independent solver -----------------------------------------------


def test_agrees_with_nlp_on_100_random_double_stances(model: cg.RobotModel) -> None:
    Q, QD, QDD = random_stances(model, 100, seed=11)
    energy = cg.EnergyEstimator(model, geometry="linear").estimate_batch(Q, QD, QDD)
    nlp = NlpEstimator(model).estimate_batch(Q, QD, QDD)
    assert np.all(energy.status & cg.Status.CONVERGED)
    assert np.all(nlp.status & cg.Status.CONVERGED)
    assert np.all(energy.null_space_dim == 3)
    for i in range(len(Q)):
        assert rel_err(energy.wrench[i], nlp.wrench[i]) < NLP, i
        assert rel_err(energy.joint_torque[i], nlp.joint_torque[i]) < NLP, i
    # and the pseudo-inverse is a different answer on the same states
    pinv = cg.PinvEstimator(model).estimate_batch(Q, QD, QDD)
    assert np.median([rel_err(pinv.wrench[i], nlp.wrench[i]) for i in range(len(Q))]) > 1e-2


def test_linear_springs_equal_the_closed_form(model: cg.RobotModel) -> None:
    lin = linearized(model)
    Q, QD, QDD = random_stances(lin, 20, seed=5)
    est = cg.EnergyEstimator(lin, geometry="linear").estimate_batch(Q, QD, QDD)
    terms = cg.Dynamics(lin).batch(Q, QD, QDD)
    C = np.diag([1.0 / e.law.k for e in lin.elements])
    eidx = lin.element_indices
    for i in range(len(Q)):
        A = terms.jac_base[i].T
        N = scipy.linalg.null_space(A)  # an independent basis
        wp = np.linalg.lstsq(A, terms.tau_base[i], rcond=None)[0]
        G = terms.jac_joints[i][:, eidx]
        l0 = terms.tau_joints[i][eidx] - G.T @ wp
        B = G.T @ N
        z = np.linalg.solve(B.T @ C @ B, B.T @ C @ l0)
        w = wp + N @ z
        assert rel_err(est.wrench[i].ravel(), w) < SOLVER
        assert est.iterations[i] <= 2  # Newton is exact on a quadratic


def test_compatibility_holds_in_an_independent_basis(model: cg.RobotModel) -> None:
    """Castigliano's theorem: deflections produce no motion along any null-space direction."""
    Q, QD, QDD = random_stances(model, 10, seed=8)
    est = cg.EnergyEstimator(model, geometry="linear").estimate_batch(Q, QD, QDD)
    terms = cg.Dynamics(model).batch(Q, QD, QDD)
    eidx = model.element_indices
    for i in range(len(Q)):
        N = scipy.linalg.null_space(terms.jac_base[i].T)
        B = terms.jac_joints[i][:, eidx].T @ N  # dl/dz = -B
        a = est.deflection[i]
        assert np.max(np.abs(B.T @ a)) <= 1e-9 * np.max(np.abs(B).T @ np.abs(a))


def test_energy_is_minimal_along_random_null_space_directions(model: cg.RobotModel) -> None:
    Q, QD, QDD = random_stances(model, 5, seed=9)
    est = cg.EnergyEstimator(model, geometry="linear").estimate_batch(Q, QD, QDD)
    terms = cg.Dynamics(model).batch(Q, QD, QDD)
    rng = np.random.default_rng(0)
    laws = [e.law for e in model.elements]
    eidx = model.element_indices

    def psi(i: int, w: np.ndarray) -> float:
        tau = terms.tau_joints[i] - terms.jac_joints[i].T @ w
        return float(sum(law.complementary_energy(tau[j]) for law, j in zip(laws, eidx)))

    for i in range(len(Q)):
        w = est.wrench[i].ravel()
        assert psi(i, w) == pytest.approx(float(est.energy[i]), rel=1e-12)
        N = scipy.linalg.null_space(terms.jac_base[i].T)
        for _ in range(10):
            dz = rng.normal(size=N.shape[1])
            dz *= 1.0 / np.linalg.norm(dz)
            assert psi(i, w + N @ dz) > psi(i, w)
            assert psi(i, w - N @ dz) > psi(i, w)


# ---- physical properties --------------------------------------------------------------------


def test_symmetric_stance_splits_equally(model: cg.RobotModel) -> None:
    rng = np.random.default_rng(2)
    est_e = cg.EnergyEstimator(model, geometry="linear")
    for _ in range(5):
        q = stance_q(model, (rng.uniform(-0.05, 0.05), rng.uniform(0.82, 0.95), rng.uniform(-0.1, 0.1)), 0.0, 0.0)
        # identical leg motion on both sides
        leg = rng.normal(0, 0.5, 5)
        qd = np.concatenate([rng.normal(0, 0.2, 3), leg, leg])
        qdd = np.concatenate([rng.normal(0, 1.0, 3), 3 * leg, 3 * leg])
        e = est_e.estimate(q, qd, qdd)
        assert rel_err(e.wrench[0], e.wrench[1]) < SOLVER
        left = [model.element_names.index(f"left_{j}") for j in ("hip", "knee", "ankle", "pelvis_x", "pelvis_z")]
        right = [model.element_names.index(f"right_{j}") for j in ("hip", "knee", "ankle", "pelvis_x", "pelvis_z")]
        assert rel_err(e.spring_load[left], e.spring_load[right]) < SOLVER


def test_static_pose_balances_weight_and_gravity_torques(model: cg.RobotModel) -> None:
    q = stance_q(model, (0.03, 0.88, 0.05), -0.15, 0.15)
    z = zeros(model)
    data = model.pin.createData()
    g = pin.computeGeneralizedGravity(model.pin, data, q)
    J = np.vstack(
        [
            pin.computeFrameJacobian(model.pin, data, q, c.frame_id, pin.LOCAL_WORLD_ALIGNED)[list(model.wrench_rows)]
            for c in model.contacts
        ]
    )
    for est in (cg.EnergyEstimator(model, geometry="linear"), cg.PinvEstimator(model)):
        e = est.estimate(q, z, z)
        w = e.wrench.ravel()
        assert e.wrench[:, 1].sum() == pytest.approx(model.weight, rel=EXACT)
        assert abs(e.wrench[:, 0].sum()) < EXACT * model.weight
        # g(q) = S^T tau + J^T w: joint torques are the gravity torques less the contact part
        tau = np.concatenate([np.zeros(3), e.joint_torque])
        assert rel_err(tau + J.T @ w, g) < EXACT * 10


def test_stiffer_leg_carries_more(model: cg.RobotModel) -> None:
    from castigliano.exo2d import scaled_law

    stiff = model.with_laws({f"right_{j}": scaled_law(model, f"right_{j}", 2.0) for j in ("hip", "knee", "ankle")})
    q = stance_q(model, (0.02, 0.9, 0.05), 0.0, 0.0)
    z = zeros(model)
    same = cg.EnergyEstimator(model, geometry="linear").estimate(q, z, z)
    e = cg.EnergyEstimator(stiff, geometry="linear").estimate(q, z, z)
    assert same.component("left", "Fz") == pytest.approx(same.component("right", "Fz"), rel=SOLVER)
    assert e.component("right", "Fz") > 1.2 * e.component("left", "Fz")
    with pytest.raises(cg.InputError, match="left_pelvis_x"):
        scaled_law(model, "left_pelvis_x", 2.0)  # a linear law: nothing to scale coefficient-wise
    # the pseudo-inverse knows nothing about stiffness
    p = cg.PinvEstimator(stiff).estimate(q, z, z)
    assert p.component("right", "Fz") == pytest.approx(p.component("left", "Fz"), rel=SOLVER)


def test_scaling_all_stiffnesses_leaves_the_split_unchanged(model: cg.RobotModel) -> None:
    Q, QD, QDD = random_stances(model, 5, seed=4)
    # linear laws: any common factor
    a = cg.EnergyEstimator(linearized(model), geometry="linear").estimate_batch(Q, QD, QDD)
    b = cg.EnergyEstimator(linearized(model, 7.0), geometry="linear").estimate_batch(Q, QD, QDD)
    assert rel_err(a.wrench, b.wrench) < SOLVER
    # nonlinear laws: scaling the deflection axis, f_c(a) = f(a / c), scales every deflection
    c = 2.5
    laws = {}
    for e in model.elements:
        if isinstance(e.law, cg.CubicLaw):
            k0, k1, k2, k3 = e.law.k
            lo, hi = e.law.deflection_range
            laws[e.joint] = cg.CubicLaw(k0, k1 / c, k2 / c**2, k3 / c**3, (c * lo, c * hi))
        else:
            laws[e.joint] = cg.LinearLaw(e.law.k / c, e.law.k0)
    soft = model.with_laws(laws)
    x = cg.EnergyEstimator(model, geometry="linear").estimate_batch(Q, QD, QDD)
    y = cg.EnergyEstimator(soft, geometry="linear").estimate_batch(Q, QD, QDD)
    assert rel_err(x.wrench, y.wrench) < SOLVER
    assert rel_err(y.deflection, c * x.deflection) < SOLVER
    # whereas scaling the load axis of a nonlinear law does change the split
    stiff = model.with_laws(
        {
            e.joint: cg.CubicLaw(*(3 * k for k in e.law.k), deflection_range=e.law.deflection_range)
            for e in model.elements
            if isinstance(e.law, cg.CubicLaw)
        }
    )
    s = cg.EnergyEstimator(stiff, geometry="linear").estimate_batch(Q, QD, QDD)
    assert rel_err(s.wrench, x.wrench) > 1e-4


def _offset_contacts(model: cg.RobotModel, offsets: dict[str, list[float]]) -> cg.RobotModel:
    spec = copy.deepcopy(dict(model.spec))
    for c in spec["contact"]:
        c["point"] = offsets[c["name"]]
    return model_from_spec(spec)


def test_reference_point_invariance(model: cg.RobotModel) -> None:
    """Expressing the wrenches at other points maps the energy solution exactly (w' = X w);
    the pseudo-inverse solution changes."""
    offsets = {"left": [0.12, 0.0, 0.03], "right": [-0.06, 0.0, 0.05]}
    moved = _offset_contacts(model, offsets)
    Q, QD, QDD = random_stances(model, 10, seed=21)
    for cls, invariant in ((cg.EnergyEstimator, True), (cg.PinvEstimator, False)):
        a = cls(model).estimate_batch(Q, QD, QDD)
        b = cls(moved).estimate_batch(Q, QD, QDD)
        # transport a's wrenches to b's points: F' = F, M'_y = M_y + r_z F_x - r_x F_z, r = c - c'
        r = a.contact_point - b.contact_point
        mapped = a.wrench.copy()
        mapped[..., 2] = a.wrench[..., 2] + r[..., 2] * a.wrench[..., 0] - r[..., 0] * a.wrench[..., 1]
        err = rel_err(b.wrench, mapped)
        if invariant:
            assert err < SOLVER
            assert rel_err(b.energy, a.energy) < SOLVER
            assert rel_err(b.joint_torque, a.joint_torque) < SOLVER
        else:
            assert err > 1e-3
    # centres of pressure are physical: moving the contact point within the sole plane keeps them
    # (the CoP lies on the horizontal plane through the contact point: keep that point on the sole)
    in_plane = _offset_contacts(model, {"left": [0.12, 0.0, 0.0], "right": [-0.06, 0.0, 0.0]})
    a = cg.EnergyEstimator(model, geometry="linear").estimate_batch(Q, QD, QDD)
    b = cg.EnergyEstimator(in_plane, geometry="linear").estimate_batch(Q, QD, QDD)
    assert rel_err(b.cop, a.cop) < SOLVER


def test_length_scale_does_not_change_the_energy_solution(model: cg.RobotModel, exo_spec: dict) -> None:
    spec = copy.deepcopy(exo_spec)
    spec["model"]["length_scale"] = 0.1
    other = model_from_spec(spec)
    Q, QD, QDD = random_stances(model, 10, seed=12)
    a = cg.EnergyEstimator(model, geometry="linear").estimate_batch(Q, QD, QDD)
    b = cg.EnergyEstimator(other, geometry="linear").estimate_batch(Q, QD, QDD)
    assert rel_err(a.wrench, b.wrench) < SOLVER


# ---- contact states -----------------------------------------------------------------------


def test_single_stance_is_determinate(model: cg.RobotModel) -> None:
    q = stance_q(model, (0.0, 0.9, 0.0), 0.0, 0.0)
    z = zeros(model)
    e = cg.EnergyEstimator(model, geometry="linear").estimate(q, z, z, contacts=["left"])
    p = cg.PinvEstimator(model).estimate(q, z, z, contacts=["left"])
    assert e.status & cg.Status.DETERMINATE and e.null_space_dim == 0 and e.iterations == 0
    assert e.component("left", "Fz") == pytest.approx(model.weight, rel=EXACT)
    assert np.all(e.wrench[1] == 0) and not e.active[1]
    assert rel_err(e.wrench, p.wrench) < EXACT
    assert np.isnan(e.cop[1]).all()


def test_no_contact(model: cg.RobotModel) -> None:
    q = stance_q(model, (0.0, 0.9, 0.0), 0.0, 0.0)
    z = zeros(model)
    t = cg.Dynamics(model)(q, z, z)
    e = cg.EnergyEstimator(model, geometry="linear").estimate(q, z, z, contacts=[])
    assert e.status & cg.Status.NO_CONTACT
    assert e.status & cg.Status.BASE_UNBALANCED  # nothing holds the weight
    assert not e.ok
    assert e.equilibrium_residual == pytest.approx(np.linalg.norm(t.tau_base), rel=EXACT)
    assert rel_err(e.joint_torque, t.tau_joints) < EXACT
    # in free fall the base rows vanish and the sample is consistent
    qdd = np.zeros(model.nv)
    qdd[1] = -model.gravity
    ff = cg.EnergyEstimator(model, geometry="linear").estimate(q, z, qdd, contacts=[])
    assert ff.ok and ff.equilibrium_residual < 1e-9


def test_rigid_pelvis_and_stretched_legs_leave_one_direction_unresolved(model: cg.RobotModel, geometry) -> None:  # type: ignore[no-untyped-def]
    rigid = model_from_spec(
        {**model.spec, "compliance": [c for c in model.spec["compliance"] if "pelvis" not in c["joint"]]}
    )
    height = geometry.thigh + geometry.shank + geometry.ankle_height
    q = stance_q(rigid, (0.0, height - 1e-12, 0.0), 0.0, 0.0)
    z = zeros(model)
    e = cg.EnergyEstimator(rigid, geometry="linear").estimate(q, z, z)
    assert e.status & cg.Status.RANK_DEFICIENT
    assert e.unresolved_dim == 1 and e.null_space_dim == 3
    assert e.status & cg.Status.CONVERGED and e.ok
    # the vertical internal force is undecided: the documented rule (minimum norm) splits it equally
    assert e.component("left", "Fz") == pytest.approx(e.component("right", "Fz"), rel=SOLVER)
    # the pelvis springs resolve it in the same pose
    full = cg.EnergyEstimator(model, geometry="linear").estimate(stance_q(model, (0.0, height - 1e-12, 0.0)), z, z)
    assert not full.status & cg.Status.RANK_DEFICIENT and full.unresolved_dim == 0


def test_batch_matches_streaming_and_contact_changes(model: cg.RobotModel) -> None:
    Q, QD, QDD = random_stances(model, 30, seed=6)
    flags = np.ones((30, 2), dtype=bool)
    flags[10:15, 1] = False  # right foot lifted
    flags[20:22, 0] = False
    est = cg.EnergyEstimator(model, geometry="linear")
    batch = est.estimate_batch(Q, QD, QDD, contacts=flags)
    for i in range(30):
        s = est.estimate(Q[i], QD[i], QDD[i], contacts=flags[i])
        assert rel_err(s.wrench, batch.wrench[i]) < SOLVER
        assert s.null_space_dim == (3 if flags[i].all() else 0)
    assert np.all(batch.wrench[10:15, 1] == 0)
    named = est.estimate_batch(Q, QD, QDD, contacts={"left": flags[:, 0], "right": flags[:, 1]})
    assert np.array_equal(named.wrench, batch.wrench)


def test_warm_start_saves_iterations(model: cg.RobotModel) -> None:
    from castigliano.exo2d import weight_shift

    _, Q, QD, QDD = weight_shift(model, duration=1.0, rate=200.0)
    warm = cg.EnergyEstimator(model, geometry="linear").estimate_batch(Q, QD, QDD)
    cold = cg.EnergyEstimator(model, geometry="linear", warm_start=False).estimate_batch(Q, QD, QDD)
    assert rel_err(warm.wrench, cold.wrench) < SOLVER
    assert warm.iterations[1:].mean() < cold.iterations[1:].mean()


# ---- flags ------------------------------------------------------------------------------


def test_flags_out_of_range_cop_outside_sole_and_tension(model: cg.RobotModel) -> None:
    z = zeros(model)
    # pelvis far ahead of both feet: CoPs pushed beyond the toes
    q = stance_q(model, (0.3, 0.85, 0.0), 0.0, 0.0)
    e = cg.EnergyEstimator(model, geometry="linear").estimate(q, z, z)
    assert e.status & cg.Status.COP_OUTSIDE_SOLE
    assert not e.cop_inside_sole.all()
    # a violent upward acceleration overloads the springs beyond their declared range
    qdd = np.zeros(model.nv)
    qdd[1] = 200.0
    e = cg.EnergyEstimator(model, geometry="linear").estimate(stance_q(model, (0.0, 0.85, 0.0)), z, qdd)
    assert e.status & cg.Status.OUT_OF_RANGE
    assert np.max(np.abs(e.deflection[:6])) > 0.3
    # a downward acceleration beyond g: the feet would have to pull on the ground
    qdd[1] = -15.0
    e = cg.EnergyEstimator(model, geometry="linear").estimate(stance_q(model, (0.0, 0.85, 0.0)), z, qdd)
    assert e.status & cg.Status.TENSILE_CONTACT
    assert "TENSILE_CONTACT" in e.status_text()


# ---- property-based: any stance, any stiffening ------------------------------------------


@settings(max_examples=40, deadline=None)
@given(
    feet=st.tuples(st.floats(-0.25, 0.25), st.floats(-0.25, 0.25)),
    height=st.floats(0.80, 0.95),
    pitch=st.floats(-0.15, 0.15),
    k3_scale=st.floats(0.0, 3.0),
    right_scale=st.floats(0.3, 3.0),
)
def test_solver_properties(
    model: cg.RobotModel, feet, height: float, pitch: float, k3_scale: float, right_scale: float
) -> None:  # type: ignore[no-untyped-def]
    laws = {}
    for e in model.elements:
        if isinstance(e.law, cg.CubicLaw):
            k0, k1, k2, k3 = e.law.k
            s = right_scale if e.joint.startswith("right") else 1.0
            laws[e.joint] = cg.CubicLaw(k0, s * k1, s * k2, s * k3_scale * k3, e.law.deflection_range)
    m = model.with_laws(laws)
    try:
        q = stance_q(m, (0.5 * (feet[0] + feet[1]), height, pitch), feet[0], feet[1])
    except cg.InputError:
        return
    z = zeros(m)
    e = cg.EnergyEstimator(m, geometry="linear").estimate(q, z, z)
    p = cg.PinvEstimator(m).estimate(q, z, z)
    assert e.status & cg.Status.CONVERGED
    assert e.compatibility_residual <= 1e-10
    assert e.iterations <= 10
    assert e.energy <= p.energy * (1 + 1e-12)
    assert e.wrench[:, 1].sum() == pytest.approx(m.weight, rel=1e-12)


def test_springs_carrying_only_round_off_converge(model: cg.RobotModel) -> None:
    """Spring loads of round-off size (here: gravity scaled by 1e-18 after the estimator was built
    for the real robot, so every load is ~1e-16 N against a 483 N weight; a quadruped whose clamped
    feet take the weight is the real case) have nothing to decide: the sample converges at once,
    instead of 56 iterations of noise over noise ending MAX_ITER (issue 8)."""
    import pinocchio as pin

    robot = cg.load_model("exo2d")  # its own Pinocchio model: the gravity is changed below
    q = stance_q(robot, (0.05, 0.88, 0.03), -0.15, 0.15)
    z = zeros(robot)
    est = cg.EnergyEstimator(robot, geometry="linear")  # its round-off floor is set by the real weight
    real = est.estimate(q, z, z)
    robot.pin.gravity = pin.Motion(np.array([0.0, 0.0, -9.81e-18]), np.zeros(3))
    est.dynamics = cg.Dynamics(robot)
    est.reset()
    e = est.estimate(q, z, z)
    assert e.ok and e.status & cg.Status.CONVERGED and int(e.iterations) < 10  # (warm-started from the real sample)
    assert np.abs(e.wrench).max() < 1e-14 and real.ok


def test_ok_means_physically_plausible(model: cg.RobotModel) -> None:
    """`ok` is false for an implausible force (here: a base acceleration of 1e6 m/s^2, a unit
    error's size), a tensile contact and a deflection outside its law's range, not only for a
    failed solve (issue 8)."""
    q = stance_q(model, (0.05, 0.88, 0.03), -0.15, 0.15)
    z = zeros(model)
    est = cg.EnergyEstimator(model)
    assert est.estimate(q, z, z).ok
    qdd = zeros(model)
    qdd[1] = 1e6  # [m/s^2]
    wild = est.estimate(q, z, qdd)
    assert wild.status & cg.Status.IMPLAUSIBLE_WRENCH and not wild.ok
    qdd[1] = -3 * model.gravity  # pulled down at 2 g: the feet must pull on the ground
    pulled = est.estimate(q, z, qdd)
    assert pulled.status & cg.Status.TENSILE_CONTACT and not pulled.ok
    for flag in (cg.Status.OUT_OF_RANGE, cg.Status.TENSILE_CONTACT, cg.Status.IMPLAUSIBLE_WRENCH):
        assert flag in cg.Status.failures()
    assert cg.Status.COP_OUTSIDE_SOLE not in cg.Status.failures()  # a warning: a CoP at the sole's edge
