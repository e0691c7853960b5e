"""The compiled forward kinematics (castigliano.kinematics) against Pinocchio, to round-off.

Models: the built-in exo2d (planar composite root), the spatial biped of tests/biped.py (free
flyer), and a test chain with every supported joint type at random placements (URDF: revolute
and prismatic, aligned and unaligned, continuous = unbounded) under both root kinds, the planar
composite given non-trivial inner placements.
"""

from __future__ import annotations

import time

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import castigliano as cg
from biped import write_biped
from castigliano.errors import ModelError, UnknownNameError
from castigliano.estimators import _kinematics as K
from castigliano.kinematics import KinematicTree, body_inertias, log3
from tolerances import EXACT, FD, rel_err

# -- models -------------------------------------------------------------------------------------
_CHAIN = [  # (joint type, axis, xyz, rpy)
    ("revolute", "1 0 0", (0.1, 0.0, -0.05), (0.1, -0.2, 0.3)),
    ("revolute", "0 0.6 0.8", (0.0, 0.12, -0.3), (-0.4, 0.2, 0.1)),
    ("continuous", "0 1 0", (0.02, -0.01, -0.25), (0.0, 0.5, -0.3)),
    ("continuous", "0.48 -0.6 0.64", (0.05, 0.0, -0.2), (0.3, 0.1, 0.2)),
    ("prismatic", "0 0 1", (0.0, 0.03, -0.1), (0.2, 0.0, -0.1)),
    ("prismatic", "0.36 0.48 0.8", (-0.04, 0.0, -0.1), (-0.1, 0.3, 0.7)),
    ("revolute", "0 0 1", (0.0, 0.0, -0.15), (0.6, -0.5, 0.4)),
]
_EXPECTED_TYPES = ["RX", "RevoluteUnaligned", "RUBY", "RevoluteUnboundedUnaligned", "PZ", "PrismaticUnaligned", "RZ"]


def _chain_urdf() -> str:
    inertial = (
        '<inertial><mass value="1"/><inertia ixx="0.01" iyy="0.01" izz="0.01" ixy="0" ixz="0" iyz="0"/></inertial>'
    )
    out = ['<robot name="chain">', f'<link name="l0">{inertial}</link>']
    for i, (kind, axis, xyz, rpy) in enumerate(_CHAIN, start=1):
        out.append(f'<link name="l{i}">{inertial}</link>')
        limit = '<limit lower="-2" upper="2" effort="1" velocity="1"/>' if kind != "continuous" else ""
        out.append(
            f'<joint name="j{i}" type="{kind}"><parent link="l{i - 1}"/><child link="l{i}"/>'
            f'<origin xyz="{" ".join(map(str, xyz))}" rpy="{" ".join(map(str, rpy))}"/><axis xyz="{axis}"/>{limit}</joint>'
        )
    out.append('<link name="tip"/>')
    out.append(
        f'<joint name="tip_joint" type="fixed"><parent link="l{len(_CHAIN)}"/><child link="tip"/>'
        '<origin xyz="0.03 -0.02 -0.09" rpy="0.2 0.3 -0.1"/></joint>'
    )
    # a branch off the root body: a second contact on another subtree
    out.append(f'<link name="side">{inertial}</link>')
    out.append(
        '<joint name="side_joint" type="revolute"><parent link="l0"/><child link="side"/>'
        '<origin xyz="0 0.2 0" rpy="0 0 0.3"/><axis xyz="0 1 0"/><limit lower="-2" upper="2" effort="1" velocity="1"/>'
        "</joint>"
    )
    return "".join(out) + "</robot>"


def _planar_composite_offset() -> pin.JointModel:
    """PX, PZ, RY with non-trivial inner placements (the composite's product P0 M0 P1 M1 P2 M2)."""
    j = pin.JointModelComposite()
    j.addJoint(pin.JointModelPX(), pin.SE3(pin.rpy.rpyToMatrix(0.1, 0.2, 0.3), np.array([0.1, 0.0, 0.2])))
    j.addJoint(pin.JointModelPZ(), pin.SE3(pin.rpy.rpyToMatrix(-0.2, 0.1, 0.0), np.array([0.0, 0.3, 0.0])))
    j.addJoint(pin.JointModelRY(), pin.SE3(np.eye(3), np.array([0.05, 0.0, -0.1])))
    return j


