"""The fused estimator (measured SEA deflections + the compatibility prior): its limits."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

import castigliano as cg
from castigliano.exo2d import weight_shift
from conftest import stance_q
from tolerances import SOLVER


@pytest.fixture(scope="module")
def model() -> cg.RobotModel:
    """exo2d without its SEA losses (damping, friction: tests/test_measurement.py), so that the
    energy solution's deflections are what the encoders of its springs would read."""
    from castigliano.modelfile import model_from_spec

    base = cg.load_model("exo2d")
    losses = ("damping", "friction", "viscous")
    return model_from_spec(
        {**base.spec, "compliance": [{k: v for k, v in c.items() if k not in losses} for c in base.spec["compliance"]]}
    )


@pytest.fixture(scope="module")
def geometry(model):  # the session fixture would ask for the session's model
    from castigliano import exo2d

    return exo2d.geometry(model.spec["exo2d"])


@pytest.fixture(scope="module")
def states(model):
    _, Q, QD, QDD = (x[:20] for x in weight_shift(model, duration=4.0, rate=1000.0))
    return Q, QD, QDD


def sea_mask(model: cg.RobotModel) -> np.ndarray:
    return np.array([e.encoder for e in model.elements])


def test_without_measurements_it_is_the_energy_method(model, states):
    Q, QD, QDD = states
    energy = cg.EnergyEstimator(model).estimate_batch(Q, QD, QDD)
    fused = cg.FusedEstimator(model).estimate_batch(Q, QD, QDD)
    assert np.abs(fused.wrench - energy.wrench).max() <= SOLVER * np.abs(energy.wrench).max()
    assert np.all(fused.chi2_dof == 0) and fused.ok.all()
    # huge measurement variance: the measurements weigh nothing
    meas = np.where(sea_mask(model), energy.deflection + 0.05, np.nan)
    loose = cg.FusedEstimator(model)
    loose._measurement_model[0][:] = 1e6
    far = loose.estimate_batch(Q, QD, QDD, measured_deflection=meas)
    assert np.abs(far.wrench - energy.wrench).max() <= 1e-6 * np.abs(energy.wrench).max()
    assert energy.method == "energy" and fused.method == "fused"
    assert np.isnan(energy.wrench_std).all() and np.isnan(energy.chi2).all()


def test_noise_free_measurements_of_every_sea_give_the_torque_determined_split(model):
    """The measured deflections of a split that violates compatibility (a pre-stressed one):
    with every SEA measured, noise-free, the fused estimate is that split, whatever the prior."""
    q = stance_q(model, (0.05, 0.88, 0.03), -0.15, 0.15)
    z = np.zeros(model.nv)
    linear = cg.EnergyEstimator(model, geometry="linear")
    pinv = cg.PinvEstimator(model).estimate(q, z, z)  # a feasible split: base rows exact, no compatibility
    meas = np.where(sea_mask(model), pinv.deflection, np.nan)
    fused = cg.FusedEstimator(model, geometry="linear", prestress_sigma=1.0)
    fused._measurement_model[0][:] = 1e-20  # noise-free encoders
    fused._measurement_model[1][:] = 0.0  # exact laws
    est = fused.solve(linear.dynamics(q, z, z), measured_deflection=meas)
    assert np.abs(est.wrench - pinv.wrench).max() < 1e-6 * np.abs(pinv.wrench).max()
    seas = sea_mask(model)
    assert np.abs(est.deflection[seas] - meas[seas]).max() < 1e-9  # the measurements are met
    # chi2 also holds the priors' rows (F3, F7): here the pre-stressed split's closure at sigma_c = 1 m
    assert float(est.chi2) < 0.1
    energy = linear.estimate(q, z, z)
    assert np.abs(energy.wrench - pinv.wrench).max() > 10.0  # and they are far from the energy split


