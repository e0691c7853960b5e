"""IMU columns (imu.acc_*, imu.gyro_*): the base angular rate and accelerations from the gyro and
the accelerometer (castigliano.imu, prepare), the [imu] model-file table, and the log checks.

The IMU readings are generated from the true motion independently of the library: for an IMU on
the base in closed form, ``f = R_wi^T (a_P - g)`` with ``a_P = a_O + alpha x r + w x (w x r)``,
and for any mount by Pinocchio's frame API (``getFrameClassicalAcceleration`` of an added frame),
which the library does not use.
"""

from __future__ import annotations

import copy
import re

import numpy as np
import pandas as pd
import pinocchio as pin
import pytest

import castigliano as cg
from castigliano.imu import fit_bias, imu_mount, relative_acceleration
from castigliano.io import validate_log
from castigliano.modelfile import model_from_spec
from castigliano.signals import RowFlag, SignalOptions, configurations, prepare
from test_signals import LEGS, analytic_log, walk_log
from tolerances import EXACT, rel_err

F20 = SignalOptions(cutoff_hz=20.0, use_imu=True)  # bias removal on (the default)
RAW20 = SignalOptions(cutoff_hz=20.0, use_imu=True, imu_bias=False)  # the readings as calibrated
G = np.array([0.0, 0.0, -9.81])
LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED


def _with_imu(spec: dict, **imu) -> cg.RobotModel:
    spec = copy.deepcopy(spec)
    spec["imu"] = imu
    return model_from_spec(spec)


def _ry(a: np.ndarray) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    R = np.zeros((np.size(a), 3, 3))
    R[:, 0, 0], R[:, 0, 2], R[:, 1, 1], R[:, 2, 0], R[:, 2, 2] = c, s, 1.0, -s, c
    return R


def planar_base_imu(base, based, basedd, position=(0.0, 0.0, 0.0), pitch_imu=0.0):
    """Closed-form IMU readings of an IMU on the planar base: (acc_x, acc_z, gyro_y) columns."""
    R_wb = _ry(base[:, 2])
    R_wi = R_wb @ _ry(np.array([pitch_imu]))[0]
    r = R_wb @ np.asarray(position, dtype=float)
    w = np.zeros((len(base), 3))
    w[:, 1] = based[:, 2]
    alpha = np.zeros_like(w)
    alpha[:, 1] = basedd[:, 2]
    a_O = np.stack([basedd[:, 0], np.zeros(len(base)), basedd[:, 1]], axis=1)
    a_P = a_O + np.cross(alpha, r) + np.cross(w, np.cross(w, r))
    f = np.einsum("sji,sj->si", R_wi, a_P - G)  # R_wi^T (a - g)
    return {"imu.acc_x": f[:, 0], "imu.acc_z": f[:, 2], "imu.gyro_y": based[:, 2]}


def pinocchio_imu(model, Q, QD, QDD, frame=None, position=(0.0, 0.0, 0.0), rpy=(0.0, 0.0, 0.0)):
    """IMU readings from Pinocchio's frame kinematics: f = R^T (a_classical - g), w = R^T w_world."""
    m = pin.Model(model.pin)
    if frame is None:
        parent_joint, parent_frame, M = 1, m.getFrameId(m.names[1]), pin.SE3.Identity()
    else:
        fr = m.frames[m.getFrameId(frame)]
        parent_joint, parent_frame, M = fr.parentJoint, m.getFrameId(frame), fr.placement
    M = M * pin.SE3(pin.rpy.rpyToMatrix(*rpy), np.asarray(position, dtype=float))
    fid = m.addFrame(pin.Frame("imu_test", parent_joint, parent_frame, M, pin.FrameType.OP_FRAME))
    d = m.createData()
    S = Q.shape[0]
    f, w = np.empty((S, 3)), np.empty((S, 3))
    for s in range(S):
        pin.forwardKinematics(m, d, Q[s], QD[s], QDD[s])
        R = pin.updateFramePlacement(m, d, fid).rotation
        a = pin.getFrameClassicalAcceleration(m, d, fid, LWA).linear
        f[s] = R.T @ (a - G)
        w[s] = R.T @ pin.getFrameVelocity(m, d, fid, LWA).angular
    return f, w