def _chain_model(root: str) -> pin.Model:
    rj = pin.JointModelFreeFlyer() if root == "freeflyer" else _planar_composite_offset()
    pm = pin.buildModelFromXML(_chain_urdf(), rj)
    fid = pm.getFrameId("side")
    pm.addFrame(
        pin.Frame(
            "side_tip",
            pm.frames[fid].parentJoint,
            fid,
            pin.SE3(pin.rpy.rpyToMatrix(0.3, -0.2, 0.1), np.array([0.0, 0.0, -0.3])),
            pin.FrameType.OP_FRAME,
        )
    )
    return pm


@pytest.fixture(scope="module")
def biped(tmp_path_factory: pytest.TempPathFactory) -> cg.RobotModel:
    return cg.load_model(write_biped(tmp_path_factory.mktemp("biped")))


@pytest.fixture(scope="module", params=["exo2d", "biped", "chain_planar", "chain_freeflyer"])
def case(request: pytest.FixtureRequest, model: cg.RobotModel, biped: cg.RobotModel) -> tuple[pin.Model, list[str]]:
    if request.param == "exo2d":
        return model.pin, [c.frame for c in model.contacts]
    if request.param == "biped":
        return biped.pin, [c.frame for c in biped.contacts]
    pm = _chain_model(request.param.removeprefix("chain_"))
    return pm, ["tip", "side_tip", "l3"]


def _random_states(pm: pin.Model, n: int, seed: int, v_scale: float) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    pin.seed(seed)
    lo, hi = np.full(pm.nq, -2.5), np.full(pm.nq, 2.5)
    Q = np.array([pin.randomConfiguration(pm, lo, hi) for _ in range(n)])
    V = rng.normal(0.0, v_scale, (n, pm.nv))
    return Q, V


# -- extraction ---------------------------------------------------------------------------------
def test_tree_of_the_planar_root_and_the_chain_joint_types(model: cg.RobotModel) -> None:
    tree = KinematicTree.from_robot(model)
    assert tree.joint_names[:3] == ("root_joint[0]", "root_joint[1]", "root_joint[2]")
    assert tree.joint_index[:3, 1].tolist() == [K.PRISMATIC, K.PRISMATIC, K.REVOLUTE]
    assert tree.joint_index[:3, 2].tolist() == [0, 1, 2]  # q = (x, z, pitch)
    assert tree.frame_names == ("left_sole", "right_sole")
    assert not tree.joint_placement.flags.writeable
    pm = _chain_model("planar")
    assert [pm.joints[j].shortname().removeprefix("JointModel") for j in range(2, 2 + len(_CHAIN))] == _EXPECTED_TYPES


def test_unsupported_joint_is_refused_by_name() -> None:
    pm = pin.Model()
    jid = pm.addJoint(0, pin.JointModelFreeFlyer(), pin.SE3.Identity(), "base")
    pm.addJoint(jid, pin.JointModelSpherical(), pin.SE3.Identity(), "shoulder_ball")
    with pytest.raises(ModelError, match=r"shoulder_ball.*JointModelSpherical") as err:
        KinematicTree.from_pinocchio(pm, [])
    assert err.value.value == "shoulder_ball"


def test_unknown_frame_is_refused(model: cg.RobotModel) -> None:
    with pytest.raises(UnknownNameError, match="no_such_frame"):
        KinematicTree.from_pinocchio(model.pin, ["no_such_frame"])


def test_frame_index_out_of_range(model: cg.RobotModel) -> None:
    tree = KinematicTree.from_robot(model)
    with pytest.raises(ModelError, match="frame indices"):
        tree.frame_placements(model.neutral(), [2])