def test_measurements_pull_the_split_and_shrink_its_uncertainty(model, states):
    Q, QD, QDD = states
    energy = cg.EnergyEstimator(model).estimate_batch(Q, QD, QDD)
    est = cg.FusedEstimator(model)
    own = est.estimate_batch(Q, QD, QDD, measured_deflection=np.where(sea_mask(model), energy.deflection, np.nan))
    assert np.abs(own.wrench - energy.wrench).max() < 1e-5 * np.abs(energy.wrench).max()  # consistent: no pull
    assert np.all(own.chi2 < 1e-6) and np.all(own.chi2_dof == sea_mask(model).sum())
    one = np.full(energy.deflection.shape, np.nan)
    one[:, 0] = energy.deflection[:, 0]
    few = est.estimate_batch(Q, QD, QDD, measured_deflection=one)
    assert np.all(own.wrench_std <= few.wrench_std + 1e-12)  # more measurements, less uncertainty
    assert np.all(own.wrench_std[:, :, 1] > 0)
    wrong = np.where(sea_mask(model), energy.deflection, np.nan)
    wrong[:, 1] += 0.02  # a knee encoder 20 mrad off
    bad = est.estimate_batch(Q, QD, QDD, measured_deflection=wrong)
    assert np.all(bad.status & cg.Status.MEASUREMENT_MISMATCH)
    assert not np.any(own.status & cg.Status.MEASUREMENT_MISMATCH)


def test_the_covariance_grows_as_the_legs_stretch(model):
    """Near stretched legs the springs decide the vertical split less and less: under the
    compatibility prior alone its posterior std grows steadily (no jump), the estimate stays
    finite. (With every SEA measured the std shrinks instead here: the knee loads, and the laws'
    uncertainty proportional to them, shrink as the knees straighten.)"""
    z = np.zeros(model.nv)
    est = cg.FusedEstimator(model)
    stds = []
    for height in (0.88, 0.92, 0.94, 0.95, 0.96):  # knees 0.88 -> 0.20 rad; reach ends at 0.965 m
        r = est.estimate(stance_q(model, (0.0, height, 0.0), -0.1, 0.1), z, z)
        assert np.all(np.isfinite(r.wrench)) and r.ok
        stds.append(float(r.wrench_std[0, 1]))
    assert all(b > 1.1 * a for a, b in itertools.pairwise(stds)), stds


def test_fused_streams_like_its_batch_and_checks_its_input(model, states):
    Q, QD, QDD = states
    energy = cg.EnergyEstimator(model).estimate_batch(Q, QD, QDD)
    meas = np.where(sea_mask(model), energy.deflection + 1e-3, np.nan)
    est = cg.FusedEstimator(model)
    batch = est.estimate_batch(Q, QD, QDD, measured_deflection=meas)
    stream = est.stream()
    for i in range(len(Q)):
        r = stream.step(Q[i], QD[i], QDD[i], measured_deflection=meas[i])
        assert np.abs(r.wrench - batch.wrench[i]).max() <= 1e-9 * np.abs(batch.wrench[i]).max()
    with pytest.raises(cg.InputError) as exc:
        est.estimate_batch(Q, QD, QDD, measured_deflection=meas[:, :3])
    assert exc.value.parameter == "measured_deflection"
    with pytest.raises(cg.InputError):
        cg.FusedEstimator(model, prestress_sigma=-1.0)
    assert cg.make_estimator("fused", model).method == "fused"


def test_rank_deficient_directions_have_an_infinite_std(model, geometry):
    """A pelvis without springs on stretched legs leaves the vertical split unresolved
    (RANK_DEFICIENT, tests/test_energy.py): its posterior std is infinite, never falsely precise."""
    from castigliano.modelfile import model_from_spec

    rigid = model_from_spec(
        {**model.spec, "compliance": [c for c in model.spec["compliance"] if "pelvis" not in c["joint"]]}
    )
    height = geometry.thigh + geometry.shank + geometry.ankle_height
    q = stance_q(rigid, (0.0, height - 1e-12, 0.0), 0.0, 0.0)
    z = np.zeros(rigid.nv)
    r = cg.FusedEstimator(rigid, geometry="linear").estimate(q, z, z)
    assert r.status & cg.Status.RANK_DEFICIENT and r.unresolved_dim == 1
    assert np.isinf(r.wrench_std[:, 1]).all()  # the vertical split
    assert np.isfinite(r.spring_load_std).all()  # the springs' loads do not move along it


