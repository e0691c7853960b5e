"""Odometry (castigliano.odometry): the base from the stance feet with the IMU/kinematics pitch
fusion (O3), the streaming form, and the deflection fixed point (O4)."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

import castigliano as cg
from castigliano.odometry import (
    StanceOdometry,
    base_and_anchors,
    base_from_stance,
    deflection_consistent_signals,
    first_pass_rows,
    unencoded_joints,
    unencoded_positions,
)
from castigliano.signals import SignalOptions, differentiate, lowpass, prepare
from test_signals import walk, walk_log
from tolerances import EXACT


def test_fused_pitch_is_exact_on_exact_kinematics_over_two_steps(model):
    """Feet flat and fixed while in contact: the stance-kinematics pitch is the true pitch, so the
    fusion (O3) returns it whatever the crossover, through both handovers."""
    t, base, J, C, _ = walk(model)
    for fc in (0.2, 1.0, 5.0):
        est = base_from_stance(model, J, base[:, 2], C, rate=500.0, pitch_crossover_hz=fc)
        assert np.max(np.abs(est - base)) < 1e-9


def test_fused_pitch_removes_the_imu_noise_from_the_accelerations(model):
    """White IMU pitch noise (0.2 mrad) against 17-bit-like encoder noise: above the crossover the
    kinematics carry the pitch, and the base accelerations lose most of the IMU noise."""
    rate = 500.0
    t, base, J, C, _ = walk(model, rate=rate)
    rng = np.random.default_rng(0)
    imu = base[:, 2] + rng.normal(0.0, 2e-4, t.size)
    enc = J + rng.normal(0.0, 1.5e-5, J.shape)

    def acc_error(fc: float | None) -> float:  # noise only: against the same pipeline on exact inputs
        f = lambda x: lowpass(x, rate, 6.0)  # noqa: E731 - the signal stage's default low-pass
        b = base_from_stance(model, f(enc), f(imu), C, rate=rate, pitch_crossover_hz=fc)
        b0 = base_from_stance(model, f(J), f(base[:, 2]), C, rate=rate, pitch_crossover_hz=fc)
        d = differentiate(b, rate, 2) - differentiate(b0, rate, 2)
        return np.sqrt(np.mean(d[100:-100] ** 2, axis=0))  # (x, z, pitch)

    fused, imu_only = acc_error(1.0), acc_error(None)
    assert fused[2] < imu_only[2] / 4  # the pitch acceleration: encoder noise instead of the IMU's
    assert np.all(fused[:2] < 1.05 * imu_only[:2])  # the position: no worse


def test_anchors_can_be_reused_and_are_checked(model):
    t, base, J, C, _ = walk(model)
    b1, anchors = base_and_anchors(model, J, base[:, 2], C)
    assert anchors.handover_rows.size == 1  # the left foot anchors until it lifts, then the right one
    b2, same = base_and_anchors(model, J, base[:, 2], C, anchors=anchors)
    assert np.array_equal(same.anchor, anchors.anchor) and np.array_equal(b1, b2)
    assert np.array_equal(same.position, anchors.position)
    with pytest.raises(cg.InputError) as exc:
        base_and_anchors(model, J[:10], base[:10, 2], C[:10], anchors=anchors)
    assert exc.value.parameter == "anchors"


@pytest.mark.parametrize("fc", [None, 1.0])
def test_stance_odometry_streams_the_batch_base(model, fc):
    """One sample at a time, causal: equal to the batch form without fusion; with the fusion, the
    causal first-order split differs from the zero-lag one by little on exact inputs."""
    t, base, J, C, _ = walk(model, rate=200.0)
    odo = StanceOdometry(model, rate=200.0, pitch_crossover_hz=fc)
    out = np.array([odo.update(J[i], base[i, 2], C[i]) for i in range(t.size)])
    if fc is None:
        ref = base_from_stance(model, J, base[:, 2], C)
        assert np.max(np.abs(out - ref)) < EXACT
    else:
        assert np.max(np.abs(out - base)) < 1e-9  # exact inputs: kinematics and IMU agree
    odo.reset()
    assert np.allclose(odo.update(J[0], base[0, 2], C[0])[:2], out[0, :2])
    with pytest.raises(cg.InputError):
        odo.update(J[0], 0.0, [True])
    with pytest.raises(cg.InputError):
        StanceOdometry(model, rate=100.0, pitch_crossover_hz=60.0)


def test_unencoded_positions_follow_the_passive_spring_convention(model):
    names = unencoded_joints(model)
    assert names == ("left_pelvis_x", "left_pelvis_z", "right_pelvis_x", "right_pelvis_z")
    a = np.arange(len(model.elements), dtype=float)[None] * 1e-3
    q = unencoded_positions(model, a)
    idx = [model.element_names.index(n) for n in names]
    assert np.array_equal(q, -a[:, idx])  # a = -q (docs/conventions.md)


def static_log(model: cg.RobotModel, rows: int = 300, rate: float = 200.0) -> tuple[pd.DataFrame, np.ndarray]:
    """A step stance held still (six encoders and the IMU pitch)."""
    from conftest import stance_q

    q = stance_q(model, (0.05, 0.88, 0.03), -0.15, 0.15)
    cols = {"time": np.arange(rows) / rate, "base.pitch": np.full(rows, q[2])}
    for j in model.joint_names:
        if j in unencoded_joints(model):
            continue
        cols[f"q.{j}"] = np.full(rows, q[3 + model.joint_index(j)])
    return pd.DataFrame(cols), q


def test_deflection_fixed_point_converges_to_its_own_deflections(model):
    log, _ = static_log(model)
    est = cg.EnergyEstimator(model)  # exact geometry, the default
    sig, report, last = deflection_consistent_signals(log, model, est, tol=1e-9, max_passes=8)
    assert report.converged and 2 <= report.passes <= 8 and report.method == "energy"
    assert all(b < a for a, b in zip(report.change, report.change[1:]))  # a contraction
    assert "converged" in str(report)
    # the fixed point: the signals' slide positions are minus the deflections they produce
    final = est.estimate_batch(sig.Q, sig.QD, sig.QDD, contacts=sig.contacts)
    iq = [model.pin.joints[model.pin.getJointId(j)].idx_q for j in unencoded_joints(model)]
    assert np.max(np.abs(sig.Q[:, iq] - unencoded_positions(model, final.deflection))) < 1e-8
    assert np.abs(sig.Q[:, iq]).max() > 1e-4  # the slides really moved (about a millimetre)
    assert last is not None


def test_deflection_fixed_point_is_a_no_op_when_the_log_measures_the_base(model):
    log, q = static_log(model)
    log["base.x"], log["base.z"] = q[0], q[1]
    sig, report, _ = deflection_consistent_signals(log, model, cg.EnergyEstimator(model))
    assert report.passes == 1 and report.change == () and report.converged
    assert np.array_equal(sig.Q, prepare(log, model).Q)
    with pytest.raises(cg.InputError):
        deflection_consistent_signals(log, model, cg.EnergyEstimator(model), max_passes=0)


def test_soled_feet_fuse_the_pitch(model):
    """exo2d's feet have soles: prepare() fuses the pitch (and says so); without soles it keeps the IMU."""
    log, _ = walk_log(model)
    sig = prepare(log, model, SignalOptions(pitch_crossover_hz=1.0))
    assert "pitch" in sig.sources and not any("IMU alone" in n for n in sig.notes)
    from castigliano.model import RobotModel

    point = RobotModel(
        model.name, model.pin, model.base, [(c.name, c.frame, None) for c in model.contacts], model.elements
    )
    sig = prepare(log, point, SignalOptions(pitch_crossover_hz=1.0))
    assert "pitch" not in sig.sources and any("IMU alone" in n for n in sig.notes)


