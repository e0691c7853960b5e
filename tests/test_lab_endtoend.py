"""From a ROS 2 bag and a C3D file to OpenSim, as a user does it: the README's commands, run as written.

A short bench run (MuJoCo, 1 kHz) is the trial. Its sensors become a ROS 2 bag (written by rosbags:
joint states, IMU, contact flags; not the plates) and its true plate wrenches a C3D file (written by
ezc3d: a TYPE 2 and a TYPE 4 plate, 1 kHz analogs, on a lab clock that starts ``OFFSET`` s after the
robot's, the lab turned a quarter turn and shifted from the robot's world). The commands of the
README's "From a bag and a C3D file to OpenSim" block then run in that folder, and what they write
is checked against the bench's truth (docs/lab-data.md).
"""

from __future__ import annotations

import re
import shlex
import shutil
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

import castigliano as cg
from castigliano.cli import app
from castigliano.io import read_log, write_table
from castigliano.modelfile import builtin_model_path

pytest.importorskip("rosbags")
pytest.importorskip("ezc3d")
from bagfiles import log_to_bag
from c3dfiles import Plate, channels_for, rectangle, write_c3d
from castigliano.c3d import align
from castigliano.export import R_OPENSIM_FROM_WORLD
from test_export import mot_vectors, read_mot
from tolerances import FLOAT32, rel_err

README = Path(__file__).resolve().parents[1] / "README.md"
CONTACTS = ("left", "right")
RATE = 1000.0  # [Hz] the robot's log and the plates' analogs
#: t_robot = t_c3d + OFFSET [s]: the lab started recording 1.232 s after the robot (on a robot tick,
#: so that a declared offset puts the plates' samples on the log's rows: see test_a_shared_trigger...)
OFFSET = 1.232
C3D_SAMPLES = 2500  # 2.5 s of plates: robot time 1.232 .. 3.731 s of a 4 s log (the end not plated)
#: the lab -> world pose of plates.toml: a quarter turn about z, then a shift [m]
R_WORLD_LAB = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
T_WORLD_LAB = np.array([0.45, -1.1, 0.0])
PLATES_TOML = """[lab_to_world]
rpy = [0.0, 0.0, 1.5707963267948966]
translation = [0.45, -1.1, 0.0]
[[plate]]
index = 1
contact = "left"
[[plate]]
index = 2
contact = "right"
"""


def readme_commands() -> list[list[str]]:
    """The command lines of the README's "From a bag and a C3D file to OpenSim" block."""
    text = README.read_text()
    section = text.split("### From a bag and a C3D file to OpenSim", 1)[1]
    block = re.search(r"```sh\n(.*?)```", section, flags=re.S)
    assert block, "the README shows the chain's commands"
    lines = [shlex.split(ln.split("#", 1)[0]) for ln in block.group(1).splitlines() if ln.strip()]
    assert all(ln[0] == "castigliano" for ln in lines)
    return [ln[1:] for ln in lines]


def invoke(args: list[str]) -> str:
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, (args, res.output, res.exception)
    return res.output


def bench_log(model: cg.RobotModel) -> tuple[pd.DataFrame, dict[str, np.ndarray]]:
    """``dynamic`` shortened: 1 s settling, 3 s of weight shifting and bobbing (4001 rows at 1 kHz);
    and each contact point in the estimates' world (the odometry's: its origin at the left foot's
    contact point, docs/signals.md)."""
    from castigliano import bench

    sc = bench.get_scenario("dynamic")
    sc = bench.Scenario(**{**sc.__dict__, "name": "dynamic-short", "settle": 1.0, "duration": 3.0, "ramp": 0.5})
    log = bench.simulate(model, sc, rate=RATE, seed=4).log
    x0 = sc.sole_x["left"]
    points = {"left": np.array([sc.sole_x["left"] - x0, 0.1, 0.0]), "right": np.array([sc.sole_x["right"] - x0, -0.1, 0.0])}
    return log, points