def _planar_columns(f, w):
    return {"imu.acc_x": f[:, 0], "imu.acc_z": f[:, 2], "imu.gyro_y": w[:, 1]}


def _inner(sig):
    return (sig.flags & RowFlag.EDGE) == 0


# -- planar: the base body -------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("position", "pitch_imu"), [((0.0, 0.0, 0.0), 0.0), ((0.12, 0.0, 0.25), 0.3)], ids=["origin", "offset"]
)
def test_imu_on_the_base_gives_the_true_base_accelerations(model, exo_spec, position, pitch_imu):
    df, (Q, QD, QDD) = analytic_log(model)
    imu = planar_base_imu(Q[:, :3], QD[:, :3], QDD[:, :3], position, pitch_imu)
    for c, v in imu.items():
        df[c] = v
    mod = _with_imu(exo_spec, position=list(position), rpy=[0.0, pitch_imu, 0.0])
    sig = prepare(df, mod, F20)
    ref = prepare(df, mod, SignalOptions(cutoff_hz=20.0, use_imu=False))
    assert sig.sources["base_acceleration"] == "imu" and ref.sources["base_acceleration"] == "differentiated"
    inner = _inner(sig)
    # 20 Hz low-pass of <= 1 Hz signals: gain 1 - (1/20)^4 / 2; one Savitzky–Golay derivative for alpha
    assert rel_err(sig.QDD[inner, :3], QDD[inner, :3]) < 1e-3  # (the edge transient of the low-pass: 3e-4)
    assert rel_err(sig.QDD[inner, :3], QDD[inner, :3]) < rel_err(ref.QDD[inner, :3], QDD[inner, :3])
    assert rel_err(sig.QD[inner, 2], QD[inner, 2]) < 1e-4  # the pitch rate: the gyro
    # positions, the base linear velocity and the joints do not change
    assert np.array_equal(sig.Q, ref.Q) and np.array_equal(sig.QD[:, :2], ref.QD[:, :2])
    assert np.array_equal(sig.QD[:, 3:], ref.QD[:, 3:]) and np.array_equal(sig.QDD[:, 3:], ref.QDD[:, 3:])
    if position != (0.0, 0.0, 0.0):  # the rigid-body terms matter: a model without the offset is wrong
        plain = prepare(df, model, F20)
        assert rel_err(plain.QDD[inner, :2], QDD[inner, :2]) > 100 * rel_err(sig.QDD[inner, :2], QDD[inner, :2])


def test_imu_beats_differentiation_when_the_pitch_is_noisy(model):
    """The walk with a rebuilt base and 2 mrad of white IMU-pitch noise: the differentiated base
    accelerations carry the noise twice differentiated; the IMU ones only its projection of g."""
    df, (t, base, J, C, _) = walk_log(model)
    w = 2 * np.pi
    based = np.stack([0.1 * np.pi * np.sin(np.pi * t / 2), 0.01 * w * np.cos(w * t), 0.02 * w * np.cos(w * t)], 1)
    basedd = np.stack([0.05 * np.pi**2 * np.cos(np.pi * t / 2), -0.01 * w**2 * np.sin(w * t),
                       -0.02 * w**2 * np.sin(w * t)], 1)  # fmt: skip
    np.testing.assert_allclose(np.gradient(base, t, axis=0)[2:-2], based[2:-2], atol=1e-4)  # the oracle itself
    for c, v in planar_base_imu(base, based, basedd).items():
        df[c] = v
    df["contact.left"], df["contact.right"] = C[:, 0].astype(float), C[:, 1].astype(float)
    df["base.pitch"] += np.random.default_rng(7).normal(0.0, 2e-3, len(df))
    sig = prepare(df, model, SignalOptions(use_imu=True))
    ref = prepare(df, model, SignalOptions(use_imu=False))
    inner = _inner(sig)
    err_imu = np.abs(sig.QDD[inner, :3] - basedd[inner]).max(axis=0)
    err_diff = np.abs(ref.QDD[inner, :3] - basedd[inner]).max(axis=0)
    # pitch: the noise differentiated twice (measured 0.026 rad/s^2) against once, low-passed (6e-4)
    assert err_imu[2] < 0.1 * err_diff[2], (err_imu, err_diff)
    # x, z: the differentiated rebuilt base also kinks at the anchor handovers (the filtered joints
    # of a lifting foot; ~10 m/s^2 even without noise), which the accelerometer does not see
    assert np.all(err_imu[:2] < 0.01 * err_diff[:2]), (err_imu, err_diff)
    assert err_imu[:2].max() < 0.05  # m/s^2: g x (2 mrad low-passed at 6 Hz) and the 6 Hz gain on the walk
    assert np.abs(sig.QD[inner, 2] - based[inner, 2]).max() < 1e-3