def test_contact_and_measurement_inputs_are_checked(model, states):
    Q, QD, QDD = states
    est = cg.EnergyEstimator(model)
    for bad in (5, True, {"left": np.nan}, {"left": 0.5}):
        with pytest.raises(cg.InputError):
            est.estimate(Q[0], QD[0], QDD[0], contacts=bad)  # type: ignore[arg-type]
    with pytest.raises(cg.InputError) as exc:
        est.stream().step(Q[0], QD[0], QDD[0], measured_deflection=np.zeros(len(model.elements)))
    assert exc.value.parameter == "method"
    meas = np.full(len(model.elements), np.nan)
    meas[1] = 1e300  # a finite but absurd encoder reading
    r = cg.FusedEstimator(model).estimate(Q[0], QD[0], QDD[0], measured_deflection=meas)
    assert r.status & cg.Status.MEASUREMENT_MISMATCH


def _stream_run(est: cg.FusedEstimator, Q, QD, QDD, meas) -> dict[str, np.ndarray]:
    stream = est.stream()
    out: dict[str, list] = {"wrench": [], "wrench_std": [], "spring_load": [], "chi2": [], "iterations": []}
    for i in range(len(Q)):
        r = stream.step(Q[i], QD[i], QDD[i], measured_deflection=meas[i])
        for k in out:
            out[k].append(np.array(getattr(r, k), dtype=float))
    return {k: np.array(v) for k, v in out.items()}


@pytest.mark.parametrize("lossy", [False, True])
def test_newton_reaches_the_gauss_newton_fixed_point_in_fewer_iterations(model, lossy):
    """The fused solve steps on the exact Hessian (the laws' curvature included); the Gauss-Newton
    it replaced (``IP_FUSED_NEWTON = 0``) converges linearly to the same MAP estimate."""
    from castigliano.estimators import _kernel as K

    m = cg.load_model("exo2d") if lossy else model  # the built-in model has bearing friction
    _, Q, QD, QDD = (x[:60] for x in weight_shift(m, duration=4.0, rate=1000.0))
    energy = cg.EnergyEstimator(m).estimate_batch(Q, QD, QDD)
    offset = np.where(np.arange(len(m.elements)) % 2 == 0, 0.01, -0.004)  # pre-stress: a far MAP point
    meas = np.where(sea_mask(m), energy.deflection + offset, np.nan)
    newton = _stream_run(cg.FusedEstimator(m), Q, QD, QDD, meas)
    gn_est = cg.FusedEstimator(m)
    gn_est._int_params[K.IP_FUSED_NEWTON] = 0
    gn = _stream_run(gn_est, Q, QD, QDD, meas)
    for k in ("wrench", "wrench_std", "spring_load", "chi2"):
        assert np.abs(newton[k] - gn[k]).max() <= SOLVER * np.abs(gn[k]).max(), k
    assert newton["iterations"].mean() < gn["iterations"].mean()
    assert newton["iterations"][1:].max() <= 3  # warm: a step and a round-off step
    # and the batch over the same samples is the stream's, to the bit
    batch = cg.FusedEstimator(m).estimate_batch(Q, QD, QDD, measured_deflection=meas)
    assert np.array_equal(batch.wrench, newton["wrench"]) and np.array_equal(batch.iterations, newton["iterations"])


def test_the_base_row_pseudo_inverse_comes_from_the_null_space_qr_to_the_bit():
    """(F7) ``P``, the base-row columns of the known rows' pseudo-inverse, from the QR of step 1
    equals the separate solves for each unit right-hand side (``_base_row_inverse``)."""
    from castigliano.estimators import _kernel as K

    rng = np.random.default_rng(3)
    Ah = rng.normal(size=(4, 7))
    b = rng.normal(size=4)
    wp, wp_ref = np.empty(7), np.empty(7)
    P, P_ref = np.empty((7, 3)), np.empty((7, 3))
    ok, N = K._householder_nullspace_pinv(Ah, b, 1e-12, wp, P)
    ok_ref, N_ref = K._householder_nullspace(Ah, b, 1e-12, wp_ref)
    assert ok and ok_ref and K._base_row_inverse(Ah, 3, 1e-12, P_ref)
    assert np.array_equal(P, P_ref) and np.array_equal(wp, wp_ref) and np.array_equal(N, N_ref)
    assert np.abs(Ah @ P - np.eye(4)[:, :3]).max() <= 1e-12