def test_streaming_odometry_with_the_previous_deflections_meets_the_batch_fixed_point(model):
    """A real-time loop: the base from StanceOdometry with the unencoded joints at minus the
    previous sample's deflections, then Stream.step. On a held stance it settles where the batch
    fixed point of (O4) lands."""
    log, q = static_log(model, rows=60)
    names = unencoded_joints(model)
    est = cg.EnergyEstimator(model)
    batch_sig, report, _ = deflection_consistent_signals(log, model, est, tol=1e-9, max_passes=8)
    odo = StanceOdometry(model, rate=200.0, pitch_crossover_hz=None)
    stream = cg.EnergyEstimator(model).stream()
    joints = np.array([q[3 + model.joint_index(j)] for j in model.joint_names])
    slots = [model.joint_names.index(j) for j in names]
    zero = np.zeros(model.nv)
    for _ in range(12):
        base = odo.update(joints, q[2], [True, True])
        qq = cg.signals.configurations(model, base[None], joints[None])[0]
        r = stream.step(qq, zero, zero)
        joints[slots] = unencoded_positions(model, r.deflection)  # used by the next sample
    iq = [model.pin.joints[model.pin.getJointId(j)].idx_q for j in names]
    assert np.max(np.abs(joints[slots] - batch_sig.Q[30, iq])) < 1e-8


