"""SEA self-calibration (docs/calibration.md): corrected laws, the regression, offline and online fits."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
import tomllib
from hypothesis import given, settings
from hypothesis import strategies as st

import castigliano as cg
from castigliano import calibration as K
from castigliano.laws import CubicLaw, LinearLaw, TabulatedLaw
from tolerances import FD, SOLVER, rel_err

# -- corrected laws: g(a) = s f(a - d), exactly -------------------------------------------------

LAWS = [
    CubicLaw(0.0, 450.0, 0.0, 15000.0, (-0.3, 0.3)),
    CubicLaw(2.0, 300.0, 800.0, 9000.0, (-0.2, 0.25)),
    LinearLaw(8.0e4, 12.0),
    TabulatedLaw([-0.2, -0.05, 0.0, 0.1, 0.3], [-90.0, -20.0, 0.0, 45.0, 160.0]),
]


@settings(max_examples=60, deadline=None)
@given(
    law=st.sampled_from(LAWS),
    d=st.floats(-0.05, 0.05),
    s=st.floats(0.5, 2.0),
    u=st.lists(st.floats(-0.25, 0.25), min_size=1, max_size=8),
)
def test_corrected_law_is_the_shifted_scaled_law(law, d, s, u) -> None:  # type: ignore[no-untyped-def]
    g = K.corrected_law(law, d, s)
    assert type(g) is type(law)
    a = np.asarray(u) + d  # points of g's domain (inside the shifted range, and beyond it linearly)
    want = s * law.load(a - d)
    scale = max(float(np.max(np.abs(want))), s * float(np.max(np.abs(law.load(np.array([-0.25, 0.25]))))))
    # round-off of the binomial expansion and of the piecewise tables: SOLVER relative to the loads
    assert np.max(np.abs(g.load(a) - want)) <= SOLVER * scale
    assert np.max(np.abs(g.stiffness(a) - s * law.stiffness(a - d))) <= SOLVER * s * float(np.max(law.stiffness(a - d)))
    lo, hi = law.deflection_range
    assert g.deflection_range == pytest.approx((lo + d, hi + d))


def test_corrected_law_refuses_a_non_positive_scale() -> None:
    with pytest.raises(cg.InputError):
        K.corrected_law(LAWS[0], 0.0, 0.0)


# -- the regression's Jacobian ----------------------------------------------------------------


@pytest.mark.parametrize("e", [0, 2, 6])  # left_hip, left_ankle (cubic), left_pelvis_x (linear)
def test_regression_jacobian_matches_finite_differences(model, e) -> None:  # type: ignore[no-untyped-def]
    rng = np.random.default_rng(e)
    a = rng.uniform(-0.1, 0.1, 50) * (0.01 if model.elements[e].kind == "translational" else 1.0)
    tau = rng.normal(0.0, 10.0, 50)
    p = np.array([0.013, 1.07]) * (np.array([0.01, 1.0]) if model.elements[e].kind == "translational" else 1.0)
    _, J = K.residual_and_jacobian(model, e, p, a, tau)
    num = np.empty_like(J)
    for k, h in enumerate((1e-6 * max(abs(p[0]), 1e-3), 1e-6)):
        dp = np.zeros(2)
        dp[k] = h
        rp = K.residual_and_jacobian(model, e, p + dp, a, tau)[0]
        rm = K.residual_and_jacobian(model, e, p - dp, a, tau)[0]
        num[:, k] = (rp - rm) / (2 * h)
    assert rel_err(J, num) <= FD


# -- synthetic data with known (d, s) ---------------------------------------------------------


def synthetic_data(model: cg.RobotModel, truth: dict[str, tuple[float, float]], seed: int = 0, noise: float = 0.05):
    """Determinate samples in two load clusters (stance and swing) per SEA, at 1 kHz: true loads
    ``tau = s f(a - d)`` from the model's laws, low-pass-like (correlated) noise on the loads."""
    rng = np.random.default_rng(seed)
    joints = tuple(truth)
    idx = np.array([model.element_names.index(j) for j in joints])
    S, rate = 12000, 1000.0
    t = np.arange(S) / rate
    phase = (t // 3.0).astype(int) % 3  # 0: stance, 1: double stance (not determinate), 2: swing
    a = np.empty((S, len(joints)))
    tau = np.empty_like(a)
    for i, (j, e) in enumerate(zip(joints, idx)):
        d, s = truth[j]
        base = np.where(phase == 0, 0.08, np.where(phase == 2, -0.01, 0.03))
        a[:, i] = base + 0.01 * np.sin(2 * np.pi * 0.7 * t + i)
        white = rng.normal(0.0, 1.0, S + 200)
        colored = np.convolve(white, np.ones(80) / np.sqrt(80), mode="same")[100 : 100 + S]
        tau[:, i] = s * model.elements[e].law.load(a[:, i] - d) + noise * colored
    contacts = np.column_stack([phase != 2, phase != 0])
    det = phase != 1
    usable = (det & K.guard_mask(t, contacts, K.GUARD_S))[:, None] & np.ones(len(joints), bool)
    return K.CalibrationData(
        joints=joints, element_index=idx, time=t, load=tau, deflection=a, determinate=det, contacts=contacts,
        usable=usable, mass_sensitivity=None, rate=rate, cutoff_hz=6.0,
    )  # fmt: skip


TRUTH = {"left_hip": (0.02, 0.87), "left_knee": (-0.015, 1.15), "right_ankle": (0.0, 1.0)}


def test_offline_fit_recovers_known_offsets_and_scales(model) -> None:  # type: ignore[no-untyped-def]
    res = K.calibrate(synthetic_data(model, TRUTH), model)
    for j, (d, s) in TRUTH.items():
        c = res[j]
        assert c.observable
        # within 4 std, and the std itself small (the data pin both down)
        assert abs(c.offset - d) <= 4 * c.offset_std and c.offset_std < 1e-3
        assert abs(c.scale - s) <= 4 * c.scale_std and c.scale_std < 5e-3


def test_online_filter_recovers_them_and_freezes_outside_determinate_samples(model) -> None:  # type: ignore[no-untyped-def]
    data = synthetic_data(model, TRUTH, seed=1)
    sc = K.SelfCalibration(model, rate=data.rate, joints=data.joints)
    tr = sc.run(data)
    for i, (d, s) in enumerate(TRUTH.values()):
        assert abs(tr.offset[-1, i] - d) <= max(4 * tr.offset_std[-1, i], 2e-4)
        assert abs(tr.scale[-1, i] - s) <= max(4 * tr.scale_std[-1, i], 2e-3)
    # frozen in the non-determinate phase (and its guard): no update there
    frozen = ~data.determinate
    frozen[:-1] &= frozen[1:]
    rows = np.flatnonzero(frozen[1:]) + 1
    assert np.all(tr.updates[rows] == tr.updates[rows - 1])
    assert np.all(tr.offset[rows] == tr.offset[rows - 1])


def test_guard_mask_drops_samples_near_contact_changes() -> None:
    t = np.arange(1000) / 1000.0
    c = np.zeros((1000, 2), bool)
    c[:, 0] = True
    c[500:, 1] = True
    keep = K.guard_mask(t, c, 0.05)
    assert keep[:450].all() and keep[551:].all() and not keep[451:550].any()


# -- model files --------------------------------------------------------------------------------


def test_written_model_file_loads_with_the_corrected_laws(model, tmp_path) -> None:  # type: ignore[no-untyped-def]
    laws = {"left_knee": K.corrected_law(model.elements[1].law, 0.02, 1.15)}
    p = K.write_model_file(model, laws, tmp_path / "sub" / "m.toml", header="test\nheader")
    m2 = cg.load_model(p)
    a = np.linspace(-0.2, 0.2, 9)
    assert rel_err(m2.elements[1].law.load(a), 1.15 * model.elements[1].law.load(a - 0.02)) <= SOLVER
    assert rel_err(m2.elements[0].law.load(a), model.elements[0].law.load(a)) <= SOLVER
    assert m2.total_mass == pytest.approx(model.total_mass, rel=1e-12)
    spec = tomllib.loads(p.read_text())
    assert spec["exo2d"] == model.spec["exo2d"] and spec["contact"] == model.spec["contact"]


def test_written_model_file_keeps_its_urdf_path_valid(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from biped import write_biped

    src = write_biped(tmp_path / "robot")
    m = cg.load_model(src)
    e = m.elements[0]
    out = K.write_model_file(m, {e.joint: K.corrected_law(e.law, 0.01, 0.9)}, tmp_path / "elsewhere" / "cal.toml")
    m2 = cg.load_model(out)
    assert m2.nv == m.nv and m2.total_mass == pytest.approx(m.total_mass)


# -- the pipeline and the CLI on a short log --------------------------------------------------


@pytest.fixture(scope="module")
def stance_log(model):  # type: ignore[no-untyped-def]
    """A short exo2d log whose contact flags alternate left / both / right while the pelvis sways,
    with motor columns ``q + f^-1(tau_dyn)`` from the true (model) laws: a calibration of the model
    itself must find (0, 1), and of a deliberately wrong model its error."""
    from conftest import stance_q

    rate, S = 500.0, 3000
    t = np.arange(S) / rate
    rows = []
    for ti in t:
        q = stance_q(model, (0.1 + 0.04 * np.sin(2 * np.pi * 0.4 * ti), 0.88 + 0.02 * np.sin(2 * np.pi * 0.3 * ti),
                             0.05 * np.sin(2 * np.pi * 0.5 * ti)), 0.0, 0.2)  # fmt: skip
        rows.append(q)
    Q = np.array(rows)
    phase = (t // 1.0).astype(int) % 3
    log = pd.DataFrame({"time": t, "base.pitch": Q[:, 2]})
    for j in model.joint_names:
        jid = model.pin.getJointId(j)
        if any(e.joint == j and not e.encoder for e in model.elements):
            continue
        log[f"q.{j}"] = Q[:, model.pin.joints[jid].idx_q]
    log["contact.left"] = (phase != 2).astype(float)
    log["contact.right"] = (phase != 0).astype(float)
    from castigliano.measurement import loss_load
    from castigliano.pipeline import estimate_log

    run = estimate_log(log, model, ("energy",))
    # the springs carry the joint load less the bearing's losses the model declares (F2)
    losses = loss_load(model, None, run.signals.QD[:, model.n_base + model.element_indices])
    for k, e in enumerate(model.elements):
        if e.encoder:
            tau = run.table[f"energy.tau.{e.joint}"].to_numpy() - losses[:, k]
            a = e.law.deflection(np.nan_to_num(tau))
            log[f"motor.{e.joint}"] = log[f"q.{e.joint}"] + a
    return log


def test_calibrating_the_true_model_finds_nothing_to_correct(model, stance_log) -> None:  # type: ignore[no-untyped-def]
    res = K.calibrate(K.calibration_data(stance_log, model, mass=False), model)
    for c in res.elements:
        if c.observable:
            assert abs(c.offset) <= max(4 * c.offset_std, 1e-4), c
            assert abs(c.scale - 1) <= max(4 * c.scale_std, 1e-3), c


def test_cli_round_trip(model, stance_log, tmp_path) -> None:  # type: ignore[no-untyped-def]
    from typer.testing import CliRunner

    from castigliano.cli import app

    wrong = K.write_model_file(model, {"right_knee": K.corrected_law(model.elements[4].law, 0.02, 1.15)},
                               tmp_path / "wrong.toml")  # fmt: skip
    log = tmp_path / "log.parquet"
    stance_log.to_parquet(log)
    out = tmp_path / "cal" / "fixed.toml"
    r = CliRunner().invoke(app, ["calibrate", str(log), "--model", str(wrong), "-o", str(out), "--online"])
    assert r.exit_code == 0, r.output
    assert "right_knee" in r.output and "wrote" in r.output
    fixed = cg.load_model(out)
    res = K.calibrate(K.calibration_data(stance_log, fixed, mass=False), fixed)
    c = res["right_knee"]
    assert abs(c.offset) <= 2e-3 and abs(c.scale - 1.0) <= 0.015  # the error is gone (to 10 % of it)


def test_cli_refuses_a_non_toml_output(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from typer.testing import CliRunner

    from castigliano.cli import app

    r = CliRunner().invoke(app, ["calibrate", "x.parquet", "-o", str(tmp_path / "out.csv")])
    assert r.exit_code != 0


# -- the bench (slow) -------------------------------------------------------------------------


@pytest.mark.slow
def test_bench_recovers_a_wrong_offset_and_stiffness(model, tmp_path) -> None:  # type: ignore[no-untyped-def]
    """step_prestress: both legs go through single stance; 0.02 rad and 15 % errors on a hip, a
    knee and an ankle are recovered to 10 % of the error, offline and online."""
    from castigliano.demo import simulate_scenario

    log = simulate_scenario(model, "step_prestress", duration=12.0, rate=1000.0, noise=1.0, seed=3).log
    err = {"left_hip": (0.02, 1.15), "right_knee": (-0.02, 1.15), "left_ankle": (0.02, 0.85)}
    laws = {e.joint: e.law for e in model.elements}
    wrong = cg.load_model(
        K.write_model_file(model, {j: K.corrected_law(laws[j], d, s) for j, (d, s) in err.items()}, tmp_path / "w.toml")
    )
    data = K.calibration_data(log, wrong)
    res = K.calibrate(data, wrong)
    tr = K.SelfCalibration(wrong, rate=data.rate, joints=data.joints).run(data)
    for i, c in enumerate(res.elements):
        d, s = err.get(c.joint, (0.0, 1.0))
        for off, sc in ((c.offset, c.scale), (tr.offset[-1, i], tr.scale[-1, i])):
            assert abs(off + d) <= 0.002, c  # the corrected law's offset error (10 % of 0.02 rad)
            assert abs(sc * s - 1.0) <= 0.015, c  # and its scale error (10 % of 15 %)
