"""Exact (geometrically nonlinear) compatibility: EnergyEstimator(geometry="exact").

The defining property: at the solution, the motor-side configuration ``q_m = q (+) u`` (SEA
joints at ``q + a``, passive springs at rest, base and passive joints free) puts every active
contact frame exactly where it is at ``q``. Checked directly, against an independent
least-squares oracle, and by its limits (determinate case, small deflections).
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
from scipy.optimize import least_squares

import castigliano as cg
from biped import stance_configuration, write_biped
from castigliano.sensitivity import perturbed_model, scale_laws
from conftest import random_stances, stance_q
from tolerances import SOLVER, rel_err


@pytest.fixture(autouse=True)
def _unconstrained(monkeypatch: pytest.MonkeyPatch) -> None:
    """These tests check the unconstrained solve (docs/design.md §2) on random states, many of which
    pull on a foot: contact inequalities are off here (tested in test_contacts.py)."""
    from castigliano.estimators.base import Estimator

    monkeypatch.setitem(Estimator.__init__.__kwdefaults__, "constraints", False)


def closure_error(model: cg.RobotModel, q: np.ndarray, est: cg.Estimate) -> float:
    """max over contacts of the best rigid-base closure error [m, rad] of the motor-side pose."""
    nb = model.n_base
    data = model.pin.createData()

    def frames(qq: np.ndarray) -> list[pin.SE3]:
        pin.framesForwardKinematics(model.pin, data, qq)
        return [data.oMf[c.frame_id].copy() for c in model.contacts]

    ref = frames(q)
    u = np.zeros(model.nv)
    u[nb + model.element_indices] = est.deflection

    def residual(x: np.ndarray) -> np.ndarray:
        u[:nb] = x
        return np.concatenate(
            [pin.log6(r.actInv(f)).vector for r, f in zip(ref, frames(pin.integrate(model.pin, q, u)))]
        )

    sol = least_squares(residual, np.zeros(nb), xtol=1e-15, ftol=1e-15, gtol=1e-15)
    return float(np.abs(sol.fun).max())


def test_exact_geometry_closes_the_chain(model: cg.RobotModel) -> None:
    Q, QD, QDD = random_stances(model, 20, seed=3)
    lin = cg.EnergyEstimator(model, geometry="linear").estimate_batch(Q, QD, QDD)
    ex = cg.EnergyEstimator(model, geometry="exact").estimate_batch(Q, QD, QDD)
    assert ex.method == "energy"  # exact geometry is the default energy method
    assert np.array_equal(ex.ok, lin.ok)  # converged wherever the linearized solve did (the rest: tensile contacts)
    for i in range(len(Q)):
        assert closure_error(model, Q[i], ex[i]) < 1e-9  # [m]: exact closure
        assert closure_error(model, Q[i], lin[i]) > 1e-5  # linearized: O(a^2) ~ 0.1 mm left open
    # same equilibrium: the total wrench and the base rows are untouched
    tot = lambda e: e.wrench.sum(axis=1)  # noqa: E731
    assert rel_err(tot(ex)[:, [0, 1]], tot(lin)[:, [0, 1]]) < SOLVER


def test_exact_geometry_matches_an_independent_least_squares_oracle(model: cg.RobotModel) -> None:
    """Unknowns (w, base displacement): base rows of the equations of motion + exact closure."""
    Q, QD, QDD = random_stances(model, 3, seed=5)
    ex = cg.EnergyEstimator(model, geometry="exact").estimate_batch(Q, QD, QDD)
    dyn = cg.Dynamics(model)
    data = model.pin.createData()
    fids = [c.frame_id for c in model.contacts]
    ei = model.n_base + model.element_indices
    for i in range(len(Q)):
        T = dyn(Q[i], QD[i], QDD[i])
        pin.framesForwardKinematics(model.pin, data, Q[i])
        ref = [data.oMf[f].copy() for f in fids]

        def residual(x: np.ndarray, T=T, q=Q[i], ref=ref) -> np.ndarray:  # type: ignore[no-untyped-def]
            w, db = x[:6], x[6:]
            loads = T.tau[ei] - (T.jacobian.T @ w)[ei]
            u = np.zeros(model.nv)
            u[:3] = db
            u[ei] = [e.law.deflection(l) for e, l in zip(model.elements, loads)]
            pin.framesForwardKinematics(model.pin, data, pin.integrate(model.pin, q, u))
            close = [pin.log6(r.actInv(data.oMf[f])).vector[[0, 2, 4]] for r, f in zip(ref, fids)]
            return np.concatenate([(T.jacobian[:, :3].T @ w - T.tau[:3]) / 100.0, 1e3 * np.concatenate(close)])

        x0 = np.concatenate([ex.wrench[i].ravel() * 1.01, np.zeros(3)])
        sol = least_squares(residual, x0, xtol=1e-15, ftol=1e-15, gtol=1e-15)
        assert rel_err(ex.wrench[i].ravel(), sol.x[:6]) < 1e-7


def test_exact_equals_linear_in_single_stance(model: cg.RobotModel) -> None:
    Q, QD, QDD = random_stances(model, 5, seed=1)
    C = np.tile([True, False], (5, 1))
    lin = cg.EnergyEstimator(model, geometry="linear").estimate_batch(Q, QD, QDD, contacts=C)
    ex = cg.EnergyEstimator(model, geometry="exact").estimate_batch(Q, QD, QDD, contacts=C)
    assert np.array_equal(ex.wrench, lin.wrench)


def test_the_correction_is_second_order_in_the_deflections(model: cg.RobotModel) -> None:
    """Ten times stiffer springs: deflections /10, closure gap /100, split correction ~/10."""
    q = stance_q(model, (0.03, 0.88, 0.05), -0.15, 0.15)
    z = np.zeros(model.nv)
    diffs = []
    for f in (1.0, 10.0):
        m = perturbed_model(model, scale_laws(f, lambda j: True))
        lin = cg.EnergyEstimator(m, geometry="linear").estimate(q, z, z)
        ex = cg.EnergyEstimator(m, geometry="exact").estimate(q, z, z)
        diffs.append(np.abs(ex.wrench - lin.wrench).max())
    assert 5.0 < diffs[0] / diffs[1] < 20.0


def test_exact_geometry_on_the_spatial_biped(tmp_path) -> None:  # type: ignore[no-untyped-def]
    model = cg.load_model(write_biped(tmp_path))
    q = stance_configuration(model, knee=0.8, step=0.12, lean=0.05)
    z = np.zeros(model.nv)
    ex = cg.EnergyEstimator(model, geometry="exact").estimate(q, z, z)
    assert ex.ok and closure_error(model, q, ex) < 1e-9


def test_exact_geometry_options_are_checked(model: cg.RobotModel) -> None:
    with pytest.raises(cg.InputError, match="geometry"):
        cg.EnergyEstimator(model, geometry="nonlinear")


def test_exact_geometry_refuses_terms_only_and_flags_honestly(model: cg.RobotModel) -> None:
    Q, QD, QDD = random_stances(model, 4, seed=2)
    ex = cg.EnergyEstimator(model, geometry="exact", geometry_max_iter=1)
    with pytest.raises(cg.InputError, match="configurations"):
        ex.solve(ex.dynamics.batch(Q, QD, QDD))
    st = ex.estimate_batch(Q, QD, QDD).status  # one iteration cannot settle the closure gap
    assert np.all(st & cg.Status.MAX_ITER) and not np.any(st & cg.Status.CONVERGED)
    with pytest.raises(cg.InputError, match="geometry"):
        cg.make_estimator("energy_exact", model, geometry="linear")


def test_exact_geometry_streams_like_its_batch_and_warm_starts_the_closure(model: cg.RobotModel) -> None:
    from castigliano.exo2d import weight_shift

    _, Q, QD, QDD = (x[:30] for x in weight_shift(model, duration=4.0, rate=1000.0))  # 1 kHz
    ex = cg.EnergyEstimator(model, geometry="exact")
    batch = ex.estimate_batch(Q, QD, QDD)
    assert batch.ok.all()
    cold = ex.geometry_iterations  # the largest over the batch: its first sample starts from a zero gap
    stream = ex.stream()
    iters = []
    for i in range(len(Q)):
        r = stream.step(Q[i], QD[i], QDD[i])
        iters.append(stream.geometry_iterations)
        assert r.method == "energy" and closure_error(model, Q[i], r) < 1e-9
        # the same computation, sample after sample: the stream carries the gap like the batch
        assert np.abs(r.wrench - batch.wrench[i]).max() <= 1e-9 * np.abs(batch.wrench[i]).max()
    single = cg.EnergyEstimator(model, geometry="exact").estimate(Q[-1], QD[-1], QDD[-1])
    assert closure_error(model, Q[-1], single) < 1e-9
    assert cold >= 4 and max(iters[1:]) < cold  # warm-started from the previous sample's gap


def test_method_names_of_the_energy_estimators(model: cg.RobotModel) -> None:
    from castigliano.estimators.base import METHOD_NAMES

    assert cg.EnergyEstimator(model).geometry == "exact"  # the default
    for name, geometry in (("energy", "exact"), ("energy_exact", "exact"), ("energy_linear", "linear")):
        est = cg.make_estimator(name, model)
        assert est.geometry == geometry and est.method == name and name in METHOD_NAMES
        q = stance_q(model, (0.05, 0.88, 0.03), -0.15, 0.15)
        assert est.estimate(q, np.zeros(model.nv), np.zeros(model.nv)).method == name
    with pytest.raises(cg.InputError) as exc:
        cg.make_estimator("energy_quadratic", model)
    assert exc.value.parameter == "method" and "energy_linear" in str(exc.value)


def test_a_smooth_trajectory_closes_in_one_iteration_from_the_extrapolated_gap(model: cg.RobotModel) -> None:
    """Each sample's closure starts from the quadratic extrapolation of the last three samples' gaps
    (docs/design.md, (G3)): on a smooth 1 kHz trajectory that start is within the 1 nm tolerance, so
    a warm sample closes in one iteration (from the linear start of two samples it took two), and the
    answer is the one every sample reaches from a cold, zero gap (to the tolerance's effect)."""
    from castigliano.exo2d import weight_shift

    _, Q, QD, QDD = (x[:200] for x in weight_shift(model, duration=4.0, rate=1000.0))
    ex = cg.EnergyEstimator(model, geometry="exact")
    stream = ex.stream()
    iters, wrench = [], []
    for i in range(len(Q)):
        wrench.append(stream.step(Q[i], QD[i], QDD[i]).wrench.copy())
        iters.append(stream.geometry_iterations)
    warm = np.array(iters[3:])  # three gaps known: the quadratic start
    assert np.mean(warm == 1) >= 0.9, np.bincount(warm)
    ex.estimate_batch(Q, QD, QDD)  # the batch counts each sample's iterations the same way
    per_sample = ex.sample_geometry_iterations
    assert per_sample.shape == (len(Q),) and per_sample.max() == ex.geometry_iterations
    assert np.array_equal(per_sample[3:], warm)
    cold = np.array([cg.EnergyEstimator(model, geometry="exact").estimate(Q[i], QD[i], QDD[i]).wrench
                     for i in range(0, len(Q), 20)])  # fmt: skip
    assert np.abs(np.array(wrench)[::20] - cold).max() <= 1e-6 * model.weight


def test_constrained_samples_continue_their_own_closure_track(model: cg.RobotModel) -> None:
    """A run of samples whose CoP sits at a sole's edge (a steady forward push of the base): each
    one's constrained closure starts from the extrapolated gaps of the constrained samples before
    it (docs/design.md §6), not from its own free closure's gap, so it closes in one iteration
    after the free one (it took five more from the free gap), with the cold start's answers; the
    feasible samples' track is untouched (test_bench_log_unchanged_where_feasible in test_contacts)."""
    from castigliano.exo2d import weight_shift
    from castigliano.results import Status

    _, Q, QD, QDD = (x[:300] for x in weight_shift(model, duration=4.0, rate=1000.0))
    QDD = QDD.copy()
    QDD[:, 0] += 2.0  # [m/s^2] forward: the CoP reaches a sole's edge
    stream = cg.EnergyEstimator(model, geometry="exact", constraints=True).stream()  # (this module's default: off)
    iters, wrench, status = [], [], []
    for i in range(len(Q)):
        r = stream.step(Q[i], QD[i], QDD[i])
        iters.append(stream.geometry_iterations)
        wrench.append(r.wrench.copy())
        status.append(int(r.status))
    assert all(s & Status.CONSTRAINED and s & Status.CONVERGED for s in status), sorted({hex(s) for s in status})
    warm = np.array(iters[3:])
    assert np.mean(warm <= 2) >= 0.9, np.bincount(warm)  # free + constrained: one iteration each
    cold = np.array([cg.EnergyEstimator(model, geometry="exact", constraints=True).estimate(Q[i], QD[i], QDD[i]).wrench
                     for i in range(0, len(Q), 25)])  # fmt: skip
    assert np.abs(np.array(wrench)[::25] - cold).max() <= 1e-6 * model.weight


def test_a_feasible_sample_ends_the_constrained_closure_track(model: cg.RobotModel) -> None:
    """The constrained track holds the gaps of the run of constrained samples just before a sample; a
    feasible sample ends the run, so a later run starts from its own free gap, not from gaps of long ago
    (the review found the track outliving feasible samples). Streaming == batch all along."""
    from castigliano.estimators import _kernel as K
    from castigliano.exo2d import weight_shift
    from castigliano.results import Status

    _, Q, QD, QDD = (x[:160] for x in weight_shift(model, duration=4.0, rate=1000.0))
    QDD = QDD.copy()
    push = np.zeros(len(Q), dtype=bool)
    push[:60] = push[100:] = True  # constrained, feasible, constrained again
    QDD[push, 0] += 2.0
    est = cg.EnergyEstimator(model, geometry="exact", constraints=True)
    stream = est.stream()
    known = []
    for i in range(len(Q)):
        r = stream.step(Q[i], QD[i], QDD[i])
        assert bool(r.status & Status.CONSTRAINED) == push[i]
        known.append(int(np.isfinite(stream._gap_state[K.GAP_HISTORY:]).all(axis=1).sum()))
    known = np.array(known)
    assert (known[~push] == 0).all()  # cleared by every feasible sample
    assert (known[3:60] == K.GAP_HISTORY).all() and known[100] == 1  # a new run starts afresh
    batch = est.estimate_batch(Q, QD, QDD)
    again = cg.EnergyEstimator(model, geometry="exact", constraints=True).stream()
    w = np.array([again.step(Q[i], QD[i], QDD[i]).wrench.copy() for i in range(len(Q))])  # step() reuses its result
    assert np.array_equal(w, batch.wrench)
