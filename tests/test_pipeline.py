"""The log → estimate pipeline and the `castigliano estimate` command on hand-written logs."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

import castigliano as cg
from castigliano import exo2d
from castigliano.cli import app
from castigliano.io import read_log
from castigliano.pipeline import chain_starts, estimate_log, parse_methods
from castigliano.signals import prepare
from conftest import stance_q
from tolerances import SOLVER, rel_err

SEA = ("left_hip", "left_knee", "left_ankle", "right_hip", "right_knee", "right_ankle")


def handwritten_csv(model: cg.RobotModel, path, rows: int = 120, rate: float = 100.0) -> np.ndarray:  # type: ignore[no-untyped-def]
    """A static step stance written the way a user would: time, six joint angles, IMU pitch."""
    q = stance_q(model, (0.05, 0.88, 0.03), -0.15, 0.15)
    lines = ["time," + ",".join(f"q.{j}" for j in SEA) + ",base.pitch"]
    for i in range(rows):
        vals = [q[3 + model.joint_index(j)] for j in SEA] + [q[2]]
        lines.append(f"{i / rate:.4f}," + ",".join(f"{v:.12f}" for v in vals))
    path.write_text("\n".join(lines) + "\n")
    return q


def test_cli_estimate_on_a_handwritten_csv(model: cg.RobotModel, tmp_path) -> None:  # type: ignore[no-untyped-def]
    log = tmp_path / "mylog.csv"
    q = handwritten_csv(model, log)
    out = tmp_path / "est.csv"
    res = CliRunner().invoke(app, ["estimate", str(log), "--model", "exo2d", "-o", str(out), "--method", "all"])
    assert res.exit_code == 0, res.output
    est = read_log(out)
    assert len(est) == 120 and np.all(np.diff(est["time"]) > 0)  # one row per input row, in order
    assert est["energy.ok"].all() and est["pinv.ok"].all()
    # static pose: the weight balances, and the split equals the direct estimate at that pose
    fz = est["energy.left.Fz"] + est["energy.right.Fz"]
    assert rel_err(fz.to_numpy(), np.full(len(est), model.weight)) < 1e-6  # 12-digit angles in the CSV
    # the direct estimate at that pose, with the unencoded pelvis slides at their own deflections
    # (q_e = -a_e, iterated here by hand: the pipeline's odometry fixed point must agree)
    z = np.zeros(model.nv)
    ests = cg.EnergyEstimator(model)
    slides = [
        (i, model.pin.joints[model.pin.getJointId(e.joint)].idx_q)
        for i, e in enumerate(model.elements)
        if not e.encoder
    ]
    qq = q.copy()
    for _ in range(8):
        direct = ests.estimate(qq, z, z)
        for i, iq in slides:
            qq[iq] = -direct.deflection[i]
    assert est["signal_flags"].iloc[60] == 0
    assert abs(est["energy.left.Fz"].iloc[60] - direct.component("left", "Fz")) < 1e-6 * model.weight
    assert abs(est["energy.tau.left_knee"].iloc[60] - direct.torque("left_knee")) < 1e-6 * model.weight


def weight_shift_log(model: cg.RobotModel, n: int = 400, rate: float = 200.0) -> pd.DataFrame:
    g = exo2d.geometry(model.spec["exo2d"])
    t = np.arange(n) / rate
    px = 0.03 + 0.05 * np.sin(2 * np.pi * 0.5 * t)
    pz = np.full(n, 0.88)
    pitch = np.full(n, 0.02)
    ang = exo2d.stance_trajectory(g, t, px, pz, pitch, -0.15, 0.15)
    cols = {"time": t, **{f"q.{j}": ang[j] for j in SEA}, "base.pitch": pitch, "base.x": px, "base.z": pz}
    cols["meas.left.Fz"] = np.full(n, 0.5 * model.weight)
    cols["phase"] = np.array(["double"] * n, dtype=object)
    return pd.DataFrame(cols)


def test_pipeline_lays_out_the_batch_estimate(model: cg.RobotModel) -> None:
    log = weight_shift_log(model)
    run = estimate_log(log, model, "all")
    sig = prepare(log, model)
    # solved as the pipeline does, in warm-start chains aligned on the log's rows (the exact geometry's
    # converged answer depends on its start at ~1e-8 relative: a reference in one chain is that far off)
    chains = chain_starts(np.arange(len(log)), sig.rate)
    ref = cg.EnergyEstimator(model).estimate_batch(sig.Q, sig.QD, sig.QDD, contacts=sig.contacts, chains=chains)
    t = run.table
    assert list(t["time"]) == list(log["time"])
    assert rel_err(t["energy.right.Fx"].to_numpy(), ref.component("right", "Fx")) < SOLVER
    assert rel_err(t["energy.tau.right_knee"].to_numpy(), ref.torque("right_knee")) < SOLVER
    assert rel_err(t["energy.energy"].to_numpy(), ref.energy) < SOLVER
    assert "meas.left.Fz" in t and "phase" in t and "pinv.left.Fz" in t and "energy.defl.left_hip" in t
    assert "pinv.defl.left_hip" not in t  # the pseudo-inverse has no constitutive law


def test_rows_that_cannot_be_estimated_keep_their_place(model: cg.RobotModel) -> None:
    log = weight_shift_log(model)
    log.loc[100, "q.left_knee"] = np.nan  # a one-sample dropout: bridged, flagged, not estimated
    run = estimate_log(log, model, "energy")
    t = run.table
    assert len(t) == len(log)
    assert np.isnan(t.loc[100, "energy.left.Fz"]) and not t.loc[100, "energy.ok"]
    assert t.loc[100, "energy.status"] & cg.Status.BAD_INPUT
    assert t["energy.ok"].sum() == len(log) - 1
    assert any("could not be estimated" in n for n in run.notes)


def test_method_names() -> None:
    assert parse_methods("all") == ("energy", "pinv")
    assert parse_methods("pinv,energy") == ("pinv", "energy")
    with pytest.raises(cg.InputError, match="unknown method"):
        parse_methods("lsq")


def test_cli_estimate_reports_a_bad_log_cleanly(model: cg.RobotModel, tmp_path) -> None:  # type: ignore[no-untyped-def]
    log = tmp_path / "bad.csv"
    handwritten_csv(model, log)
    text = log.read_text().replace("q.left_knee", "q.left_kne")
    log.write_text(text)
    import subprocess
    import sys

    proc = subprocess.run(
        [
            sys.executable,
            "-c",
            "from castigliano.cli import main; main()",
            "estimate",
            str(log),
            "-o",
            str(tmp_path / "e.csv"),
        ],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 2, proc.stderr
    assert "q.left_knee" in proc.stderr and "Traceback" not in proc.stderr


def test_schema_errors_name_the_file(model: cg.RobotModel, tmp_path) -> None:  # type: ignore[no-untyped-def]
    log = tmp_path / "mylog.csv"
    handwritten_csv(model, log)
    log.write_text(log.read_text().replace("q.left_knee", "q.left_kne"))
    res = CliRunner().invoke(app, ["estimate", str(log), "-o", str(tmp_path / "e.csv")])
    assert isinstance(res.exception, cg.LogError)
    assert res.exception.path == str(log) and "mylog.csv" in str(res.exception)


def test_time_in_milliseconds_is_refused(model: cg.RobotModel, tmp_path) -> None:  # type: ignore[no-untyped-def]
    log = tmp_path / "ms.csv"
    handwritten_csv(model, log, rate=0.1)  # time steps of 10 "s": a log written in milliseconds
    with pytest.raises(cg.LogError, match="milliseconds"):
        estimate_log(read_log(log), model)


def test_reference_cops_follow_the_estimate_convention(model: cg.RobotModel) -> None:
    """Feed the energy estimate back as the 'measured' wrench: its CoP must equal the estimate's."""
    log = weight_shift_log(model).drop(columns=["meas.left.Fz"])
    first = estimate_log(log, model, "energy").table
    for c in model.contact_names:
        for comp in model.wrench_components:
            log[f"meas.{c}.{comp}"] = first[f"energy.{c}.{comp}"]
    t = estimate_log(log, model, "energy").table
    for c in model.contact_names:
        assert rel_err(t[f"meas.{c}.cop_x"].to_numpy(), t[f"energy.{c}.cop_x"].to_numpy()) < SOLVER