def write_trial_c3d(path: Path, log: pd.DataFrame, points: dict[str, np.ndarray]) -> Path:
    """The bench's true plate wrenches as a lab's C3D: sample k at robot time OFFSET + k / RATE (the
    truth interpolated: on the log's rows here), in lab axes, about each plate's transducer origin."""
    plates = [Plate(rectangle(1000, 310, 400, 280), np.array([0.0, 0.0, -40.0])),  # world x -0.14 .. 0.14
              Plate(rectangle(800, 10, 400, 280), np.array([2.0, 1.0, -38.0]), type=4,
                    cal=np.diag([500, 500, 1000, 300, 300, 150.0]))]  # fmt: skip  (world x 0.16 .. 0.44)
    tr = log["time"].to_numpy()
    tc = OFFSET + np.arange(C3D_SAMPLES) / RATE
    R, t = R_WORLD_LAB, T_WORLD_LAB
    chans = []
    for plate, c in zip(plates, CONTACTS):
        true = {k: np.interp(tc, tr, log[f"true.{c}.{k}"].to_numpy()) for k in ("Fx", "Fz", "My")}
        zero = np.zeros_like(tc)
        F_world = np.column_stack([true["Fx"], zero, true["Fz"]])
        M_world = np.column_stack([zero, true["My"], zero])  # about the contact point
        chans.append(channels_for(plate, F_world @ R, M_world @ R, R.T @ (points[c] - t), 1e-3, 1e-3))
    return write_c3d(path, plates, np.vstack(chans), analog_rate=RATE, point_rate=RATE / 10,
                     analog_units=["N"] * 3 + ["Nmm"] * 3 + ["V"] * 6)  # fmt: skip


@pytest.fixture(scope="module")
def trial(model: cg.RobotModel, tmp_path_factory: pytest.TempPathFactory):  # type: ignore[no-untyped-def]
    """The user's folder after the README's commands: the bag, robot.toml, trial.c3d, plates.toml and
    everything the commands wrote; with the bench log (the truth) and their outputs."""
    d = tmp_path_factory.mktemp("lab")
    log, points = bench_log(model)
    sensors = log[[c for c in log.columns if not c.startswith(("meas.", "true.", "phase"))]]  # no plates in the bag
    log_to_bag(sensors, d / "run_0", model, storage="mcap")
    log_to_bag(sensors, d / "run_0_sqlite", model, storage="sqlite3")
    shutil.copy(builtin_model_path("exo2d"), d / "robot.toml")
    write_trial_c3d(d / "trial.c3d", log, points)
    (d / "plates.toml").write_text(PLATES_TOML)
    outputs = {}
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(d)
        for args in readme_commands():
            outputs[args[0]] = invoke(args)
    return d, log, points, outputs


def test_the_readme_chain_runs_and_writes_every_file(trial) -> None:  # type: ignore[no-untyped-def]
    d, log, _, out = trial
    assert list(out) == ["import-bag", "estimate", "plates", "validate", "export"]
    for name in ("log.parquet", "est.parquet", "est-plates.parquet", "scores.csv", "grf.mot", "grf.xml"):
        assert (d / name).is_file(), name
    assert f"wrote {len(log)} rows" in out["import-bag"] and "meas" not in out["import-bag"]  # no plates in the bag
    imported = read_log(d / "log.parquet")
    assert rel_err(imported["time"], log["time"]) < 1e-9  # the link stamps are the bench's times (ns)
    for c in [c for c in imported.columns if c.startswith(("q.", "motor.", "imu.", "contact."))]:
        assert rel_err(imported[c], log[c]) < 1e-12, c
    # the same bag in SQLite 3 storage imports to the same log
    invoke(["import-bag", str(d / "run_0_sqlite"), "-o", str(d / "log-sqlite.parquet"), "--model", str(d / "robot.toml")])
    pd.testing.assert_frame_equal(read_log(d / "log-sqlite.parquet"), imported)
    est = read_log(d / "est.parquet")
    for m in ("energy", "fused", "pinv"):
        assert est[f"{m}.ok"].all(), m


