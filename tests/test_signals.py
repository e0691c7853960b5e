"""castigliano.signals: filters and differentiators on analytic oracles, base reconstruction
from the stance kinematics, contact detection, and prepare() from a log to states."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pinocchio as pin
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import castigliano as cg
from castigliano import exo2d
from castigliano.signals import (
    RowFlag,
    SignalOptions,
    base_from_stance,
    configurations,
    detect_contacts,
    differentiate,
    lowpass,
    prepare,
    sg_window,
    sole_positions,
)
from tolerances import EXACT, rel_err

LEGS = [f"{s}_{j}" for s in ("left", "right") for j in ("hip", "knee", "ankle")]

#: the analytic-oracle tests use signals up to ~10 Hz: a 20 Hz cutoff keeps them intact
F20 = SignalOptions(cutoff_hz=20.0)


# -- synthetic motions ----------------------------------------------------------------------------


def _ramp(s: np.ndarray) -> np.ndarray:
    """Smooth 0 -> 1 on s in [0, 1] (zero velocity at both ends)."""
    s = np.clip(s, 0.0, 1.0)
    return 0.5 * (1.0 - np.cos(np.pi * s))


def walk(model: cg.RobotModel, rate: float = 500.0, lift: float = 0.04):
    """Two steps of exo2d, exact kinematics, feet flat: double stance, right swing 0.2 -> 0.4 m,
    double stance, left swing 0 -> 0.6 m, double stance. Returns t, base (S, 3), joints
    (S, n_joints) in model.joint_names order, true contacts (S, 2), sole heights (S, 2)."""
    g = exo2d.geometry(model.spec["exo2d"])
    t = np.arange(0.0, 2.0, 1.0 / rate)
    px = 0.1 + 0.4 * _ramp(t / 2.0)
    pz = 0.86 + 0.01 * np.sin(2 * np.pi * t)
    pitch = 0.05 + 0.02 * np.sin(2 * np.pi * t)
    sr = (t - 0.4) / 0.4  # right swing phase
    sl = (t - 1.2) / 0.4  # left swing phase
    right_x, right_z = 0.2 + 0.2 * _ramp(sr), lift * np.where((sr > 0) & (sr < 1), np.sin(np.pi * sr) ** 2, 0.0)
    left_x, left_z = 0.6 * _ramp(sl), lift * np.where((sl > 0) & (sl < 1), np.sin(np.pi * sl) ** 2, 0.0)
    joints = np.zeros((t.size, len(model.joint_names)))
    for i in range(t.size):
        for side, x, z in (("left", left_x[i], left_z[i]), ("right", right_x[i], right_z[i])):
            a = exo2d.leg_inverse_kinematics(g, px[i], pz[i], pitch[i], x, z)
            for name, v in (("hip", a.hip), ("knee", a.knee), ("ankle", a.ankle)):
                joints[i, model.joint_names.index(f"{side}_{name}")] = v
    contacts = np.stack([(sl <= 0) | (sl >= 1), (sr <= 0) | (sr >= 1)], axis=1)
    base = np.stack([px, pz, pitch], axis=1)
    return t, base, joints, contacts, np.stack([left_z, right_z], axis=1)


def walk_log(model: cg.RobotModel, **kw) -> tuple[pd.DataFrame, tuple]:
    t, base, joints, contacts, heights = walk(model, **kw)
    cols = {"time": t}
    for j in LEGS:
        cols[f"q.{j}"] = joints[:, model.joint_names.index(j)]
    cols["base.pitch"] = base[:, 2]
    return pd.DataFrame(cols), (t, base, joints, contacts, heights)


# -- lowpass --------------------------------------------------------------------------------------


def test_lowpass_passes_slow_and_stops_fast_sines_without_lag():
    rate = 1000.0
    t = np.arange(0, 4.0, 1 / rate)
    slow = np.sin(2 * np.pi * 1.5 * t + 0.3)
    fast = np.sin(2 * np.pi * 150.0 * t)
    inner = slice(200, -200)
    # no lag; gain at 1.5 Hz: 1 / (1 + (1.5 / 20)^4) = 1 - 3.2e-5
    assert np.max(np.abs(lowpass(slow, rate, 20.0, 2) - slow)[inner]) < 3.5e-5
    assert np.max(np.abs(lowpass(slow, rate, 20.0, 2) - slow)) < 1e-3  # edges: odd padding, small transient
    # 150 Hz vs 20 Hz cutoff, 2nd order applied twice: |H|^2 = 1 / (1 + (150/20)^4)
    resid = lowpass(fast, rate, 20.0, 2)[inner]
    assert np.max(np.abs(resid)) < 1.2 / (1 + (150 / 20) ** 4)


def test_lowpass_is_minus_6_db_at_the_cutoff():
    rate = 1000.0
    t = np.arange(0, 10.0, 1 / rate)
    y = lowpass(np.sin(2 * np.pi * 20.0 * t), rate, 20.0, 2)
    assert np.max(np.abs(y[2000:-2000])) == pytest.approx(0.5, abs=2e-3)


def test_lowpass_vectorized_over_columns_and_none():
    rng = np.random.default_rng(1)
    X = rng.normal(size=(300, 4))
    Y = lowpass(X, 200.0, 15.0)
    for c in range(4):
        np.testing.assert_allclose(Y[:, c], lowpass(X[:, c], 200.0, 15.0), rtol=0, atol=1e-14)
    Z = lowpass(X, 200.0, None)
    assert np.array_equal(Z, X) and Z is not X


@pytest.mark.parametrize(
    ("kw", "param"),
    [({"cutoff_hz": 150.0}, "cutoff_hz"), ({"cutoff_hz": -1.0}, "cutoff_hz"), ({"order": 0}, "order")],
)
def test_lowpass_bad_arguments(kw, param):
    args = {"cutoff_hz": 20.0, "order": 2} | kw
    with pytest.raises(cg.InputError) as exc:
        lowpass(np.zeros(100), 200.0, **args)
    assert exc.value.parameter == param
    with pytest.raises(cg.InputError, match="NaN"):
        lowpass(np.array([0.0, np.nan, 1.0]), 200.0, 20.0)


# -- differentiate -------------------------------------------------------------------------------


@settings(max_examples=40, deadline=None)
@given(
    coeffs=st.lists(st.floats(-5, 5), min_size=5, max_size=5),
    rate=st.sampled_from([100.0, 200.0, 500.0, 1000.0]),
    window=st.floats(0.01, 0.1),
)
def test_savitzky_golay_is_exact_on_quartics_everywhere(coeffs, rate, window):
    t = np.arange(0.0, 0.5, 1 / rate) - 0.2
    p = np.polynomial.Polynomial(coeffs)
    x = p(t)
    d1, d2 = p.deriv(1)(t), p.deriv(2)(t)
    scale = 1.0 + np.max(np.abs(coeffs))
    assert np.max(np.abs(differentiate(x, rate, 1, window, 4) - d1)) < 1e-8 * scale * rate
    assert np.max(np.abs(differentiate(x, rate, 2, window, 4) - d2)) < 1e-8 * scale * rate**2


def test_savitzky_golay_on_sines_meets_its_error_bound():
    """3 Hz sine at 1 kHz, 41-sample quartic fits: a truncation error of 4e-5 inside (it falls
    like T^4 with the window T); the end fits are off-centre and worse."""
    rate, f = 1000.0, 3.0
    w = 2 * np.pi * f
    t = np.arange(0.0, 2.0, 1 / rate)
    x = np.stack([np.sin(w * t), np.cos(w * t)], axis=1)
    dx = np.stack([w * np.cos(w * t), -w * np.sin(w * t)], axis=1)
    d1 = differentiate(x, rate, 1, 0.04, 4)
    d2 = differentiate(x, rate, 2, 0.04, 4)
    inner = slice(50, -50)
    assert rel_err(d1[inner], dx[inner]) < 1e-4
    assert rel_err(d2[inner], -(w**2) * x[inner]) < 1e-4
    assert rel_err(d1, dx) < 1e-3
    assert rel_err(d2, -(w**2) * x) < 2e-2
    # halving the window (same order) cuts the interior error by > 10 (4th-order convergence)
    e_half = rel_err(differentiate(x, rate, 1, 0.02, 4)[inner], dx[inner])
    assert e_half < rel_err(d1[inner], dx[inner]) / 10


def test_differentiate_vectorized_short_and_bad():
    rng = np.random.default_rng(2)
    X = rng.normal(size=(50, 3))
    D = differentiate(X, 100.0, 1)
    for c in range(3):
        np.testing.assert_allclose(D[:, c], differentiate(X[:, c], 100.0, 1), atol=1e-12)
    assert sg_window(100.0, 0.04, 4) == 7 and sg_window(1000.0, 0.04, 4) == 41 and sg_window(1000.0, 0.04, 4, 20) == 19
    # few samples: the window shrinks to the data
    assert differentiate(np.arange(6.0) ** 2, 1.0, 2).tolist() == pytest.approx([2.0] * 6)
    with pytest.raises(cg.InputError, match="too few"):
        differentiate(np.arange(5.0), 1.0, 1)
    with pytest.raises(cg.InputError) as exc:
        differentiate(np.zeros(50), 100.0, 3)
    assert exc.value.parameter == "order"
    with pytest.raises(cg.InputError) as exc:
        differentiate(np.zeros(50), -1.0, 1)
    assert exc.value.parameter == "rate"


# -- base from stance ---------------------------------------------------------------------------


def test_base_from_stance_reproduces_a_double_stance_weight_shift(model, geometry):
    rate = 200.0
    t = np.arange(0.0, 3.0, 1 / rate)
    px = 0.03 + 0.08 * np.sin(2 * np.pi * t / 3.0)
    pz = 0.88 + 0.02 * np.sin(2 * np.pi * t)
    pitch = 0.05 + 0.04 * np.cos(2 * np.pi * 0.7 * t)
    ang = exo2d.stance_trajectory(geometry, t, px, pz, pitch, -0.15, 0.15)
    J = np.zeros((t.size, len(model.joint_names)))
    for name, v in ang.items():
        J[:, model.joint_names.index(name)] = v
    C = np.ones((t.size, 2), dtype=bool)
    base = base_from_stance(model, J, pitch, C, origin=(-0.15, 0.0))
    assert np.max(np.abs(base - np.stack([px, pz, pitch], 1))) < EXACT
    # default origin: the first stance sole (left: first in model order of two level soles) at x = 0
    base0 = base_from_stance(model, J, pitch, C)
    assert np.max(np.abs(base0[:, 0] - (px + 0.15))) < EXACT and np.max(np.abs(base0[:, 1] - pz)) < EXACT


def test_base_from_stance_over_two_steps_is_exact_and_continuous(model):
    t, base, J, C, heights = walk(model)
    est = base_from_stance(model, J, base[:, 2], C)
    assert np.max(np.abs(est - base)) < EXACT
    step = np.abs(np.diff(est[:, :2], axis=0)).max()
    assert step <= np.abs(np.diff(base[:, :2], axis=0)).max() + EXACT


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 2**32 - 1))
def test_base_from_stance_any_true_subset_of_contacts(model, seed):
    """Dropping true contact flags only changes the hand-over times: still exact, as long as
    some kept foot is in contact in both rows wherever the true flags have one."""
    t, base, J, C, _ = walk(model, rate=200.0)
    rng = np.random.default_rng(seed)
    keep = C & (rng.random(C.shape) < 0.6)
    for i in range(1, t.size):
        both = np.flatnonzero(C[i] & C[i - 1])
        if both.size and not (keep[i] & keep[i - 1]).any():
            keep[i - 1 : i + 1, both[rng.integers(both.size)]] = True
    assert (keep != C).any()
    est = base_from_stance(model, J, base[:, 2], keep, origin=(0.0, 0.0) if keep[0, 0] else (0.2, 0.0))
    assert np.max(np.abs(est - base)) < EXACT


def test_base_from_stance_with_wrong_contacts_stays_continuous(model):
    """Flags that say 'left' while the left foot swings: the base is wrong but continuous."""
    t, base, J, C, _ = walk(model, rate=200.0)
    wrong = np.zeros_like(C)
    wrong[:, 0] = True
    wrong[t > 1.0, 0] = False
    wrong[t > 1.0, 1] = True
    est = base_from_stance(model, J, base[:, 2], wrong)
    kin_step = np.abs(np.diff(sole_positions(model, configurations(model, base, J)), axis=0)).max()
    assert np.abs(np.diff(est[:, :2], axis=0)).max() <= np.abs(np.diff(base[:, :2], axis=0)).max() + kin_step


def test_base_from_stance_errors(model, tmp_path):
    n = 10
    J = np.zeros((n, len(model.joint_names)))
    with pytest.raises(cg.LogError, match="no contact") as exc:
        base_from_stance(model, J, np.zeros(n), np.zeros((n, 2), bool))
    assert exc.value.column == "contact.left"
    with pytest.raises(cg.InputError) as exc:
        base_from_stance(model, J[:, :3], np.zeros(n), np.ones((n, 2), bool))
    assert exc.value.parameter == "joints"
    with pytest.raises(cg.InputError) as exc:
        base_from_stance(model, J, np.zeros(n), np.ones((n, 3), bool))
    assert exc.value.parameter == "contacts"
    from biped import write_biped

    spatial = cg.load_model(write_biped(tmp_path))
    with pytest.raises(cg.LogError, match="base pose columns"):
        base_from_stance(spatial, np.zeros((n, len(spatial.joint_names))), np.zeros(n), np.ones((n, 2), bool))


# -- contact detection --------------------------------------------------------------------------


def test_detect_contacts_finds_the_lifted_foot(model):
    t, base, J, C, heights = walk(model)
    Q = configurations(model, base, J)
    det = detect_contacts(model, Q, 500.0)
    assert det[C].all()  # every true stance sample is detected (feet flat on level ground)
    high = heights > 0.015 + 1e-9  # above threshold + hysteresis
    assert not det[high].any()
    assert det.any(axis=1).all()
    # only pitch and joints matter: the base position does not
    Q0 = Q.copy()
    Q0[:, :2] = 0.0
    assert np.array_equal(detect_contacts(model, Q0, 500.0), det)


def test_detect_contacts_filters_chatter(model, geometry):
    rate = 500.0
    n = 400
    # the right sole hovers at 12 +/- 4 mm (alternating every sample) for 0.4 s in the middle
    z = np.zeros(n)
    z[100:300] = 0.012 + 0.004 * (-1.0) ** np.arange(200)
    J = np.zeros((n, len(model.joint_names)))
    for i in range(n):
        for side, zz in (("left", 0.0), ("right", z[i])):
            a = exo2d.leg_inverse_kinematics(geometry, 0.0, 0.86, 0.0, 0.0, zz)
            for name, v in (("hip", a.hip), ("knee", a.knee), ("ankle", a.ankle)):
                J[i, model.joint_names.index(f"{side}_{name}")] = v
    Q = configurations(model, np.tile([0.0, 0.86, 0.0], (n, 1)), J)
    raw = detect_contacts(model, Q, rate, min_duration_s=0.0, hysteresis_m=0.0)
    assert np.count_nonzero(np.diff(raw[:, 1])) > 100  # chatter without the filters
    det = detect_contacts(model, Q, rate)
    assert np.count_nonzero(np.diff(det[:, 1])) <= 2
    assert det[:, 0].all() and det[:100, 1].all() and det[300:, 1].all()


# -- prepare ------------------------------------------------------------------------------------


def analytic_log(model: cg.RobotModel, rate: float = 500.0, T: float = 2.0):
    """A log with every optional input group, analytic sines: returns df and (Q, QD, QDD)."""
    t = np.arange(0.0, T, 1 / rate)
    nj = len(model.joint_names)
    amp = np.linspace(0.1, 0.3, nj)
    freq = np.linspace(0.5, 2.0, nj)
    enc = [model.joint_names.index(j) for j in LEGS]
    J = np.zeros((t.size, nj))
    JD = np.zeros_like(J)
    JDD = np.zeros_like(J)
    for i in enc:
        w = 2 * np.pi * freq[i]
        J[:, i] = amp[i] * np.sin(w * t) + 0.2
        JD[:, i] = amp[i] * w * np.cos(w * t)
        JDD[:, i] = -amp[i] * w**2 * np.sin(w * t)
    wb = 2 * np.pi * np.array([0.5, 1.0, 0.8])
    ab = np.array([0.1, 0.02, 0.05])
    base = ab * np.sin(wb * t[:, None]) + np.array([0.0, 0.88, 0.05])
    based = ab * wb * np.cos(wb * t[:, None])
    basedd = -ab * wb**2 * np.sin(wb * t[:, None])
    Q = configurations(model, base, J)
    QD = np.concatenate([based, JD], axis=1)
    QDD = np.concatenate([basedd, JDD], axis=1)
    cols = {"time": t, "base.x": base[:, 0], "base.z": base[:, 1], "base.pitch": base[:, 2]}
    for j in LEGS:
        cols[f"q.{j}"] = J[:, model.joint_names.index(j)]
    cols["contact.left"] = np.ones(t.size)
    cols["contact.right"] = (t < 1.0).astype(float)
    cols["phase"] = np.where(t < 1.0, "double", "left")
    return pd.DataFrame(cols), (Q, QD, QDD)


def test_prepare_differentiates_to_the_analytic_states(model):
    df, (Q, QD, QDD) = analytic_log(model)
    sig = prepare(df, model, F20)
    assert sig.sources == {
        "velocities": "differentiated",
        "accelerations": "differentiated",
        "base": "log",
        "contacts": "flags",
        "base_acceleration": "differentiated",
    }
    assert sig.Q.shape == (len(df), model.nq) and sig.QD.shape == sig.QDD.shape == (len(df), model.nv)
    # 20 Hz low-pass on sines of 0.5-2 Hz: gain 1 - (f / fc)^4 / 2 >= 1 - 1e-4 (no lag)
    inner = (sig.flags & RowFlag.EDGE) == 0  # 1/cutoff = 50 ms = 25 rows from each end
    assert np.flatnonzero(~inner).tolist() == [*range(25), *range(len(df) - 25, len(df))]
    assert rel_err(sig.Q[inner], Q[inner]) < 1e-4
    assert rel_err(sig.QD[inner], QD[inner]) < 1e-3
    assert rel_err(sig.QDD[inner], QDD[inner]) < 1e-2
    # edges: odd padding + end-window fits; positions stay good, accelerations do not
    assert rel_err(sig.Q, Q) < 1e-3 and rel_err(sig.QD, QD) < 0.1
    assert np.array_equal(sig.contacts[:, 1], df["contact.right"].to_numpy() == 1)
    assert sig.valid.all() and sig.rate == pytest.approx(500.0)
    # pelvis slides: not logged, at zero
    slides = [model.pin.joints[model.pin.getJointId(j)].idx_q for j in model.joint_names if "pelvis" in j]
    assert not sig.Q[:, slides].any() and not sig.QD[:, slides].any()
    # unfiltered: Savitzky–Golay alone
    raw = prepare(df, model, SignalOptions(cutoff_hz=None))
    assert np.array_equal(raw.Q, Q)
    assert np.count_nonzero(raw.flags & RowFlag.EDGE) == 20  # half a 21-sample window at each end
    assert rel_err(raw.QD, QD) < 1e-4 and rel_err(raw.QDD[inner], QDD[inner]) < 1e-4


def test_prepare_uses_measured_velocities_and_accelerations_as_given(model):
    df, (Q, QD, QDD) = analytic_log(model)
    noise = np.random.default_rng(3).normal(0, 1e-3, (len(df), len(LEGS)))
    for k, j in enumerate(LEGS):
        iv = model.pin.joints[model.pin.getJointId(j)].idx_v
        df[f"qd.{j}"] = QD[:, iv] + noise[:, k]
        df[f"qdd.{j}"] = QDD[:, iv]
    sig = prepare(df, model, F20)
    assert sig.sources["velocities"] == "measured" and sig.sources["accelerations"] == "measured"
    for j in LEGS:
        iv = model.pin.joints[model.pin.getJointId(j)].idx_v
        assert np.array_equal(sig.QD[:, iv], df[f"qd.{j}"].to_numpy())
        assert np.array_equal(sig.QDD[:, iv], df[f"qdd.{j}"].to_numpy())
    filt = prepare(df, model, SignalOptions(filter_measured=True))
    inner = slice(50, -50)
    iv = model.pin.joints[model.pin.getJointId("left_knee")].idx_v
    assert np.abs(filt.QD[inner, iv] - QD[inner, iv]).std() < 0.5 * noise[:, 0].std()
    # velocities without accelerations: qdd is the derivative of the (low-passed) velocities
    df = df.drop(columns=[f"qdd.{j}" for j in LEGS])
    sig = prepare(df, model, F20)
    assert sig.sources["accelerations"] == "differentiated"
    assert rel_err(sig.QDD[inner, 3:], QDD[inner, 3:]) < 2e-2


def test_prepare_reconstructs_the_base_and_contacts_of_a_walk(model):
    df, (t, base, J, C, heights) = walk_log(model)
    sig = prepare(df, model)
    assert sig.sources["base"] == "stance" and sig.sources["contacts"] == "detected"
    assert sig.valid.all()
    # base position: exact kinematics, but contacts guessed and joints filtered -> mm level
    assert np.max(np.abs(sig.Q[:, :3] - base)) < 5e-3
    # with the true flags and no filter the base is exact
    df["contact.left"] = C[:, 0].astype(float)
    df["contact.right"] = C[:, 1].astype(float)
    exact = prepare(df, model, SignalOptions(cutoff_hz=None))
    assert np.max(np.abs(exact.Q[:, :3] - base)) < EXACT
    vel = np.gradient(base, t, axis=0)
    assert np.max(np.abs(exact.QD[5:-5, :3] - vel[5:-5])) < 1e-4


def test_prepare_bridges_short_gaps_and_keeps_every_row(model):
    df, (Q, QD, QDD) = analytic_log(model)
    df.loc[[100, 101], "q.left_knee"] = np.nan
    df.loc[500, "contact.right"] = np.nan
    df.loc[700, "base.x"] = np.nan
    sig = prepare(df, model, F20)
    assert sig.Q.shape[0] == len(df) and np.isfinite(sig.Q).all() and np.isfinite(sig.QDD).all()
    assert np.flatnonzero(~sig.valid).tolist() == [100, 101, 500, 700]
    assert (sig.flags[[100, 101, 500, 700]] & RowFlag.FILLED).all()
    iq = model.pin.joints[model.pin.getJointId("left_knee")].idx_q
    assert abs(sig.Q[100, iq] - Q[100, iq]) < 1e-4
    with pytest.raises(cg.LogError, match="at most 0") as exc:
        prepare(df, model, SignalOptions(max_nan_gap=0))
    assert exc.value.column == "q.left_knee" and exc.value.row == 100


def test_prepare_flags_rows_without_contact(model):
    df, _ = analytic_log(model)
    df.loc[200:209, ["contact.left", "contact.right"]] = 0.0
    sig = prepare(df, model)
    assert np.flatnonzero(~sig.valid).tolist() == list(range(200, 210))
    assert (sig.flags[200:210] & RowFlag.NO_CONTACT).all()
    assert any("without contact" in n for n in sig.notes)


def test_prepare_errors_are_log_errors(model):
    df, _ = analytic_log(model)
    with pytest.raises(cg.LogError) as exc:
        prepare(df.drop(columns=["q.right_hip"]), model)
    assert exc.value.column == "q.right_hip"
    bad = df.copy()
    bad["q.left_hip"] = np.degrees(bad["q.left_hip"]) * 10
    with pytest.raises(cg.LogError, match="degrees") as exc:
        prepare(bad, model)
    assert exc.value.column == "q.left_hip"
    with pytest.raises(cg.LogError, match="at least 6") as exc:
        prepare(df.iloc[:4], model)
    with pytest.raises(cg.LogError, match="no contact in any row"):
        prepare(df.drop(columns=["base.x", "base.z"]).assign(**{"contact.left": 0.0, "contact.right": 0.0}), model)
    from castigliano.io import validate_log

    info = validate_log(df, model)
    with pytest.raises(cg.InputError, match="info"):
        prepare(df.iloc[:100], model, info=info)


@pytest.mark.parametrize(
    ("kw", "param"),
    [
        ({"cutoff_hz": 0.0}, "options.cutoff_hz"),
        ({"filter_order": 0}, "options.filter_order"),
        ({"sg_window_s": -1.0}, "options.sg_window_s"),
        ({"sg_polyorder": 1}, "options.sg_polyorder"),
        ({"max_nan_gap": -1}, "options.max_nan_gap"),
        ({"contact_threshold_m": float("nan")}, "options.contact_threshold_m"),
    ],
)
def test_signal_options_are_checked(kw, param):
    with pytest.raises(cg.InputError) as exc:
        SignalOptions(**kw)
    assert exc.value.parameter == param


def test_prepare_low_rate_disables_the_filter_with_a_note(model):
    df, (Q, _, _) = analytic_log(model, rate=10.0, T=4.0)
    sig = prepare(df, model)
    assert any("Nyquist" in n for n in sig.notes)
    assert np.array_equal(sig.Q, Q)


def test_prepare_spatial_base_velocities_follow_pinocchio(tmp_path):
    """Free-flyer v = (R^T p', w_body): check against pin.difference of the exact poses."""
    from biped import write_biped

    model = cg.load_model(write_biped(tmp_path))
    rate = 1000.0
    t = np.arange(0.0, 1.0, 1 / rate)
    pos = np.stack([0.2 * np.sin(t), 0.1 * t, 0.9 + 0.02 * np.cos(3 * t)], axis=1)
    yaw, pitch, roll = 0.8 * np.sin(2 * t), 0.1 * np.sin(3 * t), 0.05 * t
    quat = np.array([pin.Quaternion(pin.rpy.rpyToMatrix(r, p, y)).coeffs() for r, p, y in zip(roll, pitch, yaw)])
    exact = configurations(model, np.concatenate([pos, quat], axis=1), np.zeros((t.size, len(model.joint_names))))
    quat[::7] *= -1.0  # sign flips must not matter
    cols = {"time": t}
    for c, v in zip(("x", "y", "z", "qx", "qy", "qz", "qw"), np.concatenate([pos, quat], axis=1).T):
        cols[f"base.{c}"] = v
    for j in model.joint_names:
        cols[f"q.{j}"] = np.zeros(t.size)
    sig = prepare(pd.DataFrame(cols), model, SignalOptions(cutoff_hz=None))
    assert sig.sources["base"] == "log"
    qs = exact
    h = 1 / rate
    inner = range(30, t.size - 30)
    v_fd = np.array([pin.difference(model.pin, qs[i - 1], qs[i + 1])[:6] / (2 * h) for i in inner])
    assert rel_err(sig.QD[30:-30, :6], v_fd) < 1e-5
    a_fd = np.gradient(v_fd, h, axis=0)[2:-2]
    assert rel_err(sig.QDD[32:-32, :6], a_fd) < 1e-3
    assert np.allclose(np.linalg.norm(sig.Q[:, 3:7], axis=1), 1.0)
    assert np.max(np.abs(np.abs(np.einsum("ij,ij->i", sig.Q[:, 3:7], exact[:, 3:7])) - 1.0)) < 1e-12


# -- derivative choices: spline and Kalman smoothers ----------------------------------------------

SMOOTHERS = ["spline", "kalman"]


def _smoother(name):
    from castigliano.signals import kalman_derivatives, spline_derivatives

    return {"spline": spline_derivatives, "kalman": kalman_derivatives}[name]


@pytest.mark.parametrize("name", SMOOTHERS)
def test_smoothers_are_exact_on_polynomials_inside(name):
    """Cubic smoothing spline: exact on degree <= 3 away from the natural ends (g'' = 0 there);
    white-jerk RTS smoother (a discrete quintic smoothing spline, exact 3-sample start): exact on
    quadratics everywhere and on degree <= 5 inside. "Inside": 1 s from the ends. The end
    correction decays like exp(-sigma t), sigma the slowest pole of the equivalent filter:
    1 / (1 + (s/wc)^4) has sigma = wc / sqrt(2), 1 / (1 + (s/wc)^6) sigma = wc / 2, wc = 2 pi 6 Hz:
    exp(-27) and exp(-19) = 6e-9 after 1 s. Tolerances: that and round-off (relative 1e-9..1e-6)."""
    rate = 1000.0
    t = np.arange(4000) / rate
    deg = 3 if name == "spline" else 5
    y = np.stack([1.0 + 0.5 * t - 0.7 * t**2 + 0.2 * t**3, (t - 1.2) ** deg], axis=1)
    dy = np.stack([0.5 - 1.4 * t + 0.6 * t**2, deg * (t - 1.2) ** (deg - 1)], axis=1)
    ddy = np.stack([-1.4 + 1.2 * t, deg * (deg - 1) * (t - 1.2) ** (deg - 2)], axis=1)
    p, v, a = _smoother(name)(y, rate, 6.0)
    assert p.shape == v.shape == a.shape == y.shape
    inner = slice(1000, -1000)
    assert rel_err(p[inner], y[inner]) < 1e-9
    assert rel_err(v[inner], dy[inner]) < 1e-7
    assert rel_err(a[inner], ddy[inner]) < 1e-6
    if name == "kalman":  # a quadratic: exact to the very ends
        q = 0.3 - 2.0 * t + 4.0 * t**2
        p, v, a = _smoother(name)(q, rate, 6.0)
        assert p.shape == q.shape
        assert rel_err(p, q) < 1e-12 and rel_err(v, -2.0 + 8.0 * t) < 1e-10 and rel_err(a, np.full_like(t, 8.0)) < 1e-8


@pytest.mark.parametrize("name", SMOOTHERS)
def test_smoothers_on_a_slow_sine_and_their_cutoff_rule(name):
    """A 1 Hz sine with a 6 Hz cutoff: gain 1 - (1/6)^4 (spline) or 1 - (1/6)^6 (Kalman) on the
    positions, so 8e-4 / 2e-5 relative on all three outputs inside; the rule puts gain 1/2 at the
    cutoff (10 periods of a 6 Hz sine, measured inside to 1e-3)."""
    rate, f = 1000.0, 1.0
    t = np.arange(4000) / rate
    w = 2 * np.pi * f
    p, v, a = _smoother(name)(np.sin(w * t), rate, 6.0)
    inner = slice(1000, -1000)
    tol = 1e-3 if name == "spline" else 5e-5
    assert rel_err(p[inner], np.sin(w * t[inner])) < tol
    assert rel_err(v[inner], w * np.cos(w * t[inner])) < tol
    assert rel_err(a[inner], -(w**2) * np.sin(w * t[inner])) < tol
    s = np.sin(2 * np.pi * 6.0 * t)
    g = _smoother(name)(s, rate, 6.0)[0]
    assert np.std(g[inner]) / np.std(s[inner]) == pytest.approx(0.5, abs=1e-3)


def test_smoother_parameters_equivalent_to_the_cutoff():
    from castigliano.signals import kalman_derivatives, kalman_jerk_psd, spline_derivatives, spline_lambda

    rng = np.random.default_rng(0)
    x = np.cumsum(rng.normal(size=(800, 2)), axis=0) * 1e-3
    lam = spline_lambda(500.0, 5.0)
    assert lam == pytest.approx(500.0 / (2 * np.pi * 5.0) ** 4)
    for a, b in zip(spline_derivatives(x, 500.0, 5.0), spline_derivatives(x, 500.0, None, lam=lam)):
        assert np.allclose(a, b, rtol=0, atol=1e-12 * np.abs(a).max())
    q = kalman_jerk_psd(500.0, 5.0, 1e-4)
    for a, b in zip(kalman_derivatives(x, 500.0, 5.0), kalman_derivatives(x, 500.0, None, noise=1e-4, jerk_psd=q)):
        assert np.allclose(a, b, rtol=0, atol=1e-9 * np.abs(a).max())
    # the cutoff rule: the result does not depend on the measurement noise
    p1 = kalman_derivatives(x, 500.0, 5.0, noise=1e-5)[2]
    p2 = kalman_derivatives(x, 500.0, 5.0, noise=1e-2)[2]
    assert np.allclose(p1, p2, rtol=0, atol=1e-9 * np.abs(p1).max())


def test_derivative_option_dispatch_and_refusals():
    from castigliano.errors import InputError
    from castigliano.signals import derivatives, kalman_derivatives

    t = np.arange(400) / 200.0
    x = np.sin(t)
    assert np.array_equal(
        differentiate(x, 200.0, 2, method="kalman", options=SignalOptions(cutoff_hz=5.0)),
        kalman_derivatives(x, 200.0, 5.0)[2],
    )
    sg = derivatives(x, 200.0, SignalOptions(cutoff_hz=5.0))
    assert np.array_equal(sg[1], differentiate(lowpass(x, 200.0, 5.0), 200.0, 1))
    for kw in (
        {"derivative": "butterworth"},
        {"derivative": 1},
        {"derivative": "spline", "cutoff_hz": None},
        {"derivative": "kalman", "cutoff_hz": None},
        {"spline_lambda": -1.0},
        {"spline_lambda": float("nan")},
        {"kalman_noise": 0.0},
        {"kalman_jerk_psd": -2.0},
    ):
        with pytest.raises(InputError, match=r"options\."):
            SignalOptions(**kw)
    SignalOptions(derivative="spline", cutoff_hz=None, spline_lambda=1e-3)  # explicit smoothing: fine
    with pytest.raises(InputError, match="method"):
        differentiate(x, 200.0, 1, method="gcv")
    with pytest.raises(InputError, match="too few"):
        kalman_derivatives(x[:3], 200.0)
    with pytest.raises(InputError, match="NaN"):
        _smoother("spline")(np.array([0.0, 1, np.nan, 2, 3, 4]), 200.0)
    with pytest.raises(InputError, match="cutoff"):
        _smoother("kalman")(x, 200.0, -1.0)


def test_kalman_smoother_is_fast_on_long_logs():
    """An hour of 1 kHz data in a column: well under a minute (measured ~1 s)."""
    import time

    from castigliano.signals import kalman_derivatives

    x = np.random.default_rng(1).normal(size=(600_000, 1))
    kalman_derivatives(x[:100], 1000.0)  # numba compile / cache load
    t0 = time.perf_counter()
    kalman_derivatives(x, 1000.0)
    assert (time.perf_counter() - t0) * 6 < 30.0


@pytest.mark.parametrize("name", SMOOTHERS)
def test_prepare_with_a_smoother_differentiates_to_the_analytic_states(model, name):
    df, (Q, QD, QDD) = analytic_log(model)
    sig = prepare(df, model, SignalOptions(derivative=name, cutoff_hz=20.0))
    inner = (sig.flags & RowFlag.EDGE) == 0
    assert np.count_nonzero(~inner) == 50  # 1/cutoff = 25 rows at 500 Hz from each end
    assert rel_err(sig.Q[inner], Q[inner]) < 1e-4
    assert rel_err(sig.QD[inner], QD[inner]) < 1e-3
    assert rel_err(sig.QDD[inner], QDD[inner]) < 1e-2


@pytest.mark.parametrize("name", ["savgol", *SMOOTHERS])
@pytest.mark.parametrize("filter_measured", [False, True])
def test_prepare_passes_exact_measured_derivatives_through(model, name, filter_measured):
    """qd.* and qdd.* in the log are used as given, whatever the derivative filter (and, with
    filter_measured, smoothed by it: still exact here on these slow sines, to 1e-2)."""
    df, (Q, QD, QDD) = analytic_log(model)
    for j in LEGS:
        iv = model.pin.joints[model.pin.getJointId(j)].idx_v
        df[f"qd.{j}"] = QD[:, iv]
        df[f"qdd.{j}"] = QDD[:, iv]
    sig = prepare(df, model, SignalOptions(derivative=name, cutoff_hz=20.0, filter_measured=filter_measured))
    assert sig.sources["velocities"] == "measured" and sig.sources["accelerations"] == "measured"
    for j in LEGS:
        iv = model.pin.joints[model.pin.getJointId(j)].idx_v
        if filter_measured:
            inner = slice(50, -50)
            assert rel_err(sig.QDD[inner, iv], QDD[inner, iv]) < 1e-2
        else:
            assert np.array_equal(sig.QD[:, iv], QD[:, iv])
            assert np.array_equal(sig.QDD[:, iv], QDD[:, iv])


def test_filters_command_runs_on_a_tiny_log(model, tmp_path, capsys):
    """python -m castigliano.bench.filters on a synthetic 'bench' log: the analytic motion with its
    own truth columns and wrenches (whatever they are: the table is only checked for shape)."""
    from castigliano.bench import filters

    df, (Q, QD, QDD) = analytic_log(model)
    df = df.drop(columns=["base.x", "base.z"], errors="ignore")
    df["true.base.x"], df["true.base.z"], df["true.base.pitch"] = Q[:, 0], Q[:, 1], Q[:, 2]
    for j in model.joint_names:
        df[f"true.q.{j}"] = Q[:, model.pin.joints[model.pin.getJointId(j)].idx_q]
    for c in model.contact_names:
        df[f"true.{c}.Fz"] = model.weight / len(model.contact_names)
    path = tmp_path / "tiny.parquet"
    df.to_parquet(path)
    out = tmp_path / "table.md"
    assert filters.main([str(path), "--quick", "--stride", "10", "-o", str(out)]) == 0
    text = out.read_text()
    rows = [r for r in text.splitlines() if r.startswith("| tiny |")]
    assert len(rows) == 2 * len(filters.candidates(quick=True))  # two base variants
    assert "kalman 6 Hz" in text and "spline 6 Hz" in text and "savgol 6 Hz, SG 0.04 s" in text
    assert "nan" not in text


@pytest.mark.parametrize("name", ["savgol", *SMOOTHERS])
def test_spatial_base_with_each_derivative(name):
    """A rotation about y (0.5 Hz) with a translation along x: body angular velocity and
    acceleration and the body-frame linear velocity against the analytic ones, inside."""
    from castigliano.signals import _spatial_base

    rate = 500.0
    t = np.arange(1000) / rate
    ang, dang, ddang = 0.3 * np.sin(np.pi * t), 0.3 * np.pi * np.cos(np.pi * t), -0.3 * np.pi**2 * np.sin(np.pi * t)
    quat = np.stack([0 * t, np.sin(ang / 2), 0 * t, np.cos(ang / 2)], axis=1)
    pos = np.stack([0.1 * t**2, 0 * t, 0.9 + 0 * t], axis=1)
    q, v, a = _spatial_base(pos, quat, SignalOptions(derivative=name, cutoff_hz=20.0), rate)
    m = slice(100, -100)
    assert np.abs(v[m, 4] - dang[m]).max() < 1e-5 and np.abs(a[m, 4] - ddang[m]).max() < 1e-4
    assert np.abs(v[m, 0] - np.cos(ang[m]) * 0.2 * t[m]).max() < 1e-6
    assert np.abs(v[m, 2] - np.sin(ang[m]) * 0.2 * t[m]).max() < 1e-6