# -- against Pinocchio --------------------------------------------------------------------------
def test_integrate_matches_pinocchio(case: tuple[pin.Model, list[str]]) -> None:
    pm, frames = case
    tree = KinematicTree.from_pinocchio(pm, frames)
    for scale in (0.05, 1.0):  # deflection-sized and large tangent vectors
        Q, V = _random_states(pm, 200, seed=1, v_scale=scale)
        for q, v in zip(Q, V):
            assert rel_err(tree.integrate(q, v), pin.integrate(pm, q, v)) <= EXACT
    q_inplace = Q[0].copy()
    K.integrate(tree.arrays, q_inplace, V[0], q_inplace)  # q_out may be q
    assert rel_err(q_inplace, pin.integrate(pm, Q[0], V[0])) <= EXACT


def test_frame_placements_match_pinocchio(case: tuple[pin.Model, list[str]]) -> None:
    pm, frames = case
    tree = KinematicTree.from_pinocchio(pm, frames)
    data = pm.createData()
    fids = [pm.getFrameId(f) for f in frames]
    Q, _ = _random_states(pm, 200, seed=2, v_scale=1.0)
    for q in Q:
        pin.framesForwardKinematics(pm, data, q)
        pos, rot = tree.frame_placements(q)
        for i, fid in enumerate(fids):
            assert rel_err(pos[i], data.oMf[fid].translation) <= EXACT
            assert np.max(np.abs(rot[i] - data.oMf[fid].rotation)) <= EXACT
        # a subset, in another order
        pos2, rot2 = tree.frame_placements(q, [len(frames) - 1, 0])
        np.testing.assert_array_equal(pos2, pos[[-1, 0]])
        np.testing.assert_array_equal(rot2, rot[[-1, 0]])


def _log3_reference(R: np.ndarray) -> np.ndarray:
    """log3 through the quaternion (Eigen's conversion), accurate to round-off at every angle.
    ``pin.log3`` is not, just below pi: at pi - 5e-3 it is off by ~1e-11 (acos of a trace)."""
    quat = pin.Quaternion(R)
    x, y, z, w = quat.coeffs() / quat.norm()
    v = np.array([x, y, z]) * (1.0 if w >= 0 else -1.0)
    s = np.linalg.norm(v)
    return 2.0 * np.arctan2(s, abs(w)) / s * v if s > 0 else np.zeros(3)