def test_the_recovered_offset_is_the_true_one_plus_the_estimates_own_lag(trial) -> None:  # type: ignore[no-untyped-def]
    """The plates are aligned on the fused estimate's total Fz, which lags the truth by its own few
    milliseconds (docs/lab-data.md, time alignment): that lag, measured on the robot's clock against
    the log's truth with the same function, is what the C3D path may add to the true offset; the
    lab's clock, pose, units and calibration add less than one sample."""
    d, log, _, out = trial
    found = float(re.search(r"offset ([-+][0-9.]+) s", out["plates"]).group(1))
    run = read_log(d / "est-plates.parquet")
    offset = run.attrs["c3d"]["offset_s"]
    assert abs(found - offset) < 1e-6 and "peak correlation" in out["plates"]  # printed = recorded
    t = log["time"].to_numpy()
    span = (t >= OFFSET) & (t <= OFFSET + (C3D_SAMPLES - 1) / RATE)
    fused = sum(run[f"fused.{c}.Fz"].to_numpy() for c in CONTACTS)
    truth = sum(log[f"true.{c}.Fz"].to_numpy() for c in CONTACTS)
    own = align(t[span], fused[span], t[span], truth[span]).offset  # the estimate against the truth, one clock
    assert abs(offset - (OFFSET + own)) < 1.0 / RATE  # within one sample
    assert abs(offset - OFFSET) < 5.0 / RATE  # a few samples early (measured: 2.13 ms, the lag 1.85 ms)


def test_the_plates_are_the_truth_at_the_found_offset(trial) -> None:  # type: ignore[no-untyped-def]
    """meas.* = the bench's truth displaced by the offset's error (linear interpolation between the
    log's rows, as the plates are resampled), at the estimate's contact points, to float32."""
    d, log, points, _ = trial
    run = read_log(d / "est-plates.parquet")
    err = run.attrs["c3d"]["offset_s"] - OFFSET
    t = log["time"].to_numpy()
    tq = t - err  # the robot time each row's plate sample was taken at
    inside = (tq >= OFFSET) & (tq <= OFFSET + (C3D_SAMPLES - 1) / RATE)
    assert inside.sum() > 2000 and np.isnan(run.loc[~inside, "meas.left.Fz"]).all()
    for c in CONTACTS:
        true = {k: np.interp(tq[inside], t, log[f"true.{c}.{k}"].to_numpy()) for k in ("Fx", "Fz", "My")}
        scale = np.abs(true["Fz"]).max()
        for k in ("Fx", "Fz"):
            assert np.abs(run[f"meas.{c}.{k}"].to_numpy()[inside] - true[k]).max() < FLOAT32 * scale, (c, k)
        # My moved from the true contact point to the estimate's: M_e = M + (p - p_e) x F (its y)
        dx = points[c][0] - run[f"point.{c}.x"].to_numpy()[inside]
        dz = points[c][2] - run[f"point.{c}.z"].to_numpy()[inside]
        my = true["My"] + dz * true["Fx"] - dx * true["Fz"]
        assert np.abs(run[f"meas.{c}.My"].to_numpy()[inside] - my).max() < FLOAT32 * scale, c


def _scores(path: Path) -> pd.DataFrame:
    return pd.read_csv(path).set_index(["method", "quantity"])


