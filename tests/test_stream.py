"""The real-time Stream: same answers as the batch, buffers reused, bad samples refused."""

from __future__ import annotations

import numpy as np
import pytest

import castigliano as cg
from castigliano.exo2d import weight_shift
from tolerances import SOLVER, rel_err


@pytest.fixture(autouse=True)
def _unconstrained(monkeypatch: pytest.MonkeyPatch) -> None:
    """These tests check the unconstrained solve (docs/design.md §2) on random states, many of which
    pull on a foot: contact inequalities are off here (tested in test_contacts.py)."""
    from castigliano.estimators.base import Estimator

    monkeypatch.setitem(Estimator.__init__.__kwdefaults__, "constraints", False)


def test_stream_matches_batch_and_reuses_its_result(model: cg.RobotModel) -> None:
    _, Q, QD, QDD = weight_shift(model, duration=0.5, rate=200.0)
    est = cg.EnergyEstimator(model)
    batch = est.estimate_batch(Q, QD, QDD)
    stream = est.stream()
    first = None
    iters = []
    for i in range(len(Q)):
        r = stream.step(Q[i], QD[i], QDD[i])
        first = first or r
        assert r is first  # one result object, overwritten in place
        assert rel_err(r.wrench, batch.wrench[i]) < SOLVER
        assert rel_err(r.joint_torque, batch.joint_torque[i]) < SOLVER
        assert int(r.status) & cg.Status.CONVERGED
        iters.append(int(r.iterations))
    assert iters == batch.iterations.tolist()  # warm-started exactly like the batch
    kept = r.copy()
    stream.step(Q[0], QD[0], QDD[0])
    assert not np.array_equal(kept.wrench, r.wrench)  # the copy did not move


def test_stream_contact_sets_and_reset(model: cg.RobotModel) -> None:
    _, Q, QD, QDD = weight_shift(model, duration=0.2, rate=100.0)
    stream = cg.EnergyEstimator(model).stream()
    r = stream.step(Q[0], QD[0], QDD[0], contacts=["right"])
    assert int(r.null_space_dim) == 0 and not r.active[0]
    assert r.component("right", "Fz") > 0 and r.component("left", "Fz") == 0
    r = stream.step(Q[1], QD[1], QDD[1])
    assert int(r.null_space_dim) == 3 and r.active.all()
    stream.reset()
    assert int(stream.step(Q[2], QD[2], QDD[2]).status) & cg.Status.CONVERGED


def test_stream_refuses_bad_samples_and_recovers(model: cg.RobotModel) -> None:
    _, Q, QD, QDD = weight_shift(model, duration=0.2, rate=100.0)
    stream = cg.EnergyEstimator(model).stream()
    stream.step(Q[0], QD[0], QDD[0])
    bad = QDD[1].copy()
    bad[4] = np.inf
    with pytest.raises(cg.InputError) as info:
        stream.step(Q[1], QD[1], bad)
    assert (info.value.parameter, info.value.index) == ("qdd", 4)
    with pytest.raises(cg.InputError, match="shape"):
        stream.step(Q[1][:-1], QD[1], QDD[1])
    assert int(stream.step(Q[2], QD[2], QDD[2]).status) & cg.Status.CONVERGED


def test_nlp_has_no_stream(model: cg.RobotModel) -> None:
    from castigliano.estimators.nlp import NlpEstimator

    with pytest.raises(cg.InputError, match="no real-time stream"):
        NlpEstimator(model).stream()