def test_the_summary_counts_rows_per_flag(model: cg.RobotModel) -> None:
    log = weight_shift_log(model)
    run = estimate_log(log, model, ["energy"])
    t = run.table
    t.loc[3, "energy.status"] |= int(cg.Status.TENSILE_CONTACT)  # as if one row pulled on the ground
    t.loc[3, "energy.ok"] = False
    text = run.summary()
    assert "errors: TENSILE_CONTACT 1" in text and "1 not ok" in text


def test_estimator_options_go_to_the_methods_that_take_them(model: cg.RobotModel) -> None:
    """``estimator_options`` is shared by the methods: each estimator gets the options it takes
    (``prestress_sigma`` reaches ``fused`` and not the energy odometry driver); an option that no
    requested method takes is refused by name, not a TypeError from deep inside."""
    log = weight_shift_log(model)
    run = estimate_log(log, model, ("energy", "fused"), estimator_options={"prestress_sigma": 0.5, "tol": 1e-10})
    assert run.table["fused.ok"].all() and run.table["energy.ok"].all()
    for bad, methods in (({"bogus": 1}, ("energy", "fused")), ({"prestress_sigma": 0.5}, ("energy", "pinv"))):
        with pytest.raises(cg.InputError) as exc:
            estimate_log(log, model, methods, estimator_options=bad)
        assert exc.value.parameter == next(iter(bad))
    with pytest.raises(cg.InputError) as exc:
        cg.make_estimator("energy", model, prestress_sigma=1.0)
    assert exc.value.parameter == "prestress_sigma"