def test_a_shared_trigger_scores_the_estimates_as_the_truth_does(trial) -> None:  # type: ignore[no-untyped-def]
    """With the offset declared (``--offset``: the lab and the robot share a trigger) the plates' rows
    are the log's: validate's scores against the C3D plates are its scores against the log's own
    truth columns (``--reference true``, the same rows), to float32 of the force."""
    d, log, _, out = trial
    est, trig = d / "est.parquet", d / "est-trigger.parquet"
    invoke(["plates", str(d / "trial.c3d"), "-e", str(est), "-p", str(d / "plates.toml"), "-o", str(trig),
            "--offset", str(OFFSET)])  # fmt: skip
    invoke(["validate", str(trig), "-o", str(d / "scores-trigger.csv")])
    table = read_log(trig)
    plated = np.isfinite(table["meas.left.Fz"].to_numpy())
    for c in CONTACTS:
        for k in ("Fx", "Fz", "My"):
            table[f"true.{c}.{k}"] = np.where(plated, log[f"true.{c}.{k}"].to_numpy(), np.nan)
    table = table.drop(columns=[c for c in table.columns if c.startswith("meas.")])
    write_table(table, d / "est-truth.parquet")
    invoke(["validate", str(d / "est-truth.parquet"), "--reference", "true", "-o", str(d / "scores-truth.csv")])
    plates, truth = _scores(d / "scores-trigger.csv"), _scores(d / "scores-truth.csv")
    fz_max = max(np.abs(log[f"true.{c}.Fz"]).max() for c in CONTACTS)
    for m in ("energy", "fused", "pinv"):
        for q in ("left.Fz", "right.Fz", "total.Fz", "left.Fx", "right.Fx"):
            a, b = plates.loc[(m, q)], truth.loc[(m, q)]
            assert a["n"] == b["n"] == plated.sum(), (m, q)  # every plated row (the edge rows are not plated)
            # |RMSE(e - meas) - RMSE(e - true)| <= max |meas - true| (the triangle inequality)
            assert abs(a["rmse"] - b["rmse"]) < FLOAT32 * fz_max, (m, q, a["rmse"], b["rmse"])
    # the scores are the estimates' (not a trivially small number): fused within 2 % BW, pinv's split off
    assert plates.loc[("fused", "left.Fz"), "rmse_pct_bw"] < 2.0 < plates.loc[("pinv", "left.Fz"), "rmse_pct_bw"]
    # and the README's run (the offset found) scores the same estimates against the displaced plates
    found = _scores(d / "scores.csv")
    assert found.loc[("fused", "left.Fz"), "n"] > 0.9 * plates.loc[("fused", "left.Fz"), "n"]
    assert "left.Fz" in out["validate"] and "fused" in out["validate"]


def test_the_mot_holds_the_fused_estimate_in_opensim_axes(trial) -> None:  # type: ignore[no-untyped-def]
    d, _, _, out = trial
    est = read_log(d / "est-plates.parquet")
    half_width = cg.exo2d.geometry(cg.load_model(d / "robot.toml").spec["exo2d"]).hip_half_width  # [m]
    header, labels, data = read_mot(d / "grf.mot")
    assert header["name"] == "grf.mot" and int(header["nRows"]) == data.shape[0] == len(est)
    assert int(header["nColumns"]) == len(labels) == data.shape[1] == 1 + 9 * len(CONTACTS)
    assert np.array_equal(data[:, 0], est["time"].to_numpy())
    assert f"{len(est)} rows x 19 columns" in out["export"] and "fused" in out["export"]
    for c in CONTACTS:
        f, p, tq = mot_vectors(labels, data, c)
        loaded = est[f"fused.{c}.Fz"].to_numpy() > 0
        assert loaded.all()  # double stance throughout: every row carries its force
        world = np.column_stack([est[f"fused.{c}.Fx"], np.zeros(len(est)), est[f"fused.{c}.Fz"]])
        assert np.array_equal(f, world @ R_OPENSIM_FROM_WORLD.T)  # exact: the shortest round-trip text
        assert np.array_equal(p[:, 0], est[f"fused.{c}.cop_x"].to_numpy())  # the CoP, on its x
        assert np.array_equal(p[:, 1], est[f"point.{c}.z"].to_numpy()) and not tq.any()
        # the planar feet placed laterally from the model file (--model): world y = +/- hip_half_width, OpenSim z = -y
        y = (1.0 if c == "left" else -1.0) * half_width
        assert np.all(p[:, 2] == -y) and f"{c}" in out["export"]
    root = ET.parse(d / "grf.xml").getroot()
    loads = root.find("ExternalLoads")
    assert loads is not None and loads.findtext("datafile") == "grf.mot"
    forces = loads.findall("objects/ExternalForce")
    assert [e.get("name") for e in forces] == list(CONTACTS)
    assert [e.findtext("applied_to_body") for e in forces] == ["calcn_l", "calcn_r"]
    assert all(e.findtext("data_source_name") == header["name"] for e in forces)