@pytest.mark.parametrize("lossy", [False, True])
def test_the_streams_short_measurement_path_is_the_general_one(model, states, lossy):
    """``Stream.step`` copies one float array of measurements in (with the losses' equivalent
    deflection, inside the kernel call); anything else takes ``_measurements``: the same rows."""
    m = cg.load_model("exo2d") if lossy else model
    Q, QD, QDD = states
    meas = np.where(sea_mask(m), cg.EnergyEstimator(m).estimate_batch(Q, QD, QDD).deflection + 2e-3, np.nan)
    fast, slow = cg.FusedEstimator(m).stream(), cg.FusedEstimator(m).stream()
    for i in range(len(Q)):
        a = fast.step(Q[i], QD[i], QDD[i], measured_deflection=meas[i])
        b = slow.step(Q[i], QD[i], QDD[i], measured_deflection=list(meas[i]))  # a list: the general path
        assert np.array_equal(fast._measured, slow._measured, equal_nan=True)
        assert np.array_equal(a.wrench, b.wrench) and np.array_equal(a.spring_load, b.spring_load)
    bad = meas[0].copy()
    bad[0] = np.inf
    with pytest.raises(cg.InputError) as exc:
        fast.step(Q[0], QD[0], QDD[0], measured_deflection=bad)
    assert exc.value.parameter == "measured_deflection"


@pytest.mark.parametrize("lossy", [False, True])
def test_the_carried_evaluation_moves_the_fused_stream_only_within_the_solver_tolerance(model, lossy):
    """A closure iteration's fused solve starts from the previous iteration's last evaluation
    (``IP_FUSED_CARRY``: the same problem but for the gap, whose prior rows are recomputed): the
    estimates of solving each closure iteration afresh, in no more Newton iterations."""
    from castigliano.estimators import _kernel as K

    m = cg.load_model("exo2d") if lossy else model
    _, Q, QD, QDD = (x[:60] for x in weight_shift(m, duration=4.0, rate=1000.0))
    energy = cg.EnergyEstimator(m).estimate_batch(Q, QD, QDD)
    offset = np.where(np.arange(len(m.elements)) % 2 == 0, 0.01, -0.004)
    meas = np.where(sea_mask(m), energy.deflection + offset, np.nan)
    carried = _stream_run(cg.FusedEstimator(m), Q, QD, QDD, meas)
    fresh_est = cg.FusedEstimator(m)
    fresh_est._int_params[K.IP_FUSED_CARRY] = 0
    fresh = _stream_run(fresh_est, Q, QD, QDD, meas)
    for k in ("wrench", "wrench_std", "spring_load", "chi2"):
        assert np.abs(carried[k] - fresh[k]).max() <= SOLVER * np.abs(fresh[k]).max(), k
    assert carried["iterations"].max() <= fresh["iterations"].max()


def test_the_near_inversion_is_the_bracketed_one_to_round_off():
    """``deflection_near`` (Newton in the piece from a close start, the fused solve's inversions)
    returns the deflection of ``deflection_piece`` (the bracketed inversion) to round-off, on and
    off the table, from close, far and missing starts."""
    from castigliano._near_inverse import deflection_near
    from castigliano._piecewise import deflection_piece
    from tolerances import EXACT

    knots, coef, load_at_knots, _, n_pieces, anchor = cg.load_model("exo2d").laws.kernel_args()
    rng = np.random.default_rng(5)
    for e in range(knots.shape[0]):
        K = n_pieces[e]
        lo, hi = load_at_knots[e, 0], load_at_knots[e, K]
        width = knots[e, K] - knots[e, 0]
        for load in rng.uniform(lo - 0.2 * (hi - lo), hi + 0.2 * (hi - lo), 100):
            a_ref, k_ref = deflection_piece(knots, coef, load_at_knots, n_pieces, anchor, e, load)
            for guess in (a_ref, a_ref + 1e-9 * width, a_ref - 1e-3 * width, knots[e, 0], knots[e, K], np.nan):
                a, k = deflection_near(knots, coef, load_at_knots, n_pieces, anchor, e, load, guess)
                assert abs(a - a_ref) <= EXACT * (abs(a_ref) + width), (e, load, guess)
                assert (k < 0) == (k_ref < 0) and (k >= K) == (k_ref >= K)
                if 0 <= k < K:
                    assert knots[e, k] <= a <= knots[e, k + 1]