def test_stance_odometry_refuses_bad_samples_without_losing_its_state(model):
    t, base, J, C, _ = walk(model, rate=200.0)
    odo = StanceOdometry(model, rate=200.0, pitch_crossover_hz=1.0)
    for i in range(50):
        odo.update(J[i], base[i, 2], C[i])
    with pytest.raises(cg.InputError) as exc:
        odo.update(J[50], float("nan"), C[50])
    assert exc.value.parameter == "pitch"
    bad = J[50].copy()
    bad[3] = np.inf
    with pytest.raises(cg.InputError) as exc:
        odo.update(bad, base[50, 2], C[50])
    assert exc.value.parameter == "joints"
    out = odo.update(J[50], base[50, 2], C[50])  # the state survived the refused samples
    assert np.all(np.isfinite(out)) and np.max(np.abs(out - base[50])) < 1e-9
    with pytest.raises(cg.InputError):
        StanceOdometry(model, origin=(0.0, 0.0, 0.0))
    with pytest.raises(cg.InputError):
        StanceOdometry(model, handover_m=-1.0)
    from castigliano.odometry import choose_anchors

    with pytest.raises(cg.LogError):
        choose_anchors(np.zeros((5, 2), bool), np.zeros((5, 2)), 1e-3)


def test_feet_in_base_compiled_equals_pinocchio(model):
    """The compiled contact-frame kinematics (one call over the samples) against Pinocchio's
    ``updateFramePlacement`` per sample, on random joint positions."""
    import math

    import pinocchio as pin

    from castigliano.odometry import feet_in_base
    from castigliano.signals import configurations

    rng = np.random.default_rng(1)
    J = rng.normal(0.0, 0.4, (50, len(model.joint_names)))
    feet = feet_in_base(model, J)
    Q = configurations(model, np.zeros((50, 3)), J)
    d = model.pin.createData()
    for i in range(50):
        pin.forwardKinematics(model.pin, d, Q[i])
        for c, contact in enumerate(model.contacts):
            M = pin.updateFramePlacement(model.pin, d, contact.frame_id)
            assert np.allclose(feet.position[i, c], M.translation[[0, 2]], rtol=0, atol=EXACT)
            assert abs(feet.pitch[i, c] - math.atan2(M.rotation[0, 2], M.rotation[0, 0])) < EXACT


def test_anchor_rule_continues_from_known_rows(model):
    """A window of a longer log continues the anchor rule from the anchors already chosen: the
    same anchors and handovers as one pass over the whole log, whatever the split row."""
    from castigliano.odometry import choose_anchors

    rng = np.random.default_rng(2)
    C = np.repeat(rng.random((400, 2)) < 0.7, 25, axis=0)
    heights = rng.normal(0.0, 2e-3, C.shape)
    whole = choose_anchors(C, heights, 1e-3)
    assert whole.handover_rows.size > 50
    for p in (1, 137, 5000, 9999):
        part = choose_anchors(C, heights, 1e-3, known=whole.anchor[:p])
        assert np.array_equal(part.anchor, whole.anchor)
        later = whole.handover_rows >= p
        assert np.array_equal(part.handover_rows, whole.handover_rows[later])
        assert np.array_equal(part.reference_rows, whole.reference_rows[later])


def test_anchor_position_carries_the_odometry_into_a_window(model):
    """``anchor_position`` (a window starting inside a long log) puts the base where the whole-log
    odometry has it: the window's base equals the whole log's on every row."""
    t, base, J, C, _ = walk(model)
    whole, anchors = base_and_anchors(model, J, base[:, 2], C)
    w0 = 40
    from castigliano.odometry import feet_in_base

    sub = anchors.window(w0, t.size)
    k = 10  # the carried row, inside the window
    a = anchors.anchor[w0 + k]
    r = feet_in_base(model, J[w0 + k : w0 + k + 1]).in_world_axes(base[w0 + k : w0 + k + 1, 2])[0, a]
    pos = whole[w0 + k, :2] + r  # the anchor's world position there
    assert np.allclose(pos, anchors.position[w0 + k], rtol=0, atol=1e-12)
    part, _ = base_and_anchors(model, J[w0:], base[w0:, 2], C[w0:], anchors=sub, anchor_position=(k, pos))
    assert np.max(np.abs(part - whole[w0:])) < 1e-12


