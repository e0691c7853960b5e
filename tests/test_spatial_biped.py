"""castigliano on "any robot from a URDF plus a model file": a spatial biped in double support.

The biped (``tests/biped.py``) has a free-flyer base, 6 series elastic joints per leg and a
6-component wrench per foot, so in double support the base rows leave a 12 - 6 = 6
dimensional null space that only the springs resolve. Every check here is computed
independently of the library's own dynamics code (Pinocchio directly, SciPy null spaces, the
CasADi/IPOPT estimator), or is a physical symmetry of the robot.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
from scipy.linalg import null_space

import castigliano as cg
from biped import LEG_JOINTS, SIDES, sole_placements, stance_configuration, stance_motion, write_biped
from castigliano.laws import CubicLaw, LinearLaw


@pytest.fixture(autouse=True)
def _unconstrained(monkeypatch: pytest.MonkeyPatch) -> None:
    """These tests check the unconstrained solve (docs/design.md §2) on random states, many of which
    pull on a foot: contact inequalities are off here (tested in test_contacts.py)."""
    from castigliano.estimators.base import Estimator

    monkeypatch.setitem(Estimator.__init__.__kwdefaults__, "constraints", False)


LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
MIRROR_WRENCH = np.array([1.0, -1.0, 1.0, -1.0, 1.0, -1.0])  # (Fx, Fy, Fz, Mx, My, Mz) under y -> -y
#: sign of each leg joint's angle under the mirror image: axes along x or z flip, along y stay
MIRROR_JOINT = {
    "hip_yaw": -1.0,
    "hip_roll": -1.0,
    "hip_pitch": 1.0,
    "knee": 1.0,
    "ankle_pitch": 1.0,
    "ankle_roll": -1.0,
}

#: double-stance poses: level and symmetric; leaning sideways; one foot forward (inverse
#: kinematics); pelvis pitched, robot turned and moved away from the origin
POSES = {
    "symmetric": {"knee": 0.6},
    "lean": {"knee": 0.7, "lean": 0.08},
    "step": {"knee": 0.8, "step": 0.12},
    "pitched_turned": {"knee": 0.9, "pitch": 0.15, "heading": 2.0, "position": (0.7, -1.3)},
}


def _model(tmp_path, **kw):
    return cg.load_model(write_biped(tmp_path, **kw))


def _zeros(model):
    return np.zeros(model.nv), np.zeros(model.nv)


def _contact_jacobian(model, q):
    """Stacked 6D contact Jacobians (world-aligned axes at the contact points), own pin.Data."""
    data = model.pin.createData()
    pin.computeJointJacobians(model.pin, data, q)
    return np.vstack([pin.getFrameJacobian(model.pin, data, c.frame_id, LWA) for c in model.contacts])


def _check_equations_of_motion(model, q, qd, qdd, est, rtol=1e-9):
    """``M qdd + h = S^T tau + J^T w`` with Pinocchio's RNEA and the estimate's tau and w."""
    tau_dyn = pin.rnea(model.pin, model.pin.createData(), q, qd, qdd)
    J = _contact_jacobian(model, q)
    rhs = np.concatenate([np.zeros(6), est.joint_torque]) + J.T @ est.wrench.reshape(-1)
    scale = max(np.max(np.abs(tau_dyn)), model.weight)
    np.testing.assert_allclose(rhs, tau_dyn, rtol=0, atol=rtol * scale)


def _compatibility_residual(model, q, est):
    """Castigliano's compatibility: the spring deflections do no work along any internal
    (self-equilibrated) wrench of the two feet, ``a . dl/dn = 0`` for ``n`` in the null space
    of the base rows. Returns ``max |N^T G a| / max_j sum_e |(G^T N)_ej a_e|``."""
    J = _contact_jacobian(model, q)
    N = null_space(J[:, :6].T)  # (12, 6) internal wrenches
    assert N.shape == (12, 6)
    B = J[:, 6:][:, model.element_indices].T @ N  # (springs, 6): -dl/dz
    a = est.deflection
    return np.max(np.abs(B.T @ a)) / np.max(np.abs(B * a[:, None]).sum(axis=0))


def _mirror_velocity(model, v):
    """The mirror image (y -> -y) of a generalized velocity / acceleration."""
    out = np.empty_like(v)
    out[:6] = v[:6] * np.array([1.0, -1.0, 1.0, -1.0, 1.0, -1.0])  # body-frame (v; w) of the level pelvis
    for side, other in (("left", "right"), ("right", "left")):
        for j in LEG_JOINTS:
            out[6 + model.joint_index(f"{other}_{j}")] = MIRROR_JOINT[j] * v[6 + model.joint_index(f"{side}_{j}")]
    return out


# -- loading ---------------------------------------------------------------------------------
@pytest.mark.parametrize("law", ["cubic", "linear"])
def test_model_loads_from_urdf_and_toml(tmp_path, law):
    path = write_biped(tmp_path, law=law)
    assert path.name == "biped.toml" and (tmp_path / "biped.urdf").exists()
    model = cg.load_model(path)
    assert model.base == "spatial"
    assert model.nq == 19 and model.nv == 18 and model.n_joints == 12
    assert model.wrench_dim == 6
    assert model.wrench_components == ("Fx", "Fy", "Fz", "Mx", "My", "Mz")
    assert model.contact_names == ("left", "right")
    assert [model.pin.frames[c.frame_id].name for c in model.contacts] == ["left_sole", "right_sole"]
    assert all(c.sole is not None and c.sole.shape == (4, 2) for c in model.contacts)
    assert len(model.elements) == 12
    assert set(model.element_names) == {f"{s}_{j}" for s in SIDES for j in LEG_JOINTS}
    assert all(e.kind == "rotational" for e in model.elements)
    assert all(isinstance(e.law, CubicLaw if law == "cubic" else LinearLaw) for e in model.elements)
    assert model.total_mass == pytest.approx(20.0 + 2 * 9.8, rel=1e-12)
    assert model.weight == pytest.approx(model.total_mass * 9.81, rel=1e-12)
    # the sole frames are 0.93 m below the pelvis origin with straight legs
    soles = sole_placements(model, model.neutral())
    np.testing.assert_allclose(soles["left"].translation, [0.0, 0.1, -0.93], atol=1e-12)
    np.testing.assert_allclose(soles["right"].translation, [0.0, -0.1, -0.93], atol=1e-12)


def test_right_leg_stiffness_scale_is_written(tmp_path):
    model = _model(tmp_path, stiffness_scale_right=2.0)
    laws = dict(zip(model.element_names, (e.law for e in model.elements)))
    for j in LEG_JOINTS:
        kl, kr = laws[f"left_{j}"].k, laws[f"right_{j}"].k
        assert kr[1] == 2 * kl[1] and kr[3] == 2 * kl[3] and 300 <= kl[1] <= 800


# -- static double stance --------------------------------------------------------------------
@pytest.mark.parametrize("pose", list(POSES))
def test_static_double_stance(tmp_path, pose):
    model = _model(tmp_path)
    q = stance_configuration(model, **POSES[pose])
    qd, qdd = _zeros(model)
    est = cg.EnergyEstimator(model, geometry="linear").estimate(q, qd, qdd)
    assert cg.Status(int(est.status)) == cg.Status.CONVERGED, est.status_text()
    assert est.null_space_dim == 6 and est.unresolved_dim == 0
    assert est.wrench.shape == (2, 6)
    W = model.weight
    F = est.wrench[:, :3].sum(axis=0)
    assert F[2] == pytest.approx(W, rel=1e-9)
    assert abs(F[0]) < 1e-9 * W and abs(F[1]) < 1e-9 * W
    assert np.all(est.wrench[:, 2] > 0.2 * W)  # both feet really carry the robot
    _check_equations_of_motion(model, q, qd, qdd, est)
    # at rest the net centre of pressure is under the centre of mass
    c = pin.centerOfMass(model.pin, model.pin.createData(), q)
    p = est.contact_point
    M = (np.cross(p, est.wrench[:, :3]) + est.wrench[:, 3:]).sum(axis=0)
    np.testing.assert_allclose(M, np.cross(c, [0.0, 0.0, W]), atol=1e-9 * W)
    # contact points are the soles on the ground
    soles = sole_placements(model, q)
    np.testing.assert_allclose(p, [soles["left"].translation, soles["right"].translation], atol=1e-12)
    np.testing.assert_allclose(p[:, 2], 0.0, atol=1e-9)
    # the energy minimum: compatibility of the spring deflections
    assert _compatibility_residual(model, q, est) < 1e-8
    assert np.all(np.abs(est.deflection) < 0.4)
    assert bool(np.all(est.cop_inside_sole))


def test_heading_and_position_invariance(tmp_path):
    """Turning the whole robot about the vertical and moving it turns the wrenches with it."""
    model = _model(tmp_path)
    rng = np.random.default_rng(7)
    kw = {"knee": 0.7, "lean": 0.05, "step": -0.1}
    q0 = stance_configuration(model, **kw)
    qd, qdd = stance_motion(model, q0, rng)  # body-frame base velocities: unchanged by the turn
    e0 = cg.EnergyEstimator(model, geometry="linear").estimate(q0, qd, qdd)
    h = 1.1
    q1 = stance_configuration(model, heading=h, position=(2.0, -0.5), **kw)
    e1 = cg.EnergyEstimator(model, geometry="linear").estimate(q1, qd, qdd)
    Rz = pin.utils.rpyToMatrix(0.0, 0.0, h)
    scale = np.max(np.abs(e0.wrench))
    for c in range(2):
        np.testing.assert_allclose(e1.wrench[c, :3], Rz @ e0.wrench[c, :3], atol=1e-9 * scale)
        np.testing.assert_allclose(e1.wrench[c, 3:], Rz @ e0.wrench[c, 3:], atol=1e-9 * scale)
    np.testing.assert_allclose(e1.joint_torque, e0.joint_torque, atol=1e-9 * scale)
    _check_equations_of_motion(model, q1, qd, qdd, e1)


# -- agreement with the independent NLP solver -----------------------------------------------
def test_agrees_with_nlp_on_random_double_stance_states(tmp_path):
    pytest.importorskip("casadi")
    from castigliano.estimators.nlp import NlpEstimator

    model = _model(tmp_path)
    rng = np.random.default_rng(20240613)
    energy = cg.EnergyEstimator(model, geometry="linear")
    nlp = NlpEstimator(model)
    worst = 0.0
    n_states = 24
    for i in range(n_states):
        q = stance_configuration(
            model,
            knee=rng.uniform(0.6, 1.1),
            lean=rng.uniform(-0.1, 0.1),
            step=rng.uniform(-0.15, 0.15),
            pitch=rng.uniform(-0.15, 0.15),
            heading=rng.uniform(-np.pi, np.pi),
        )
        if i < 20:  # feet planted: motions the robot can make in double support
            qd, qdd = stance_motion(model, q, rng, speed=0.3, acceleration=1.0 if i < 10 else 3.0)
        else:  # arbitrary state (the estimators do not need the feet to be still)
            qd, qdd = rng.normal(0.0, 0.3, model.nv), rng.normal(0.0, 1.0, model.nv)
        e = energy.estimate(q, qd, qdd)
        n = nlp.estimate(q, qd, qdd)
        # random accelerations can put a CoP beyond its sole's margin: an error flag of the result, not of the solve
        failed = int(e.status) & int(cg.Status.failures()) & ~int(cg.Status.COP_BEYOND_MARGIN)
        assert e.status & cg.Status.CONVERGED and not failed, (i, e.status_text())
        assert n.status & cg.Status.CONVERGED, (i, n.status_text())
        assert e.null_space_dim == 6 and n.null_space_dim == 6
        assert not e.status & cg.Status.OUT_OF_RANGE  # the NLP uses the raw cubic: stay in range
        _check_equations_of_motion(model, q, qd, qdd, e)
        _check_equations_of_motion(model, q, qd, qdd, n, rtol=1e-8)
        worst = max(worst, np.max(np.abs(e.wrench - n.wrench)) / np.max(np.abs(e.wrench)))
        np.testing.assert_allclose(n.joint_torque, e.joint_torque, rtol=0, atol=1e-6 * np.max(np.abs(e.joint_torque)))
    assert worst < 1e-7


# -- symmetry and stiffness --------------------------------------------------------------------
def test_symmetric_stance_gives_mirror_symmetric_wrenches(tmp_path):
    model = _model(tmp_path)
    est = cg.EnergyEstimator(model, geometry="linear")
    rng = np.random.default_rng(3)
    W = model.weight
    for knee, pitch in ((0.6, 0.0), (1.0, 0.1)):
        q = stance_configuration(model, knee=knee, pitch=pitch)
        # static, then a mirror-symmetric motion (symmetrized random velocities/accelerations)
        qd0, qdd0 = stance_motion(model, q, rng)
        for qd, qdd in (_zeros(model), (qd0 + _mirror_velocity(model, qd0), qdd0 + _mirror_velocity(model, qdd0))):
            np.testing.assert_allclose(_mirror_velocity(model, qd), qd, atol=1e-15)
            e = est.estimate(q, qd, qdd)
            assert e.status & cg.Status.CONVERGED
            wl, wr = e.wrench
            assert wl[2] == pytest.approx(wr[2], rel=1e-9)
            np.testing.assert_allclose(wr, MIRROR_WRENCH * wl, rtol=0, atol=1e-9 * W)
            for j in LEG_JOINTS:
                assert e.torque(f"right_{j}") == pytest.approx(MIRROR_JOINT[j] * e.torque(f"left_{j}"), abs=1e-9 * W)
    # at rest both feet carry half the weight
    q = stance_configuration(model, knee=0.6)
    e = est.estimate(q, *_zeros(model))
    np.testing.assert_allclose(e.wrench[:, 2], [W / 2, W / 2], rtol=1e-9)


def test_stiffer_right_leg_carries_more_load(tmp_path):
    """Springs twice as stiff in the right leg: with bent knees the right foot takes more of
    the weight (the stiffer support attracts load); the softer leg likewise takes less."""
    W = None
    fz = {}
    for scale in (1.0, 2.0, 0.5):
        model = _model(tmp_path / f"s{scale}", stiffness_scale_right=scale)
        W = model.weight
        q = stance_configuration(model, knee=0.8)
        e = cg.EnergyEstimator(model, geometry="linear").estimate(q, *_zeros(model))
        assert cg.Status(int(e.status)) == cg.Status.CONVERGED
        assert e.wrench[:, 2].sum() == pytest.approx(W, rel=1e-9)
        _check_equations_of_motion(model, q, *_zeros(model), e)
        fz[scale] = e.wrench[:, 2]
    assert fz[1.0][0] == pytest.approx(fz[1.0][1], rel=1e-9)
    assert fz[2.0][1] - fz[2.0][0] > 0.05 * W  # ~ 45 N of a 388 N weight
    assert fz[0.5][0] - fz[0.5][1] > 0.05 * W
    # the more bent the knees, the more the knee springs carry the weight and the larger the shift
    model = _model(tmp_path / "deep", stiffness_scale_right=2.0)
    shift = []
    for knee in (0.3, 0.6, 1.0):
        e = cg.EnergyEstimator(model, geometry="linear").estimate(
            stance_configuration(model, knee=knee), *_zeros(model)
        )
        shift.append(e.wrench[1, 2] - e.wrench[0, 2])
    assert 0 < shift[0] < shift[1] < shift[2]


def test_straight_legs_split_the_weight_by_statics(tmp_path):
    """Straight knees, ankles under the hips: a vertical foot force loads no spring, so the
    springs only see the roll moments Mx; the energy minimum has Mx = 0 at both feet and the
    vertical split is the statically determinate one (equal), whatever the stiffnesses."""
    model = _model(tmp_path, stiffness_scale_right=2.0)
    e = cg.EnergyEstimator(model, geometry="linear").estimate(stance_configuration(model, knee=0.0), *_zeros(model))
    assert e.status & cg.Status.CONVERGED and e.null_space_dim == 6
    W = model.weight
    np.testing.assert_allclose(e.wrench[:, 2], [W / 2, W / 2], rtol=1e-9)
    np.testing.assert_allclose(e.wrench[:, 3], 0.0, atol=1e-9 * W)


def test_linear_laws_mirror_of_inverse_stiffness_ratio(tmp_path):
    """Linear springs: scaling every spring by the same factor leaves the split unchanged, so a
    right leg twice as stiff is the mirror image of a right leg half as stiff."""
    e = {}
    for scale in (2.0, 0.5):
        model = _model(tmp_path / f"s{scale}", stiffness_scale_right=scale, law="linear")
        q = stance_configuration(model, knee=0.8)
        e[scale] = cg.EnergyEstimator(model, geometry="linear").estimate(q, *_zeros(model))
    W = model.weight
    np.testing.assert_allclose(e[2.0].wrench[1], MIRROR_WRENCH * e[0.5].wrench[0], atol=1e-9 * W)
    np.testing.assert_allclose(e[2.0].wrench[0], MIRROR_WRENCH * e[0.5].wrench[1], atol=1e-9 * W)


# -- single support --------------------------------------------------------------------------
def test_single_support_is_determinate(tmp_path):
    model = _model(tmp_path)
    W = model.weight
    est = cg.EnergyEstimator(model, geometry="linear")
    # leaning over the left foot: the centre of mass is above the left sole
    q = stance_configuration(model, knee=0.6, lean=-0.15)
    qd, qdd = _zeros(model)
    e = est.estimate(q, qd, qdd, contacts=["left"])
    assert cg.Status(int(e.status)) == cg.Status.DETERMINATE, e.status_text()
    assert e.null_space_dim == 0 and e.iterations == 0
    assert e.component("left", "Fz") == pytest.approx(W, rel=1e-9)
    np.testing.assert_allclose(e.wrench[0, [0, 1, 5]], 0.0, atol=1e-9 * W)
    np.testing.assert_array_equal(e.wrench[1], 0.0)
    assert list(e.active) == [True, False]
    _check_equations_of_motion(model, q, qd, qdd, e)
    c = pin.centerOfMass(model.pin, model.pin.createData(), q)
    np.testing.assert_allclose(e.cop[0, :2], c[:2], atol=1e-9)
    assert bool(e.cop_inside_sole[0])
    # the same through a boolean mask
    e2 = est.estimate(q, qd, qdd, contacts=np.array([True, False]))
    np.testing.assert_allclose(e2.wrench, e.wrench, atol=1e-12 * W)
    # standing on the left foot in the symmetric pose: the CoP leaves the sole (it would fall)
    q = stance_configuration(model, knee=0.6)
    e = est.estimate(q, qd, qdd, contacts=["left"])
    # far beyond the sole's 10 % margin: an error (issue 8)
    assert cg.Status(int(e.status)) == cg.Status.DETERMINATE | cg.Status.COP_OUTSIDE_SOLE | cg.Status.COP_BEYOND_MARGIN
    assert e.component("left", "Fz") == pytest.approx(W, rel=1e-9)
    assert not e.cop_inside_sole[0] and not e.ok


# -- batch -----------------------------------------------------------------------------------
def test_batch_equals_streaming(tmp_path):
    model = _model(tmp_path)
    rng = np.random.default_rng(11)
    S = 16
    Q, QD, QDD = np.empty((S, model.nq)), np.empty((S, model.nv)), np.empty((S, model.nv))
    q = stance_configuration(model, knee=0.8, step=0.05, pitch=0.05, heading=0.3)
    for i in range(S):
        qd, qdd = stance_motion(model, q, rng)
        Q[i], QD[i], QDD[i] = q, qd, qdd
        q = pin.integrate(model.pin, q, 0.01 * qd)  # drifts slowly along a planted-feet motion
    active = np.ones((S, 2), dtype=bool)
    active[5:8, 1] = False  # right foot lifted
    active[12, 0] = False  # left foot lifted
    batch = cg.EnergyEstimator(model, geometry="linear").estimate_batch(Q, QD, QDD, contacts=active)
    assert len(batch) == S and batch.wrench.shape == (S, 2, 6)
    stream = cg.EnergyEstimator(model, geometry="linear")
    W = model.weight
    for i in range(S):
        names = [c for c, a in zip(model.contact_names, active[i]) if a]
        e = stream.estimate(Q[i], QD[i], QDD[i], contacts=names)
        b = batch[i]
        assert int(b.status) == int(e.status)
        assert int(b.null_space_dim) == int(e.null_space_dim) == (6 if active[i].all() else 0)
        np.testing.assert_allclose(b.wrench, e.wrench, rtol=0, atol=1e-9 * W)
        np.testing.assert_allclose(b.joint_torque, e.joint_torque, rtol=0, atol=1e-9 * W)
        np.testing.assert_allclose(b.deflection, e.deflection, rtol=0, atol=1e-12)
        np.testing.assert_allclose(b.complementary_energy, e.complementary_energy, rtol=0, atol=1e-9)
        _check_equations_of_motion(model, Q[i], QD[i], QDD[i], b)
