"""SEA measurements with damping and friction (F2), and the fused joint loads (F6)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import castigliano as cg
from castigliano.measurement import DAMPING_SIGMA, FRICTION_SIGMA, equivalent_deflection
from castigliano.modelfile import model_from_spec
from conftest import random_stances
from tolerances import SOLVER


@pytest.fixture(autouse=True)
def _unconstrained(monkeypatch: pytest.MonkeyPatch) -> None:
    """Random dynamic states often pull on a foot: the contact inequalities (tested in
    test_contacts.py) are off, so that the measurements here are consistent with the truth."""
    from castigliano.estimators.base import Estimator

    monkeypatch.setitem(Estimator.__init__.__kwdefaults__, "constraints", False)


def lossy(model: cg.RobotModel, damping: float = 2.0, friction: float = 0.5, viscous: float = 0.3) -> cg.RobotModel:
    spec = {**model.spec, "compliance": [dict(c) for c in model.spec["compliance"]]}
    for c in spec["compliance"]:
        if c.get("encoder", True):
            c["damping"], c["friction"], c["viscous"] = damping, friction, viscous
    return model_from_spec(spec)


def sea_mask(model: cg.RobotModel) -> np.ndarray:
    return np.array([e.encoder for e in model.elements])


@settings(max_examples=40, deadline=None)
@given(
    a=st.floats(-0.25, 0.25),
    rate=st.floats(-3.0, 3.0),
    velocity=st.floats(-2.0, 2.0),
)
def test_the_equivalent_deflection_carries_the_whole_joint_load(model, a, rate, velocity):
    """f(a_eq) = f(a) + c ȧ − F tanh(q̇ / v), and the variance is the documented one."""
    m = lossy(model)
    n = len(m.elements)
    A = np.full((1, n), a)
    a_eq, extra = equivalent_deflection(m, A, np.full((1, n), rate), np.full((1, n), velocity))
    for k, e in enumerate(m.elements):
        th = np.tanh(velocity / e.friction_velocity)
        want = e.law.load(a) + e.damping * rate - e.friction * th - e.viscous * velocity
        assert e.law.load(a_eq[0, k]) == pytest.approx(want, rel=SOLVER, abs=SOLVER)
        s = th**2
        var = (
            (DAMPING_SIGMA * e.damping * rate) ** 2
            + (DAMPING_SIGMA * e.viscous * velocity) ** 2
            + (1 - s) * e.friction**2 / 3
            + s * (FRICTION_SIGMA * e.friction) ** 2
        )
        assert extra[0, k] == pytest.approx(var / float(e.law.stiffness(a_eq[0, k])) ** 2, rel=1e-9, abs=0.0)


def test_without_losses_the_measurements_are_unchanged(model):
    a = np.random.default_rng(0).normal(0, 0.05, (5, len(model.elements)))
    a[0, 2] = np.nan
    losses = ("damping", "friction", "viscous")
    bare = model_from_spec(
        {
            **model.spec,
            "compliance": [{k: v for k, v in c.items() if k not in losses} for c in model.spec["compliance"]],
        }
    )
    a_eq, extra = equivalent_deflection(bare, a, a, a)
    assert np.array_equal(a_eq, a, equal_nan=True) and not extra.any()
    a_eq, extra = equivalent_deflection(lossy(model), a, None, None)  # no rates: nothing to correct
    assert np.allclose(a_eq, a, atol=1e-12, equal_nan=True) and not extra.any()


def test_model_file_keys_are_checked(model):
    spec = {**model.spec, "compliance": [dict(c) for c in model.spec["compliance"]]}
    for key in ("damping", "friction", "viscous"):
        bad = {**spec, "compliance": [dict(c) for c in spec["compliance"]]}
        bad["compliance"][0][key] = -1.0
        with pytest.raises(cg.ModelError) as exc:
            model_from_spec(bad)
        assert exc.value.parameter == f"compliance.left_hip.{key}"
        bad["compliance"][0][key] = "1.0"
        with pytest.raises(cg.ModelError):
            model_from_spec(bad)
    assert [(e.viscous, e.friction) for e in model.elements if e.joint.endswith("hip")] == [(1.94, 0.4)] * 2


def test_fused_loads_follow_a_precise_measurement_and_not_noisy_dynamics(model):
    """(F6) Noisy accelerations corrupt the joint rows; exact full-band measurements of the SEA loads
    pull the joint torques back to the truth, and farther the more the dynamics are distrusted;
    with ``fuse_loads=False`` or a zero dynamics std the update is off."""
    Q, QD, QDD = random_stances(model, 30, seed=3)
    seas = sea_mask(model)
    truth = cg.EnergyEstimator(model).estimate_batch(Q, QD, QDD)
    meas = np.where(seas, truth.deflection, np.nan)
    noisy = QDD + np.random.default_rng(1).normal(0, 0.5, QDD.shape)
    off = cg.FusedEstimator(model, fuse_loads=False).estimate_batch(Q, QD, noisy, measured_deflection=meas)
    zero = cg.FusedEstimator(model, dynamics_sigma=0.0).estimate_batch(Q, QD, noisy, measured_deflection=meas)
    assert np.array_equal(off.spring_load, zero.spring_load)
    errs = []
    for sigma in (0.3, 3.0, 30.0):
        est = cg.FusedEstimator(model, dynamics_sigma=sigma).estimate_batch(Q, QD, noisy, measured_deflection=meas)
        errs.append(np.abs(est.spring_load - truth.spring_load)[:, seas].max())
        assert np.all(est.spring_load_std[:, seas] > 0)
    err_off = np.abs(off.spring_load - truth.spring_load)[:, seas].max()
    assert err_off > errs[0] > errs[1] > errs[2]
    # the torque outputs are the loads of the springs' joints
    idx = model.element_indices[seas]
    assert np.array_equal(est.joint_torque[:, idx], est.spring_load[:, seas])


def test_the_running_dynamics_variance_streams_like_its_batch_and_does_not_absorb_a_bias(model):
    Q, QD, QDD = random_stances(model, 40, seed=4)
    truth = cg.EnergyEstimator(model).estimate_batch(Q, QD, QDD)
    seas = sea_mask(model)
    meas = np.where(seas, truth.deflection, np.nan)
    noisy = QDD + np.random.default_rng(2).normal(0, 0.05, QDD.shape)
    est = cg.FusedEstimator(model)
    batch = est.estimate_batch(Q, QD, noisy, measured_deflection=meas)
    stream = est.stream()
    for i in range(len(Q)):
        r = stream.step(Q[i], QD[i], noisy[i], measured_deflection=meas[i])
        assert np.abs(r.spring_load - batch.spring_load[i]).max() <= SOLVER * np.abs(batch.spring_load[i]).max()
    biased = meas.copy()
    biased[:, 1] += 0.02  # a knee encoder 20 mrad off, every sample: a bias, not noise
    bad = est.estimate_batch(Q, QD, noisy, measured_deflection=biased)
    assert (bad.status & cg.Status.MEASUREMENT_MISMATCH).all()
    ok = est.estimate_batch(Q, QD, noisy, measured_deflection=meas)
    assert not (ok.status & cg.Status.MEASUREMENT_MISMATCH).any()


def test_the_base_rows_loosen_near_a_contact_change(model):
    """(F7) The base rows' prior std is ``impact_scale`` times larger within ``impact_window``
    samples of a change of the contact set (both sides in a batch, after it in a stream)."""
    est = cg.FusedEstimator(model, impact_window=2, impact_scale=10.0)
    active = np.ones((10, 2), dtype=bool)
    active[5:, 0] = False  # the left foot lifts at sample 5
    assert est._base_scale(active).tolist() == [1, 1, 1, 10, 10, 10, 10, 10, 1, 1]
    assert cg.FusedEstimator(model, soft_base=False)._base_scale(active).size == 0
    assert cg.EnergyEstimator(model)._base_scale(active).size == 0
    stream = est.stream()
    Q, QD, QDD = random_stances(model, 1, seed=5)
    seen = []
    for i in range(10):
        stream.step(Q[0], QD[0], QDD[0], contacts=active[i])
        seen.append(float(stream._base_scale1[0]))
    assert seen == [1, 1, 1, 1, 1, 10, 10, 10, 1, 1]
    with pytest.raises(cg.InputError):
        cg.FusedEstimator(model, impact_scale=0.5)


def test_the_joint_velocities_for_friction_are_checked(model):
    Q, QD, QDD = random_stances(model, 3, seed=6)
    est = cg.FusedEstimator(model)
    terms = est.dynamics.batch(Q, QD, QDD)
    meas = np.zeros((3, len(model.elements)))
    with pytest.raises(cg.InputError) as exc:
        est.solve(terms, measured_deflection=meas, joint_velocity=np.zeros((3, 2)))
    assert exc.value.parameter == "joint_velocity"