def test_the_first_pass_solves_rows_spaced_by_the_cutoff_the_same_in_any_window():
    """(O4)'s first pass is the next pass's start only: rows every 1 / (40 f_c), chosen by the log's row."""
    rows = np.arange(10_000)
    opts = SignalOptions()  # 6 Hz
    assert np.array_equal(first_pass_rows(rows, 1000.0, opts), rows[::4])  # 4 ms
    assert np.array_equal(first_pass_rows(rows, 100.0, opts), rows)  # 100 Hz: every row
    assert np.array_equal(first_pass_rows(rows, 1000.0, SignalOptions(cutoff_hz=None)), rows)  # no low-pass
    assert np.array_equal(first_pass_rows(rows, 2000.0, SignalOptions(cutoff_hz=12.5)), rows[::4])
    a, b = 1_234, 5_678  # a window starting at the log's row a: the same rows of the log
    assert np.array_equal(first_pass_rows(rows[a:b] - a, 1000.0, opts, first_row=a) + a,
                          first_pass_rows(rows, 1000.0, opts)[(rows[::4] >= a) & (rows[::4] < b)])  # fmt: skip


def test_the_linearized_energy_estimator_keeps_every_other_option(model):
    est = cg.EnergyEstimator(model, tol=1e-9, max_iter=17, constraints=False, min_normal_force=2.5)
    lin = est.linearized()
    assert lin.geometry == "linear" and lin.method == "energy_linear" and lin.linearized() is lin
    assert (lin.tol, lin.max_iter, lin.constraints, lin.min_normal_force) == (1e-9, 17, False, 2.5)
    log, _ = walk_log(model, rate=200.0)
    sig = prepare(log, model)
    ref = cg.EnergyEstimator(model, geometry="linear", tol=1e-9, max_iter=17, constraints=False, min_normal_force=2.5)
    a = lin.estimate_batch(sig.Q, sig.QD, sig.QDD, contacts=sig.contacts)
    b = ref.estimate_batch(sig.Q, sig.QD, sig.QDD, contacts=sig.contacts)
    assert np.array_equal(a.wrench, b.wrench, equal_nan=True)



@pytest.mark.parametrize("rho", [0.3, 0.7])
def test_the_aitken_step_lands_a_single_mode_on_its_fixed_point(rho):
    """(O4)'s step factor on x -> x* + rho (x - x*): after two plain steps, one step of
    aitken_gain lands on x* (a plain step leaves rho of the error)."""
    from castigliano.odometry import aitken_gain

    rng = np.random.default_rng(3)
    x_star, x = rng.normal(size=50), rng.normal(size=50)
    step = lambda x: x_star + rho * (x - x_star) - x  # noqa: E731
    s0 = step(x)
    x = x + s0
    s1 = step(x)
    assert np.allclose(s1, rho * s0)
    gain = aitken_gain(float(np.vdot(s1, s0)), float(np.vdot(s0, s0)))
    assert gain == pytest.approx(1.0 / (1.0 - rho))
    assert np.abs(x + gain * s1 - x_star).max() < 1e-12
    assert np.abs(x + s1 - x_star).max() > 0.1 * np.abs(s1).max()


def test_the_aitken_step_is_plain_outside_its_range():
    from castigliano.odometry import AITKEN_RHO_MAX, aitken_gain

    assert aitken_gain(1.0, 0.0) == 1.0  # no previous step
    assert aitken_gain(0.95, 1.0) == 1.0  # rho >= 0.9: too slow to trust the extrapolation
    assert aitken_gain(2.0, 1.0) == 1.0  # growing
    assert aitken_gain(-0.5, 1.0) == 1.0  # overshooting: a plain step (damping tried, docs/signals.md)
    assert aitken_gain(0.0, 1.0) == 1.0
    assert AITKEN_RHO_MAX == 0.9