def _pin_displacement(pm: pin.Model, data: pin.Data, fids: list[int], q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Today's Python path of ``_closure_gap``: integrate + framesForwardKinematics + oMf (log3
    through :func:`_log3_reference`)."""
    pin.framesForwardKinematics(pm, data, q)
    ref = [data.oMf[f].copy() for f in fids]
    pin.framesForwardKinematics(pm, data, pin.integrate(pm, q, v))
    return np.array(
        [
            np.concatenate(
                [data.oMf[f].translation - M.translation, _log3_reference(data.oMf[f].rotation @ M.rotation.T)]
            )
            for f, M in zip(fids, ref)
        ]
    )


def test_contact_displacement_matches_pinocchio(case: tuple[pin.Model, list[str]]) -> None:
    pm, frames = case
    tree = KinematicTree.from_pinocchio(pm, frames)
    data = pm.createData()
    fids = [pm.getFrameId(f) for f in frames]
    for scale in (1e-3, 0.05, 1.0):
        Q, V = _random_states(pm, 100, seed=3, v_scale=scale)
        for q, v in zip(Q, V):
            pos, rot = tree.frame_placements(q)
            got = tree.contact_displacement(q, v, pos, rot)
            expected = _pin_displacement(pm, data, fids, q, v)
            assert np.max(np.abs(got - expected)) <= EXACT * max(1.0, np.max(np.abs(expected)))
    # the batch driver (compiled loop over samples) gives the same rows
    P = np.empty((len(Q), len(frames), 3))
    R = np.empty((len(Q), len(frames), 3, 3))
    for s, q in enumerate(Q):
        P[s], R[s] = tree.frame_placements(q)
    out = np.empty((len(Q), len(frames), 6))
    idx = np.arange(len(frames), dtype=np.int64)
    K.contact_displacement_batch(tree.arrays, Q, V, idx, P, R, out, np.empty(pm.nq), tree.work())
    for s in range(len(Q)):
        np.testing.assert_array_equal(out[s], tree.contact_displacement(Q[s], V[s], P[s], R[s]))


def test_zero_tangent_gives_zero_displacement(biped: cg.RobotModel) -> None:
    tree = KinematicTree.from_robot(biped)
    Q, _ = _random_states(biped.pin, 20, seed=4, v_scale=1.0)
    for q in Q:
        pos, rot = tree.frame_placements(q)
        assert np.max(np.abs(tree.contact_displacement(q, np.zeros(biped.nv), pos, rot))) <= EXACT


@settings(max_examples=60, deadline=None)
@given(
    quat=st.lists(st.floats(-1.0, 1.0), min_size=4, max_size=4).filter(lambda x: np.linalg.norm(x) > 0.1),
    w=st.lists(st.floats(-3.0, 3.0), min_size=6, max_size=6),
    joints=st.lists(st.floats(-3.0, 3.0), min_size=12, max_size=12),
)
def test_property_biped_integrate_and_displacement(
    biped: cg.RobotModel, quat: list[float], w: list[float], joints: list[float]
) -> None:
    """Any unit quaternion, any base twist and joint step: integrate and the displacement rows
    agree with Pinocchio."""
    pm = biped.pin
    q = np.concatenate([[0.3, -0.2, 0.9], np.asarray(quat) / np.linalg.norm(quat), joints])
    v = np.concatenate([w, np.asarray(joints)[::-1] * 0.3])
    tree = KinematicTree.from_robot(biped)
    assert rel_err(tree.integrate(q, v), pin.integrate(pm, q, v)) <= EXACT
    pos, rot = tree.frame_placements(q)
    expected = _pin_displacement(pm, pm.createData(), [c.frame_id for c in biped.contacts], q, v)
    assert np.max(np.abs(tree.contact_displacement(q, v, pos, rot) - expected)) <= EXACT * max(
        1.0, np.max(np.abs(expected))
    )


# -- log3 ---------------------------------------------------------------------------------------
_ANGLES = [0.0, 1e-15, 1e-12, 1e-8, 1e-5, 1e-4, 1e-3, 0.1, 1.0, 2.0, 2.9, 3.0, 3.1]
_NEAR_PI = [np.pi - 5e-3, np.pi - 1e-3, np.pi - 1e-6, np.pi - 1e-9]


@pytest.mark.parametrize("theta", _ANGLES + _NEAR_PI)
def test_log3_near_zero_and_pi(theta: float) -> None:
    """The rotation vector itself to round-off at every angle (log3 is discontinuous only at
    pi); Pinocchio's ``pin.log3`` to round-off up to 3.1 rad (above, pin.log3 itself loses
    digits: up to ~1e-11 at pi - 5e-3)."""
    rng = np.random.default_rng(5)
    for _ in range(50):
        n = rng.normal(size=3)
        n /= np.linalg.norm(n)
        R = pin.exp3(theta * n)
        got = log3(R)
        assert np.max(np.abs(got - theta * n)) <= EXACT
        assert np.max(np.abs(got - _log3_reference(R))) <= EXACT
        if theta <= 3.1:
            assert np.max(np.abs(got - pin.log3(R))) <= EXACT


def test_log3_at_pi_is_an_angle_pi_rotation_vector() -> None:
    """At exactly pi the sign of the axis is arbitrary: the result is +-pi n and exp3 of it is R."""
    rng = np.random.default_rng(6)
    axes = [np.eye(3)[i] for i in range(3)] + [rng.normal(size=3) for _ in range(30)]
    for n in axes:
        n = n / np.linalg.norm(n)
        R = pin.exp3(np.pi * n)
        got = log3(R)
        assert min(np.max(np.abs(got - np.pi * n)), np.max(np.abs(got + np.pi * n))) <= 1e-7  # ~sqrt(eps) at pi
        assert np.max(np.abs(pin.exp3(got) - R)) <= EXACT


def test_log3_of_an_inexact_rotation_matches_pinocchio() -> None:
    """The products R R_ref^T of the exact fixed point are rotations to round-off only."""
    rng = np.random.default_rng(7)
    for _ in range(200):
        R = pin.exp3(rng.normal(size=3) * 0.2) + rng.normal(size=(3, 3)) * 1e-15
        assert np.max(np.abs(log3(R) - pin.log3(R))) <= EXACT


# -- timing (printed, not asserted) -------------------------------------------------------------
def test_print_cost_per_evaluation(model: cg.RobotModel, biped: cg.RobotModel) -> None:
    for m in (model, biped):
        tree = KinematicTree.from_robot(m)
        n = 2000
        Q, V = _random_states(m.pin, n, seed=8, v_scale=0.05)
        P = np.empty((n, len(m.contacts), 3))
        R = np.empty((n, len(m.contacts), 3, 3))
        for s, q in enumerate(Q):
            P[s], R[s] = tree.frame_placements(q)
        out = np.empty((n, len(m.contacts), 6))
        idx = np.arange(len(m.contacts), dtype=np.int64)
        args = (tree.arrays, Q, V, idx, P, R, out, np.empty(m.nq), tree.work())
        K.contact_displacement_batch(*args)
        runs = []
        for _ in range(5):
            t0 = time.perf_counter()
            K.contact_displacement_batch(*args)
            runs.append((time.perf_counter() - t0) / n)
        print(
            f"\n{m.name}: compiled contact_displacement {np.median(runs) * 1e9:.0f} ns per evaluation (in a compiled loop)"
        )


# -- frame Jacobians ----------------------------------------------------------------------------
_ROW_SETS = [(0, 1, 2, 3, 4, 5), (0, 2, 4), (5, 1)]


def test_frame_jacobians_match_pinocchio(case: tuple[pin.Model, list[str]]) -> None:
    """``LOCAL_WORLD_ALIGNED`` Jacobians and ``oMf`` against ``getFrameJacobian`` at random
    configurations, for the full rows, the planar rows and an arbitrary subset in another order."""
    pm, frames = case
    tree = KinematicTree.from_pinocchio(pm, frames)
    data = pm.createData()
    fids = [pm.getFrameId(f) for f in frames]
    Q, _ = _random_states(pm, 200, seed=9, v_scale=1.0)
    for q in Q:
        pin.computeJointJacobians(pm, data, q)
        pin.updateFramePlacements(pm, data)
        full = [pin.getFrameJacobian(pm, data, fid, pin.LOCAL_WORLD_ALIGNED) for fid in fids]
        for rows in _ROW_SETS:
            jac, pos, rot = tree.frame_jacobians(q, rows)
            expected = np.vstack([J[list(rows)] for J in full])
            assert np.max(np.abs(jac - expected)) <= EXACT * max(1.0, np.max(np.abs(expected)))
            for i, fid in enumerate(fids):
                assert rel_err(pos[i], data.oMf[fid].translation) <= EXACT
                assert np.max(np.abs(rot[i] - data.oMf[fid].rotation)) <= EXACT


def test_frame_jacobians_match_finite_differences_of_the_compiled_kinematics(
    case: tuple[pin.Model, list[str]],
) -> None:
    """Column i = d/dh [p_f(q (+) h e_i);  log3(R_f(q (+) h e_i) R_f(q)^T)] at h = 0 (central
    differences of the compiled integrate + frame placements: independent of Pinocchio)."""
    pm, frames = case
    tree = KinematicTree.from_pinocchio(pm, frames)
    Q, _ = _random_states(pm, 10, seed=10, v_scale=1.0)
    h = 1e-6
    for q in Q:
        jac, _, _ = tree.frame_jacobians(q)
        fd = np.zeros_like(jac)
        for i in range(pm.nv):
            dv = np.zeros(pm.nv)
            dv[i] = h
            p_plus, r_plus = tree.frame_placements(tree.integrate(q, dv))
            p_minus, r_minus = tree.frame_placements(tree.integrate(q, -dv))
            for f in range(len(frames)):
                fd[6 * f : 6 * f + 3, i] = (p_plus[f] - p_minus[f]) / (2 * h)
                fd[6 * f + 3 : 6 * f + 6, i] = log3(r_plus[f] @ r_minus[f].T) / (2 * h)
        assert rel_err(jac, fd) <= FD


def test_frame_jacobians_batch_equals_single(biped: cg.RobotModel) -> None:
    tree = KinematicTree.from_robot(biped)
    Q, _ = _random_states(biped.pin, 30, seed=11, v_scale=1.0)
    k, rows = tree.n_frames, np.arange(6, dtype=np.int64)
    JAC, POS, ROT = np.full((len(Q), 6 * k, biped.nv), np.nan), np.empty((len(Q), k, 3)), np.empty((len(Q), k, 3, 3))
    K.frame_jacobians_batch(tree.arrays, Q, np.arange(k, dtype=np.int64), rows, JAC, POS, ROT, tree.work())
    for s, q in enumerate(Q):
        jac, pos, rot = tree.frame_jacobians(q)
        np.testing.assert_array_equal(JAC[s], jac)
        np.testing.assert_array_equal(POS[s], pos)
        np.testing.assert_array_equal(ROT[s], rot)


def test_frame_jacobian_rows_out_of_range(model: cg.RobotModel) -> None:
    with pytest.raises(ModelError, match="Jacobian rows"):
        KinematicTree.from_robot(model).frame_jacobians(model.neutral(), (0, 6))


def test_packed_frame_jacobians_equal_the_tuple_form(case: tuple[pin.Model, list[str]]) -> None:
    """The streaming form (two flat arrays) gives the same bits, for a frame subset and row subset."""
    pm, frames = case
    tree = KinematicTree.from_pinocchio(pm, frames)
    ints, floats = tree.packed((0, 2, 4), [len(frames) - 1, 0])
    Q, _ = _random_states(pm, 20, seed=12, v_scale=1.0)
    for q in Q:
        jac, pos, rot = np.empty((6, pm.nv)), np.empty((2, 3)), np.empty((2, 3, 3))
        K.frame_jacobians_packed(ints, floats, q, jac, pos, rot)
        expected = tree.frame_jacobians(q, (0, 2, 4), [len(frames) - 1, 0])
        for got, ref in zip((jac, pos, rot), expected):
            np.testing.assert_array_equal(got, ref)


def test_mass_matrices_match_pinocchios_crba(case: tuple[pin.Model, list[str]]) -> None:
    """The compiled composite-rigid-body inertia against ``pin.crba`` (both triangles) at random
    configurations, with random body inertias (mass, off-centre CoM, full rotational inertia)."""
    pm, frames = case
    pm = pm.copy()
    rng = np.random.default_rng(4)
    for j in range(1, pm.njoints):
        pin.seed(int(rng.integers(1 << 30)))
        pm.inertias[j] = pin.Inertia.Random()
    tree = KinematicTree.from_pinocchio(pm, frames)
    Q = _random_states(pm, 100, seed=5, v_scale=1.0)[0]
    data = pm.createData()
    for armature in (None, rng.uniform(0.0, 0.1, pm.nv)):  # rotor inertias: crba adds them to the diagonal
        if armature is not None:
            pm.armature = armature
        M = tree.mass_matrices(Q, body_inertias(pm), None if armature is None else np.asarray(pm.armature))
        for q, Mc in zip(Q, M):
            ref = pin.crba(pm, data, q)
            ref = np.triu(ref) + np.triu(ref, 1).T
            assert np.max(np.abs(Mc - ref)) <= EXACT * np.max(np.abs(ref))
    with pytest.raises(ModelError):
        tree.mass_matrices(Q[:1], body_inertias(pm)[:-1])
