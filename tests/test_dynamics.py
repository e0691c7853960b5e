"""Dynamics terms: against a pure-Pinocchio reference (exo2d and the spatial biped), contact
Jacobians by finite differences, RNEA against CRBA + NLE, batches, bad inputs."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

import castigliano as cg
from biped import write_biped
from conftest import random_stances
from tolerances import EXACT, FD, rel_err

_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED


@pytest.fixture(scope="module")
def states(model: cg.RobotModel):  # type: ignore[no-untyped-def]
    return random_stances(model, 5, seed=3)


@pytest.fixture(scope="module")
def biped(tmp_path_factory: pytest.TempPathFactory) -> cg.RobotModel:
    return cg.load_model(write_biped(tmp_path_factory.mktemp("biped")))


def _pinocchio_terms(model: cg.RobotModel, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray):  # type: ignore[no-untyped-def]
    """The reference: Pinocchio alone, own Data (RNEA, getFrameJacobian LOCAL_WORLD_ALIGNED, oMf)."""
    data = model.pin.createData()
    tau = pin.rnea(model.pin, data, q, qd, qdd).copy()
    pin.computeJointJacobians(model.pin, data, q)
    pin.updateFramePlacements(model.pin, data)
    rows = list(model.wrench_rows)
    jac = np.vstack([pin.getFrameJacobian(model.pin, data, c.frame_id, _LWA)[rows] for c in model.contacts])
    pos = np.array([data.oMf[c.frame_id].translation for c in model.contacts])
    rot = np.array([data.oMf[c.frame_id].rotation for c in model.contacts])
    return tau, jac, pos, rot


def _biped_states(model: cg.RobotModel, n: int, seed: int):  # type: ignore[no-untyped-def]
    """Random configurations (any base orientation), velocities and accelerations."""
    rng = np.random.default_rng(seed)
    pin.seed(seed)
    Q = np.array(
        [pin.randomConfiguration(model.pin, -np.full(model.nq, 2.0), np.full(model.nq, 2.0)) for _ in range(n)]
    )
    return Q, rng.normal(0, 1.0, (n, model.nv)), rng.normal(0, 3.0, (n, model.nv))


@pytest.mark.parametrize("which", ["exo2d", "biped"])
def test_terms_match_the_pinocchio_reference(model: cg.RobotModel, biped: cg.RobotModel, which: str) -> None:
    """tau, J, contact placements of __call__, batch (one compiled call; in progress chunks) and
    the Pinocchio fallback path against the pure-Pinocchio reference, to round-off."""
    m = model if which == "exo2d" else biped
    Q, QD, QDD = random_stances(m, 40, seed=4) if which == "exo2d" else _biped_states(m, 40, seed=4)
    dyn = cg.Dynamics(m)
    assert dyn.tree is not None  # the compiled kinematics are in use
    seen: list[int] = []
    dyn.PROGRESS_EVERY = 7  # type: ignore[misc]  # chunks that do not divide the batch
    batches = [dyn.batch(Q, QD, QDD), dyn.batch(Q, QD, QDD, progress=seen.append)]
    assert seen == []  # 40 samples: no multiple of 1000 reached
    k, dim = len(m.contacts), m.wrench_dim
    fallback = [np.empty(m.nv), np.empty((k * dim, m.nv)), np.empty((k, 3)), np.empty((k, 3, 3))]
    for i in range(len(Q)):
        tau, jac, pos, rot = _pinocchio_terms(m, Q[i], QD[i], QDD[i])
        dyn._eval_into_pinocchio(Q[i], QD[i], QDD[i], *fallback)
        one = dyn(Q[i], QD[i], QDD[i])
        for t in (one, *(b[i] for b in batches)):
            assert rel_err(t.tau, tau) <= EXACT
            assert np.max(np.abs(t.jacobian - jac)) <= EXACT * max(1.0, np.max(np.abs(jac)))
            assert rel_err(t.contact_position, pos) <= EXACT
            assert np.max(np.abs(t.contact_rotation - rot)) <= EXACT
        for got, ref in zip(fallback, (tau, jac, pos, rot)):
            assert np.max(np.abs(got - ref)) <= EXACT * max(1.0, np.max(np.abs(ref)))


def test_batch_progress_every_thousand_samples(model: cg.RobotModel) -> None:
    Q, QD, QDD = (np.repeat(x, 500, axis=0) for x in random_stances(model, 5, seed=5))
    seen: list[int] = []
    b = cg.Dynamics(model).batch(Q, QD, QDD, progress=seen.append)
    assert seen == [1000, 2000]
    np.testing.assert_array_equal(b.jacobian, cg.Dynamics(model).batch(Q, QD, QDD).jacobian)


def test_contact_jacobian_matches_finite_differences(model: cg.RobotModel, states) -> None:  # type: ignore[no-untyped-def]
    dyn = cg.Dynamics(model)
    Q, QD, QDD = states
    data = model.pin.createData()
    rows = list(model.wrench_rows)
    h = 1e-7
    for q in Q[:3]:
        terms = dyn(q, np.zeros(model.nv), np.zeros(model.nv))
        J = np.hstack([terms.jac_base, terms.jac_joints])
        for c, contact in enumerate(model.contacts):
            fd = np.zeros((6, model.nv))
            for i in range(model.nv):
                dv = np.zeros(model.nv)
                dv[i] = h
                poses = []
                for sign in (1, -1):
                    pin.framesForwardKinematics(model.pin, data, pin.integrate(model.pin, q, sign * dv))
                    poses.append(data.oMf[contact.frame_id].copy())
                fd[:3, i] = (poses[0].translation - poses[1].translation) / (2 * h)
                fd[3:, i] = pin.log3(poses[0].rotation @ poses[1].rotation.T) / (2 * h)
            d = model.wrench_dim
            assert rel_err(J[c * d : (c + 1) * d], fd[rows]) < FD


def test_dynamic_torque_is_mass_matrix_times_acceleration_plus_bias(model: cg.RobotModel, states) -> None:  # type: ignore[no-untyped-def]
    dyn = cg.Dynamics(model)
    data = model.pin.createData()
    for q, qd, qdd in zip(*states):
        t = dyn(q, qd, qdd)
        M = pin.crba(model.pin, data, q)
        M = np.triu(M) + np.triu(M, 1).T
        ref = M @ qdd + pin.nonLinearEffects(model.pin, data, q, qd)
        assert rel_err(np.concatenate([t.tau_base, t.tau_joints]), ref) < EXACT * 100


def test_static_dynamic_torque_is_gravity(model: cg.RobotModel, states) -> None:  # type: ignore[no-untyped-def]
    dyn = cg.Dynamics(model)
    q = states[0][0]
    z = np.zeros(model.nv)
    t = dyn(q, z, z)
    g = pin.computeGeneralizedGravity(model.pin, model.pin.createData(), q)
    assert rel_err(np.concatenate([t.tau_base, t.tau_joints]), g) < EXACT
    # the vertical base row carries the whole weight
    assert t.tau_base[1] == pytest.approx(model.weight, rel=EXACT)


def test_batch_equals_single(model: cg.RobotModel, states) -> None:  # type: ignore[no-untyped-def]
    dyn = cg.Dynamics(model)
    Q, QD, QDD = states
    b = dyn.batch(Q, QD, QDD)
    assert b.n_samples == len(Q)
    for i in range(len(Q)):
        s = dyn(Q[i], QD[i], QDD[i])
        for f in ("tau_base", "tau_joints", "jac_base", "jac_joints", "contact_position"):
            assert np.array_equal(getattr(b, f)[i], getattr(s, f)), f
    assert b[1:3].n_samples == 2


@pytest.mark.parametrize(
    ("args", "match"),
    [
        (("q", np.zeros(12)), r"\[q\].*shape \(13,\)"),
        (("qd", np.zeros((2, 13))), "batches of equal length"),
        (("qdd", "abc"), "qdd"),
    ],
)
def test_bad_shapes(model: cg.RobotModel, args, match: str) -> None:  # type: ignore[no-untyped-def]
    state = {"q": model.neutral(), "qd": np.zeros(model.nv), "qdd": np.zeros(model.nv)}
    state[args[0]] = args[1]
    with pytest.raises(cg.InputError, match=match):
        cg.Dynamics(model)(state["q"], state["qd"], state["qdd"])


def test_nan_names_sample_and_component(model: cg.RobotModel, states) -> None:  # type: ignore[no-untyped-def]
    Q, QD, QDD = (x.copy() for x in states)
    QDD[3, 7] = np.nan
    with pytest.raises(cg.InputError) as info:
        cg.Dynamics(model).batch(Q, QD, QDD)
    assert (info.value.parameter, info.value.sample, info.value.index) == ("qdd", 3, 7)
    assert "sample 3" in str(info.value)
    Q[0, 0] = np.inf
    with pytest.raises(cg.InputError, match=r"\[q, sample 0, component 0\] NaN or inf"):
        cg.EnergyEstimator(model).estimate_batch(Q, QD, QDD)