# -- biases (I4)-(I6) ------------------------------------------------------------------------------

ACC_BIAS = np.array([0.05, 0.0, -0.04])  # [m/s^2] IMU axes: the bench's std, both signs
GYRO_BIAS = np.array([0.0, 0.003, 0.0])  # [rad/s]: 3x the bench's std


def reported_bias(sig, sensor: str) -> np.ndarray:
    """The bias ``sensor`` (``accelerometer`` / ``gyro``) as ``Signals.sources["imu_bias"]`` reports it."""
    m = re.search(sensor + r" \([xyz, ]+\) = \(([^)]*)\)", sig.sources["imu_bias"])
    assert m is not None, sig.sources["imu_bias"]
    return np.array([float(v) for v in m.group(1).split(",")])


def _biased(df: pd.DataFrame, acc=ACC_BIAS, gyro=GYRO_BIAS) -> pd.DataFrame:
    out = df.copy()
    for k, a in enumerate("xyz"):
        if f"imu.acc_{a}" in out.columns:
            out[f"imu.acc_{a}"] += acc[k]
        if f"imu.gyro_{a}" in out.columns:
            out[f"imu.gyro_{a}"] += gyro[k]
    return out


def test_fit_bias_is_the_weighted_mean_and_robust():
    rng = np.random.default_rng(3)
    S = 5000
    y = rng.normal(0.0, 0.05, (S, 3)) + np.array([0.03, -0.02, 0.01])
    use = rng.random(S) > 0.3
    b, w = fit_bias(y, use, 1000.0, None, robust=False)
    assert rel_err(b, np.broadcast_to(y[use].mean(axis=0), b.shape)) < 1e3 * EXACT  # every row: the mean
    assert np.array_equal(w, use.astype(float))
    # 2 % of the rows 100x off (kinks, impacts): plain least squares moves by ~0.1, Tukey's fit stays
    bad = y.copy()
    bad[rng.choice(S, S // 50, replace=False)] += 5.0
    plain, _ = fit_bias(bad, use, 1000.0, None, robust=False)
    robust, w = fit_bias(bad, use, 1000.0, None)
    assert np.abs(plain[0] - [0.03, -0.02, 0.01]).max() > 0.05
    assert np.abs(robust[0] - [0.03, -0.02, 0.01]).max() < 4 * 0.05 / np.sqrt(use.sum())  # 4 sigma of the mean
    assert (w[np.abs(bad - y).max(axis=1) > 0] == 0).all()
    # nothing usable: no bias
    b, w = fit_bias(y, np.zeros(S, dtype=bool), 1000.0)
    assert not b.any() and not w.any()


def test_fit_bias_follows_a_slow_drift_with_a_time_constant():
    """A bias drifting by 0.04 m/s^2 over 10 minutes (a warming MEMS): a constant leaves the
    drift, the random walk with a 60 s time constant follows it within the noise's average."""
    rate = 50.0
    t = np.arange(0.0, 600.0, 1 / rate)
    drift = 0.02 * np.sin(2 * np.pi * t / 1200.0)[:, None] * np.array([1.0, -1.0, 0.5])
    y = drift + np.random.default_rng(4).normal(0.0, 0.05, (t.size, 3))
    use = np.ones(t.size, dtype=bool)
    const, _ = fit_bias(y, use, rate, None)
    walk, _ = fit_bias(y, use, rate, 60.0)
    assert np.abs(const - drift).max() > 0.01
    inside = (t > 120.0) & (t < 480.0)  # noise averaged over ~2 x 60 s: 0.05 / sqrt(6000) ~ 7e-4 rms
    assert np.abs(walk - drift)[inside].max() < 0.003
    # within a time constant of the ends the smoother is one-sided: it lags by ~ slope x 60 s (6e-3)
    assert np.abs(walk - drift).max() < 0.01


@pytest.mark.parametrize(
    ("position", "pitch_imu"), [((0.0, 0.0, 0.0), 0.0), ((0.12, 0.0, 0.25), 0.3)], ids=["origin", "offset"]
)
def test_a_known_bias_is_recovered_from_exact_readings(exo_spec, position, pitch_imu):
    """Exact IMU readings plus a constant bias in IMU axes (a pitched, offset IMU too): the bias
    is reported in IMU axes to 1e-5 (measured 3e-7) and the base states are those of the
    unbiased readings; without the removal the accelerations are off by the bias."""
    mod = _with_imu(exo_spec, position=list(position), rpy=[0.0, pitch_imu, 0.0])
    df, (Q, QD, QDD) = analytic_log(mod)
    for c, v in planar_base_imu(Q[:, :3], QD[:, :3], QDD[:, :3], position, pitch_imu).items():
        df[c] = v
    exact = prepare(df, mod, RAW20)
    sig = prepare(_biased(df), mod, F20)
    raw = prepare(_biased(df), mod, RAW20)
    inner = _inner(sig)
    assert np.abs(reported_bias(sig, "accelerometer") - ACC_BIAS[[0, 2]]).max() < 1e-5
    assert np.abs(reported_bias(sig, "gyro") - GYRO_BIAS[1]).max() < 1e-6
    assert any(n.startswith("IMU biases estimated") for n in sig.notes)
    assert np.abs(sig.QDD[inner, :3] - exact.QDD[inner, :3]).max() < 1e-5
    assert np.abs(sig.QD[inner, 2] - exact.QD[inner, 2]).max() < 1e-6
    assert np.abs(raw.QDD[inner, :2] - exact.QDD[inner, :2]).max() > 0.5 * np.abs(ACC_BIAS).max()
    assert np.abs(raw.QD[inner, 2] - exact.QD[inner, 2]).min() > 0.9 * GYRO_BIAS[1]
    assert np.array_equal(sig.Q, exact.Q) and np.array_equal(sig.QD[:, :2], exact.QD[:, :2])


def test_without_bias_the_removal_changes_nothing(model):
    """Exact readings: the fitted biases are below 1e-6 (measured 3e-7 m/s^2, 3e-8 rad/s), the
    accelerations move by less than 1e-6 m/s^2; the gravity sign and frames are those of the
    readings as given (an accelerometer flipped upside down is still refused)."""
    df = _imu_log(model)
    sig = prepare(df, model, F20)
    exact = prepare(df, model, RAW20)
    assert sig.sources["base_acceleration"] == "imu" and exact.sources["imu_bias"] == "not estimated (imu_bias=False)"
    assert np.abs(reported_bias(sig, "accelerometer")).max() < 1e-6
    assert np.abs(reported_bias(sig, "gyro")).max() < 1e-7
    assert np.abs(sig.QDD - exact.QDD).max() < 1e-6
    assert np.array_equal(sig.Q, exact.Q) and np.array_equal(sig.QD[:, :2], exact.QD[:, :2])
    flipped = df.copy()
    flipped[["imu.acc_x", "imu.acc_z"]] *= -1.0  # a bias of -2 g would fit it: refused before any fit
    with pytest.raises(cg.LogError, match="sign flipped"):
        prepare(flipped, model, F20)


def test_bias_is_recovered_on_a_walk_with_a_rebuilt_base(model):
    """The two-step walk, base rebuilt from the stance feet (its twice-differentiated position
    kinks by ~10 m/s^2 at the handovers), 2 mrad of pitch noise: the robust fit recovers the
    bias to 5e-3 m/s^2 (measured 2.1e-3 in x, 1.5e-4 in z over 2 s) and the gyro's to 1e-4 rad/s."""
    df, (t, base, J, C, _) = walk_log(model)
    w = 2 * np.pi
    based = np.stack([0.1 * np.pi * np.sin(np.pi * t / 2), 0.01 * w * np.cos(w * t), 0.02 * w * np.cos(w * t)], 1)
    basedd = np.stack([0.05 * np.pi**2 * np.cos(np.pi * t / 2), -0.01 * w**2 * np.sin(w * t),
                       -0.02 * w**2 * np.sin(w * t)], 1)  # fmt: skip
    for c, v in planar_base_imu(base, based, basedd).items():
        df[c] = v
    df["contact.left"], df["contact.right"] = C[:, 0].astype(float), C[:, 1].astype(float)
    df["base.pitch"] += np.random.default_rng(7).normal(0.0, 2e-3, len(df))
    sig = prepare(_biased(df), model, SignalOptions(use_imu=True))
    exact = prepare(df, model, SignalOptions(use_imu=True, imu_bias=False))
    raw = prepare(_biased(df), model, SignalOptions(use_imu=True, imu_bias=False))
    inner = _inner(sig)
    assert np.abs(reported_bias(sig, "accelerometer") - ACC_BIAS[[0, 2]]).max() < 5e-3
    assert np.abs(reported_bias(sig, "gyro") - GYRO_BIAS[1]).max() < 1e-4
    err = np.abs(sig.QDD[inner, :2] - exact.QDD[inner, :2]).max()
    assert err < 5e-3 and err < 0.1 * np.abs(raw.QDD[inner, :2] - exact.QDD[inner, :2]).max()


def test_the_demo_says_whether_it_used_the_imu():
    from castigliano.demo import imu_statement

    assert SignalOptions().use_imu is False and SignalOptions().imu_bias is True  # docs/signals.md § IMU biases
    assert "use_imu=False" in imu_statement() and "not from the IMU" in imu_statement()
    assert "biases estimated from the log and removed" in imu_statement(SignalOptions(use_imu=True))
    assert "readings as calibrated" in imu_statement(SignalOptions(use_imu=True, imu_bias=False))


def test_bias_options_are_checked():
    for kw, param in (({"imu_bias": 1}, "options.imu_bias"), ({"imu_bias_time_s": 0.0}, "options.imu_bias_time_s"),
                      ({"imu_bias_time_s": float("inf")}, "options.imu_bias_time_s")):  # fmt: skip
        with pytest.raises(cg.InputError) as exc:
            SignalOptions(**kw)
        assert exc.value.parameter == param
    assert SignalOptions(imu_bias_time_s=None).imu_bias_time_s is None


# -- other bodies: Pinocchio's kinematics ----------------------------------------------------------


def test_imu_on_a_thigh_uses_the_joint_kinematics(model, exo_spec):
    df, (Q, QD, QDD) = analytic_log(model)
    mount = {"frame": "left_thigh", "position": [0.02, 0.0, -0.15], "rpy": [0.0, -0.4, 0.0]}
    f, w = pinocchio_imu(model, Q, QD, QDD, **mount)
    for c, v in _planar_columns(f, w).items():
        df[c] = v
    for j in LEGS:  # exact joint rates: the base rows then inherit no joint differentiation error
        iv = model.pin.joints[model.pin.getJointId(j)].idx_v
        df[f"qd.{j}"], df[f"qdd.{j}"] = QD[:, iv], QDD[:, iv]
    mod = _with_imu(exo_spec, **mount)
    assert not imu_mount(mod).on_base and imu_mount(mod).joint_id == mod.pin.getJointId("left_hip")
    sig = prepare(df, mod, F20)
    inner = _inner(sig)
    assert sig.sources["base_acceleration"] == "imu"
    assert rel_err(sig.QDD[inner, :3], QDD[inner, :3]) < 1e-3
    assert rel_err(sig.QD[inner, 2], QD[inner, 2]) < 1e-3  # gyro minus the hip rate
    # the same readings taken as if the IMU sat on the pelvis: wrong by the hip's motion
    wrong = prepare(df, _with_imu(exo_spec, position=mount["position"], rpy=mount["rpy"]), F20)
    assert rel_err(wrong.QD[inner, 2], QD[inner, 2]) > 0.5


def test_closed_form_and_pinocchio_paths_agree_on_the_base(model, exo_spec):
    _, (Q, QD, QDD) = analytic_log(model, T=0.2)
    mod = _with_imu(exo_spec, position=[0.1, 0.0, 0.3], rpy=[0.0, 0.2, 0.0])
    mount = imu_mount(mod)
    a = relative_acceleration(mount, mod, Q, QD, QDD)
    b = relative_acceleration(mount, mod, Q, QD, QDD, closed_form=False)
    assert rel_err(a, b) < 1e3 * EXACT
    # the test's independent generator agrees with its closed form too
    f, w = pinocchio_imu(model, Q, QD, QDD, position=(0.1, 0.0, 0.3), rpy=(0.0, 0.2, 0.0))
    cf = planar_base_imu(Q[:, :3], QD[:, :3], QDD[:, :3], (0.1, 0.0, 0.3), 0.2)
    assert rel_err(f[:, [0, 2]], np.stack([cf["imu.acc_x"], cf["imu.acc_z"]], 1)) < 1e3 * EXACT
    assert np.abs(f[:, 1]).max() < 1e3 * EXACT and np.abs(w[:, [0, 2]]).max() < 1e3 * EXACT


# -- conventions and refusals ----------------------------------------------------------------------


def _imu_log(model):
    df, (Q, QD, QDD) = analytic_log(model)
    for c, v in planar_base_imu(Q[:, :3], QD[:, :3], QDD[:, :3]).items():
        df[c] = v
    return df


def test_at_rest_the_accelerometer_reads_plus_g_up(model):
    df = _imu_log(model)
    sig = prepare(df, model, F20)
    # mean specific force over the log: ~ +9.81 along the (nearly upright) IMU's z
    assert df["imu.acc_z"].mean() == pytest.approx(9.81, rel=2e-2)
    assert sig.sources["base_acceleration"] == "imu"
    flipped = df.copy()
    flipped[["imu.acc_x", "imu.acc_z"]] *= -1.0
    with pytest.raises(cg.LogError, match="sign flipped") as exc:
        prepare(flipped, model, F20)
    assert exc.value.column == "imu.acc_z"


def test_accelerometer_in_g_is_refused(model):
    df = _imu_log(model)
    df[["imu.acc_x", "imu.acc_z"]] /= 9.81
    with pytest.raises(cg.LogError, match=r"in g\? multiply by 9.81") as exc:
        validate_log(df, model)
    assert exc.value.column == "imu.acc_z"
    df[["imu.acc_x", "imu.acc_z"]] *= 9.81 * 5
    with pytest.raises(cg.LogError, match="median norm near the gravity"):
        validate_log(df, model)


def test_gyro_in_degrees_per_second_is_refused(model):
    df = _imu_log(model)
    deg = df.copy()
    deg["imu.gyro_y"] = np.degrees(deg["imu.gyro_y"])  # a slow pitch: < 30 "rad/s", caught by prepare
    validate_log(deg, model)
    with pytest.raises(cg.LogError, match="deg/s") as exc:
        prepare(deg, model, F20)
    assert exc.value.column == "imu.gyro_y"
    neg = df.copy()
    neg["imu.gyro_y"] *= -1.0
    with pytest.raises(cg.LogError, match="sign or axis flipped"):
        prepare(neg, model, F20)
    fast = df.copy()
    fast["imu.gyro_y"] = np.where((df["time"] > 1.0) & (df["time"] < 1.1), 60.0, df["imu.gyro_y"])
    with pytest.raises(cg.LogError, match="deg/s") as exc:
        validate_log(fast, model)
    assert exc.value.column == "imu.gyro_y" and exc.value.row == int(np.argmax(df["time"].to_numpy() > 1.0))
    spike = df.copy()
    spike.loc[500:501, "imu.gyro_y"] = 60.0  # an impact: 2 samples
    validate_log(spike, model)


def test_imu_columns_are_an_optional_group(model):
    df = _imu_log(model)
    info = validate_log(df, model)
    assert info.has_imu and info.groups["imu"] == ("imu.acc_x", "imu.acc_z", "imu.gyro_y")
    partial = df.drop(columns=["imu.gyro_y"])
    info = validate_log(partial, model)
    assert not info.has_imu and any("imu: only 2 of 3" in w for w in info.warnings)
    assert prepare(partial, model, F20).sources["base_acceleration"] == "differentiated"
    # use_imu=False: as without the columns
    off = prepare(df, model, SignalOptions(cutoff_hz=20.0, use_imu=False))
    none = prepare(df.drop(columns=["imu.acc_x", "imu.acc_z", "imu.gyro_y"]), model, F20)
    assert np.array_equal(off.QDD, none.QDD) and any("use_imu=False" in n for n in off.notes)
    # NaN gaps: bridged and flagged like any used column; longer ones refused
    gap = df.copy()
    gap.loc[300:301, "imu.acc_x"] = np.nan
    sig = prepare(gap, model, F20)
    assert not sig.valid[300:302].any() and sig.valid[299] and np.isfinite(sig.QDD).all()
    gap.loc[300:310, "imu.acc_x"] = np.nan
    with pytest.raises(cg.LogError, match="missing values") as exc:
        validate_log(gap, model)
    assert exc.value.column == "imu.acc_x" and exc.value.row == 300
    bad = df.copy().astype({"imu.gyro_y": object})
    bad.loc[5, "imu.gyro_y"] = "x"
    with pytest.raises(cg.LogError, match="non-numeric") as exc:
        validate_log(bad, model)
    assert exc.value.column == "imu.gyro_y" and exc.value.row == 5
    with pytest.raises(cg.InputError) as exc:
        SignalOptions(use_imu=1)
    assert exc.value.parameter == "options.use_imu"


@pytest.mark.parametrize(
    ("imu", "param"),
    [
        ({"frame": "nope"}, "imu.frame"),
        ({"position": [0.0, 0.1]}, "imu.position"),
        ({"rpy": [0.1, 0.0, 0.0]}, "imu.rpy"),  # planar: the IMU's y axis must be the plane's normal
        ({"rpy": [0.0, 0.0, 0.2]}, "imu.rpy"),
        ({"frmae": "pelvis"}, "imu"),
    ],
)
def test_imu_table_is_checked(exo_spec, imu, param):
    with pytest.raises(cg.ModelError) as exc:
        _with_imu(exo_spec, **imu)
    assert exc.value.parameter == param


def test_imu_table_in_a_model_file(tmp_path):
    from castigliano.modelfile import builtin_model_path

    text = builtin_model_path("exo2d").read_text() + '\n[imu]\nframe = "pelvis"\nposition = [0.0, 0.0, 0.1]\n'
    (tmp_path / "exo.toml").write_text(text)
    mount = imu_mount(cg.load_model(tmp_path / "exo.toml"))
    assert mount.on_base and mount.frame == "pelvis"
    np.testing.assert_allclose(mount.translation, [0.0, 0.0, 0.1], atol=EXACT)


# -- spatial: the biped's free flyer ---------------------------------------------------------------


def test_spatial_biped_base_from_the_imu(tmp_path):
    """Yaw (0.5 Hz) over pitch (0.8 Hz) with a 3-D translation: the free-flyer rows
    ``(R^T p'' - w x R^T p', dw/dt)`` and ``w`` from an IMU offset and tilted on the pelvis."""
    from biped import write_biped

    path = write_biped(tmp_path)
    path.write_text(
        path.read_text() + '\n[imu]\nframe = "pelvis"\nposition = [0.05, -0.03, 0.12]\nrpy = [0.1, -0.2, 0.3]\n'
    )
    model = cg.load_model(path)
    rate = 500.0
    t = np.arange(0.0, 2.0, 1 / rate)
    wy, wp = 2 * np.pi * 0.5, 2 * np.pi * 0.8
    psi, dpsi, ddpsi = 0.4 * np.sin(wy * t), 0.4 * wy * np.cos(wy * t), -0.4 * wy**2 * np.sin(wy * t)
    th, dth, ddth = 0.1 * np.sin(wp * t), 0.1 * wp * np.cos(wp * t), -0.1 * wp**2 * np.sin(wp * t)
    p = np.stack([0.3 * np.sin(wy * t), 0.1 * np.cos(wp * t), 0.9 + 0.02 * np.sin(wp * t)], 1)
    dp = np.stack([0.3 * wy * np.cos(wy * t), -0.1 * wp * np.sin(wp * t), 0.02 * wp * np.cos(wp * t)], 1)
    ddp = np.stack([-0.3 * wy**2 * np.sin(wy * t), -0.1 * wp**2 * np.cos(wp * t), -0.02 * wp**2 * np.sin(wp * t)], 1)
    # R = Rz(psi) Ry(th): w_b = Ry^T e_z psi' + e_y th', dw_b = Ry^T e_z psi'' - th' e_y x (Ry^T e_z psi') + e_y th''
    Ry = _ry(th)
    ez, ey = np.array([0.0, 0.0, 1.0]), np.array([0.0, 1.0, 0.0])
    u = np.einsum("sji,j->si", Ry, ez)
    w_b = u * dpsi[:, None] + ey * dth[:, None]
    dw_b = u * ddpsi[:, None] - np.cross(ey * dth[:, None], u * dpsi[:, None]) + ey * ddth[:, None]
    R = np.array([pin.rpy.rpyToMatrix(0.0, b, a) for a, b in zip(psi, th)])
    quat = np.array([pin.Quaternion(r).coeffs() for r in R])
    v_b = np.einsum("sji,sj->si", R, dp)
    true_v = np.concatenate([v_b, w_b], 1)
    true_a = np.concatenate([np.einsum("sji,sj->si", R, ddp) - np.cross(w_b, v_b), dw_b], 1)
    nj = len(model.joint_names)
    Q = configurations(model, np.concatenate([p, quat], 1), np.zeros((t.size, nj)))
    QD = np.concatenate([true_v, np.zeros((t.size, nj))], 1)
    QDD = np.concatenate([true_a, np.zeros((t.size, nj))], 1)
    f, w = pinocchio_imu(model, Q, QD, QDD, "pelvis", (0.05, -0.03, 0.12), (0.1, -0.2, 0.3))
    cols = {"time": t}
    for c, v in zip(("x", "y", "z", "qx", "qy", "qz", "qw"), np.concatenate([p, quat], 1).T):
        cols[f"base.{c}"] = v
    for j in model.joint_names:
        cols[f"q.{j}"] = np.zeros(t.size)
    for k, a in enumerate("xyz"):
        cols[f"imu.acc_{a}"], cols[f"imu.gyro_{a}"] = f[:, k], w[:, k]
    df = pd.DataFrame(cols)
    sig = prepare(df, model, F20)
    ref = prepare(df, model, SignalOptions(cutoff_hz=20.0, use_imu=False))
    assert sig.sources["base_acceleration"] == "imu"
    inner = _inner(sig)
    assert rel_err(sig.QD[inner, 3:6], w_b[inner]) < 1e-4
    assert rel_err(sig.QDD[inner, :6], true_a[inner]) < 1e-3
    assert np.array_equal(sig.QD[:, :3], ref.QD[:, :3])  # the linear velocity: the position's derivative
    # biases on every axis (IMU axes, the IMU tilted on the pelvis): recovered, the rows unchanged
    acc, gyro = np.array([0.04, -0.03, 0.05]), np.array([0.002, -0.001, 0.003])
    biased = prepare(_biased(df, acc, gyro), model, F20)
    assert np.abs(reported_bias(biased, "accelerometer") - acc).max() < 1e-5
    assert np.abs(reported_bias(biased, "gyro") - gyro).max() < 1e-6
    assert np.abs(biased.QDD[inner, :6] - sig.QDD[inner, :6]).max() < 1e-5
    assert np.abs(biased.QD[inner, 3:6] - sig.QD[inner, 3:6]).max() < 1e-6
    raw = prepare(_biased(df, acc, gyro), model, RAW20)
    assert np.abs(raw.QDD[inner, :3] - sig.QDD[inner, :3]).max() > 0.5 * np.abs(acc).max()
    # a spatial deg/s gyro is refused
    for a in "xyz":
        df[f"imu.gyro_{a}"] = np.degrees(df[f"imu.gyro_{a}"])
    with pytest.raises(cg.LogError, match="deg/s"):
        prepare(df, model, F20)


@pytest.mark.parametrize("name", ["spline", "kalman"])
def test_imu_with_each_smoother(model, name):
    df = _imu_log(model)
    _, (Q, QD, QDD) = analytic_log(model)
    sig = prepare(df, model, SignalOptions(cutoff_hz=20.0, derivative=name, use_imu=True))
    ref = prepare(df, model, SignalOptions(cutoff_hz=20.0, derivative=name, use_imu=False))
    inner = _inner(sig)
    assert sig.sources["base_acceleration"] == "imu"
    assert rel_err(sig.QDD[inner, :3], QDD[inner, :3]) < 1e-3
    assert rel_err(sig.QDD[inner, :3], QDD[inner, :3]) < rel_err(ref.QDD[inner, :3], QDD[inner, :3])
