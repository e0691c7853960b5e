"""The MuJoCo ground-truth bench (castigliano.bench): model agreement, sensor conventions,
physics sanity, log schema, determinism, the optional-extra error."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pinocchio as pin
import pytest

import castigliano as cg
from castigliano import bench, exo2d, odometry
from castigliano.bench.sensors import SensorReader
from castigliano.odometry import deflection_consistent_signals, unencoded_joints
from tolerances import EXACT, rel_err

mujoco = pytest.importorskip("mujoco")

# Tolerances of this file (beyond tests/tolerances.py):
#: MJCF numbers are printed with 17 significant digits and MuJoCo re-diagonalizes the inertia:
#: masses, COMs and kinematics agree to round-off of the ~1 m / ~30 kg magnitudes involved.
MODEL_AGREEMENT = 1e-9
#: the posture loop leaves a residual sway of a few mm/s^2 at rest: m * a ~ 49 kg * 0.01 m/s^2.
WEIGHT_AT_REST = 2e-3  # relative to the weight
#: requirement 5 of the bench: drift < 0.1 mm and tilt < 1 mrad over a run.
MAX_DRIFT = 1e-4  # [m]
MAX_TILT = 1e-3  # [rad]
#: the bench's gravity [m/s^2] (exo2d's model)
G = 9.81
#: round-off of a second difference of positions ~1 m at one physics step h = 0.25 ms:
#: 4 eps |z| / h^2 = 4 * 2.2e-16 * 0.9 / 6.25e-8 = 1.3e-8 m/s^2, with a 10x margin.
D2_ROUNDOFF = 1e-7  # [m/s^2]


@pytest.fixture(scope="module")
def still() -> bench.Scenario:
    """A short standing scenario: 2 s settling then 1 s at rest (config1 feet)."""
    return bench.Scenario("still", "test: standing still", {"left": 0.0, "right": 0.0}, (0.03, 0.87, 0.05),
                          duration=1.0, settle=2.0)  # fmt: skip


@pytest.fixture(scope="module")
def still_run(model: cg.RobotModel, still: bench.Scenario) -> bench.BenchRun:
    return bench.simulate(model, still, seed=3)


def _stance(model: cg.RobotModel, pelvis=(0.03, 0.87, 0.05), lx=0.0, rx=0.0) -> np.ndarray:
    g = exo2d.geometry(model.spec["exo2d"])
    return model.configuration(base=pelvis, joints=exo2d.stance_joint_angles(g, *pelvis, lx, rx))


# -- MJCF from the model ---------------------------------------------------------------------
def test_mjcf_masses_and_coms_match_pinocchio(model: cg.RobotModel) -> None:
    xml = bench.build_mjcf(model, q0=_stance(model))
    m = mujoco.MjModel.from_xml_string(xml)
    robot_mass = 0.0
    for j in range(1, model.pin.njoints):
        body = m.body(m.jnt_bodyid[m.joint(model.pin.names[j] if j > 1 else "root_x").id])
        I = model.pin.inertias[j]
        assert abs(body.mass[0] - I.mass) < MODEL_AGREEMENT
        assert np.abs(body.ipos - I.lever).max() < MODEL_AGREEMENT
        # rotational inertia about the COM: MuJoCo stores it diagonalized (body_iquat)
        R = np.zeros(9)
        mujoco.mju_quat2Mat(R, body.iquat)
        R = R.reshape(3, 3)
        assert np.abs(R @ np.diag(body.inertia) @ R.T - I.inertia).max() < MODEL_AGREEMENT
        robot_mass += body.mass[0]
    assert abs(robot_mass - model.total_mass) < MODEL_AGREEMENT
    plates = sum(m.body(f"{c}_plate").mass[0] for c in model.contact_names)
    assert abs(m.body_mass.sum() - plates - model.total_mass) < MODEL_AGREEMENT


def test_mjcf_kinematics_match_pinocchio(model: cg.RobotModel) -> None:
    m = mujoco.MjModel.from_xml_string(bench.build_mjcf(model, q0=_stance(model)))
    d = mujoco.MjData(m)
    pdata = model.pin.createData()
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = model.neutral()
        q[:3] = rng.uniform([-0.2, 0.6, -0.5], [0.2, 1.0, 0.5])
        q[3:] = rng.uniform(-1.0, 1.0, model.nq - 3)
        d.qpos[:] = q  # MuJoCo's qpos order is Pinocchio's (checked by simulate())
        mujoco.mj_kinematics(m, d)
        pin.framesForwardKinematics(model.pin, pdata, q)
        for c in model.contacts:
            site = m.site(c.frame).id
            Mp = pdata.oMf[c.frame_id]
            assert np.abs(d.site_xpos[site] - Mp.translation).max() < MODEL_AGREEMENT
            assert np.abs(d.site_xmat[site].reshape(3, 3) - Mp.rotation).max() < MODEL_AGREEMENT
        pin.centerOfMass(model.pin, pdata, q)
        com = sum(d.xipos[b] * m.body_mass[b] for b in range(m.nbody) if not m.body(b).name.endswith("_plate"))
        assert np.abs(com / model.total_mass - pdata.com[0]).max() < MODEL_AGREEMENT


# -- sensor conventions ------------------------------------------------------------------------
def test_plate_sensor_sign_convention() -> None:
    """A 2 kg box pushed by +5 N along x rests on a 10 kg plate: MuJoCo's force sensor at the
    plate reads the world's force on the plate; plate_wrench() turns it into the ground's wrench
    on the box, and contact_wrenches() (mj_contactForce, geom1 -> geom2) agrees."""
    xml = """
    <mujoco><option timestep="0.001" cone="elliptic" impratio="100" noslip_iterations="20"/>
    <compiler inertiafromgeom="false"/>
    <worldbody>
     <body name="plate" pos="0.1 0 0"><inertial pos="0 0 -0.025" mass="10" diaginertia="1 1 1"/>
      <geom type="box" size="0.3 0.2 0.025" pos="0 0 -0.025"/><site name="ft" pos="0 0 -0.025"/></body>
     <body name="box" pos="0.2 0 0.05"><freejoint/><inertial pos="0 0 0" mass="2" diaginertia="0.01 0.01 0.01"/>
      <geom name="box" type="box" size="0.1 0.05 0.05"/><site name="p" pos="0 0 -0.05"/></body>
    </worldbody>
    <sensor><force site="ft"/><torque site="ft"/></sensor></mujoco>"""
    m = mujoco.MjModel.from_xml_string(xml)
    d = mujoco.MjData(m)
    for _ in range(1500):
        d.xfrc_applied[m.body("box").id, 0] = 5.0
        mujoco.mj_step(m, d)
    g = np.array([0.0, 0.0, -9.81])
    # raw sensor: world on plate = -(box weight) - plate weight + friction reaction
    assert np.allclose(d.sensordata[:3], [-5.0, 0.0, (10 + 2) * 9.81], atol=1e-6)
    p = d.site_xpos[m.site("p").id].copy()
    F, M = bench.plate_wrench(
        d.sensordata[:3], d.sensordata[3:], d.site_xmat[m.site("ft").id].reshape(3, 3),
        d.site_xpos[m.site("ft").id], 10.0, g, p,
    )  # fmt: skip
    assert np.allclose(F, [-5.0, 0.0, 2 * 9.81], atol=1e-6)  # ground on the box: friction back, weight up
    # moment about the sole point: the push at the COM height 0.05 m is balanced by a CoP shift
    # (1e-3 N m: the soft box contact lets the box sink/tilt ~1e-4 m, which moves the lever)
    assert abs(M[1] - (-5.0 * 0.05)) < 1e-3
    cw = bench.contact_wrenches(mujoco, m, d, {m.geom("box").id: "box"}, {"box": p})
    Fc, Mc = cw["box"]
    assert np.abs(Fc - F).max() < 1e-9 and np.abs(Mc - M).max() < 1e-9


# -- physics sanity ----------------------------------------------------------------------------
def test_plates_sum_to_weight_at_rest(still_run: bench.BenchRun, model: cg.RobotModel) -> None:
    log = still_run.log
    rest = log[log.phase == "double"]
    fz = rest["meas.left.Fz"] + rest["meas.right.Fz"]
    assert abs(fz.mean() - model.weight) < WEIGHT_AT_REST * model.weight
    # plate and contact forces are two readings of one constraint solution
    for k, v in still_run.sanity.plate_vs_contact.items():
        assert v < 1e-9, k


def test_springs_follow_their_law(still_run: bench.BenchRun, model: cg.RobotModel) -> None:
    log = still_run.log
    for e in model.elements:
        elastic = log[f"true.tau.{e.joint}"] - log[f"true.damp.{e.joint}"] - log[f"true.fric.{e.joint}"]
        assert rel_err(elastic, e.law.load(log[f"true.defl.{e.joint}"].to_numpy())) < 1e3 * EXACT
    assert still_run.sanity.law_residual < 1e-9
    # SEA deflection = motor - link; passive slides: a = -q
    for e in model.elements:
        if not e.encoder:
            assert np.allclose(log[f"true.defl.{e.joint}"], -log[f"true.q.{e.joint}"], atol=1e-15)


def test_feet_do_not_drift_or_tilt(still_run: bench.BenchRun) -> None:
    for c in ("left", "right"):
        assert still_run.sanity.drift[c] < MAX_DRIFT
        assert still_run.sanity.tilt[c] < MAX_TILT


def test_sanity_report_prints(still_run: bench.BenchRun) -> None:
    text = str(still_run.sanity)
    assert "foot drift left" in text and "weight" in text


# -- log ----------------------------------------------------------------------------------------
def test_log_columns_match_schema(still_run: bench.BenchRun, model: cg.RobotModel) -> None:
    seas = [e.joint for e in model.elements if e.encoder]
    expected = {"time", "base.pitch", "phase"}
    expected |= {f"q.{j}" for j in seas} | {f"motor.{j}" for j in seas} | {f"meas.tau.{j}" for j in seas}
    expected |= {f"contact.{c}" for c in model.contact_names} | {f"true.contact.{c}" for c in model.contact_names}
    expected |= {f"{g}.{c}.{k}" for g in ("meas", "true") for c in model.contact_names for k in ("Fx", "Fz", "My")}
    expected |= {f"true.q.{j}" for j in model.joint_names} | {f"true.base.{k}" for k in ("x", "z", "pitch")}
    expected |= {f"true.{g}.{e}" for g in ("tau", "defl", "damp", "fric") for e in model.element_names}
    expected |= {f"{g}imu.{k}" for g in ("", "true.") for k in ("acc_x", "acc_z", "gyro_y")}
    assert set(still_run.log.columns) == expected
    assert not any(c.startswith("q.") and "pelvis" in c for c in still_run.log.columns)  # no encoder there
    t = still_run.log["time"].to_numpy()
    assert np.allclose(np.diff(t), 1e-3)
    assert set(still_run.log.phase) == {"settle", "double"}
    assert still_run.log.notna().all().all()


def test_base_position_column_is_optional(model: cg.RobotModel, still: bench.Scenario) -> None:
    run = bench.simulate(model, still, duration=0.05, sensors=bench.SensorModel(base_position=True))
    assert {"base.x", "base.z"} <= set(run.log.columns)


def test_deterministic_with_a_seed(model: cg.RobotModel, still: bench.Scenario) -> None:
    a = bench.simulate(model, still, duration=0.1, seed=7).log
    b = bench.simulate(model, still, duration=0.1, seed=7).log
    c = bench.simulate(model, still, duration=0.1, seed=8).log
    assert a.equals(b)
    assert not np.allclose(a["q.left_knee"], c["q.left_knee"])


def test_encoders_are_quantized(still_run: bench.BenchRun) -> None:
    step = bench.SensorModel().link_step
    q = still_run.log["q.left_knee"].to_numpy()
    assert np.allclose(q / step, np.round(q / step), atol=1e-6)


def test_unknown_scenario(model: cg.RobotModel) -> None:
    with pytest.raises(cg.BenchError, match="unknown scenario"):
        bench.simulate(model, "no-such-scenario")


# -- the optional extra ------------------------------------------------------------------------
def test_missing_mujoco_raises_missing_extra(monkeypatch: pytest.MonkeyPatch, model: cg.RobotModel) -> None:
    monkeypatch.setitem(sys.modules, "mujoco", None)  # makes `import mujoco` raise ImportError
    with pytest.raises(cg.MissingExtraError, match=r"castigliano\[sim\]") as exc:
        bench.simulate(model, "config1")
    assert exc.value.package == "mujoco" and exc.value.extra == "sim"


def test_import_castigliano_does_not_import_mujoco() -> None:
    code = "import sys, castigliano, castigliano.bench; assert 'mujoco' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)


# -- the real check (long) ---------------------------------------------------------------------
@pytest.mark.slow
@pytest.mark.parametrize("scenario, fz_limit", [("config1", 0.01), ("config2", 0.01), ("dynamic", 0.02)])
def test_energy_beats_pinv_on_true_kinematics(model: cg.RobotModel, scenario: str, fz_limit: float) -> None:
    run = bench.simulate(model, scenario)
    chk = bench.truth_check(model, run.log, scenario=scenario)
    assert chk.fz_rel("energy") <= fz_limit
    if scenario != "config1":  # feet side by side: the symmetric split is the pinv split too
        for c in ("left", "right"):
            assert chk.wrench_rmse["pinv"][f"{c}.Fx"] >= 10 * chk.wrench_rmse["energy"][f"{c}.Fx"]
        assert chk.fz_rel("pinv") >= 10 * chk.fz_rel("energy")


# -- the step scenarios (short) ------------------------------------------------------------------
@pytest.fixture(scope="module")
def step_run(model: cg.RobotModel) -> bench.BenchRun:
    """``step_prestress`` in short: feet side by side, one step of the right foot (2 s settle,
    unload by the weight-transfer feed-forward, lift 3 cm, hold, land, reload)."""
    cyc = bench.StepCycle("right", 0.3, unload=1.0, lift=0.6, hold=0.3, lower=0.6, load=1.0, height=0.03)
    sc = bench.Scenario("step-test", "test: one short step", {"left": 0.0, "right": 0.0}, (0.04, 0.87, 0.05),
                        steps=(cyc,), duration=cyc.end + 0.3, settle=2.0)  # fmt: skip
    return bench.simulate(model, sc, seed=5)


@pytest.fixture(scope="module")
def compatible_step_run(model: cg.RobotModel) -> bench.BenchRun:
    """``step`` in short: step stance, the COM moves over the front (right) foot with the motors on
    the chain-closing IK, the rear (left) foot lifts 4 cm, lands, reloads as the COM moves back."""
    base = bench.SCENARIOS["step"]
    cyc = base.steps[0]
    cyc = bench.StepCycle(**{**cyc.__dict__, "start": 0.3})
    sc = bench.Scenario("step-test-compatible", "test: one compatible step", dict(base.sole_x), base.nominal,
                        steps=(cyc,), duration=cyc.end + 0.3, settle=2.0)  # fmt: skip
    # the landing of this scenario still slips/rocks by ~1-2 mm / 5-10 mrad (see docs/bench.md,
    # known limitations): relax the bench's slip guard here and test the landing separately (xfail)
    return bench.simulate(model, sc, seed=5, max_drift=5e-3, max_tilt=2e-2)


def test_step_scenarios_are_registered() -> None:
    step, pre = bench.SCENARIOS["step"], bench.SCENARIOS["step_prestress"]
    assert step.sole_x["left"] < step.sole_x["right"]  # a step stance
    assert all(any(c.shift) for c in step.steps)
    rear = [c for c in step.steps if c.swing == "left"]  # the rear foot: COM shift, compatible pose
    front = [c for c in step.steps if c.swing == "right"]  # the front foot: shift + measured pre-stress
    assert rear and front and all(not c.prestress for c in rear)
    assert all(c.prestress and c.transfer == "measured" and c.shift[0] < 0 for c in front)
    assert [c.swing for c in step.steps] == ["left", "right"] * (len(step.steps) // 2)  # alternating
    assert pre.sole_x["left"] == pre.sole_x["right"]  # feet side by side: the limit case
    assert all(c.prestress for c in pre.steps)


def _check_step(run: bench.BenchRun, model: cg.RobotModel, swing: str, stance: str) -> None:
    log = run.log
    assert {"settle", "double", f"unloading_{swing}", f"single_{stance}", f"loading_{swing}"} <= set(log.phase)
    flag = log[f"contact.{swing}"].to_numpy()
    assert flag[0] == 1 and flag[-1] == 1 and (flag == 0).any()  # a lift-off and a touchdown
    assert np.count_nonzero(np.diff(flag.astype(int)) != 0) == 2
    groups = bench.phase_groups(log, model.contact_names)
    fz = (log["meas.left.Fz"] + log["meas.right.Fz"]).to_numpy()
    for g in ("double (settled)", "single stance"):
        sel = groups[g]
        assert sel.sum() > 200, g
        assert abs(fz[sel].mean() - model.weight) < 5e-3 * model.weight, g
    air = groups["single stance"]
    assert np.abs(log[f"meas.{swing}.Fz"].to_numpy()[air]).max() < 0.5  # the swing plate reads ~0
    assert (log[f"true.contact.{swing}"].to_numpy()[air] == 0).all()
    assert run.sanity.drift[stance] < MAX_DRIFT and run.sanity.tilt[stance] < MAX_TILT


def test_step_prestress_lifts_and_lands(step_run: bench.BenchRun, model: cg.RobotModel) -> None:
    _check_step(step_run, model, "right", "left")
    # the landed foot rolls flat and settles within ~0.2 mm (this short cycle lands harder than
    # the `step_prestress` scenario, whose feet stay within 0.01 mm / 0.2 mrad); the slip limit is 1 mm
    assert step_run.sanity.drift["right"] < 5 * MAX_DRIFT and step_run.sanity.tilt["right"] < MAX_TILT


def test_step_lifts_and_lands_with_a_compatible_motor_pose(
    compatible_step_run: bench.BenchRun, model: cg.RobotModel
) -> None:
    run = compatible_step_run
    _check_step(run, model, "left", "right")
    log = run.log
    # the COM shift, not a pre-stress, unloads the rear foot in double stance: the motor pose is
    # the chain-closing IK there, so motor - link deflections are the loads' own
    dbl = (log.phase == "double").to_numpy() & (log.time > 2.5).to_numpy()
    assert dbl.sum() > 200


@pytest.mark.xfail(strict=True, reason="known limitation: the compatible step's landing slips ~1-2 mm (docs/bench.md)")
def test_step_landing_stays_put(compatible_step_run: bench.BenchRun) -> None:
    assert compatible_step_run.sanity.drift["left"] < 5 * MAX_DRIFT
    assert compatible_step_run.sanity.tilt["left"] < MAX_TILT


@pytest.mark.parametrize(
    ("kw", "param"), [({"rate": 0.0}, "rate"), ({"rate": -5.0}, "rate"), ({"duration": -1.0}, "duration")]
)
def test_simulate_checks_its_arguments(model: cg.RobotModel, kw: dict, param: str) -> None:
    with pytest.raises(cg.InputError) as exc:
        bench.simulate(model, "config1", **kw)
    assert exc.value.parameter == param


# -- the IMU: accelerometer and gyro on the base ------------------------------------------------
def _planar_rotation(pitch: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return np.cos(pitch), np.sin(pitch)


def _specific_force_from_positions(log, imu_position, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """``R^T (a - g)`` in the base frame from second differences of the IMU point's world
    position ``p = (x, z) + R(pitch) r``, samples 1..N-2 (``R`` about +y: ``x' = c x + s z``)."""
    x, z, th = (log[f"true.base.{k}"].to_numpy() for k in ("x", "z", "pitch"))
    rx, _, rz = imu_position
    c, s = _planar_rotation(th)
    px, pz = x + c * rx + s * rz, z - s * rx + c * rz
    ax = (px[2:] - 2 * px[1:-1] + px[:-2]) / dt**2
    az = (pz[2:] - 2 * pz[1:-1] + pz[:-2]) / dt**2 + G
    c, s = c[1:-1], s[1:-1]
    return c * ax - s * az, s * ax + c * az


def test_accelerometer_convention_on_the_bench_mjcf(model: cg.RobotModel) -> None:
    """MuJoCo's accelerometer at the bench's ``imu`` site reads the specific force R^T (a - g) in
    the base frame: +9.81 m/s^2 along the base's z at rest (so (-g sin, g cos) when pitched), and
    with velocity and acceleration the point's rigid-body acceleration (centripetal term
    included); the gyro reads the pitch rate. ``mj_inverse`` evaluates the sensors at a given
    (q, v, qacc)."""
    r = np.array([0.1, 0.0, 0.3])
    m = mujoco.MjModel.from_xml_string(bench.build_mjcf(model, q0=_stance(model), imu_position=tuple(r)))
    d = mujoco.MjData(m)
    acc, gyro = m.sensor("imu_acc").adr[0], m.sensor("imu_gyro").adr[0]
    rng = np.random.default_rng(1)
    for rest in (True, False, False, False):
        q = _stance(model)
        q[2] = rng.uniform(-0.3, 0.3)
        d.qpos[:] = q
        d.qvel[:] = 0.0 if rest else rng.normal(0.0, 1.0, model.nv)
        d.qacc[:] = 0.0 if rest else rng.normal(0.0, 3.0, model.nv)
        mujoco.mj_inverse(m, d)
        th, w, al = q[2], d.qvel[2], d.qacc[2]
        R = np.array([[np.cos(th), 0, np.sin(th)], [0, 1, 0], [-np.sin(th), 0, np.cos(th)]])
        Rr, wv, av = R @ r, np.array([0.0, w, 0.0]), np.array([0.0, al, 0.0])
        a = np.array([d.qacc[0], 0.0, d.qacc[1]]) + np.cross(av, Rr) + np.cross(wv, np.cross(wv, Rr))
        expected = R.T @ (a - np.array([0.0, 0.0, -G]))
        if rest:
            assert np.allclose(expected, [-G * np.sin(th), 0.0, G * np.cos(th)], atol=1e-12)
        assert np.abs(d.sensordata[acc : acc + 3] - expected).max() < 1e-9
        assert np.abs(d.sensordata[gyro : gyro + 3] - [0.0, w, 0.0]).max() < 1e-12


@pytest.fixture(scope="module")
def imu_run_4khz(model: cg.RobotModel, still: bench.Scenario) -> bench.BenchRun:
    """The still scenario in short, logged at the physics rate (one 0.25 ms step per sample),
    with the IMU off the base origin."""
    sc = bench.Scenario(**{**still.__dict__, "duration": 0.3})
    return bench.simulate(model, sc, rate=4000.0, seed=3, sensors=bench.SensorModel(imu_position=(0.1, 0.0, 0.3)))


def test_imu_truth_is_the_logged_motion_at_the_physics_rate(imu_run_4khz: bench.BenchRun) -> None:
    """With one semi-implicit Euler step per sample (v' = v + h a, x' = x + h v') the second
    difference of a slide coordinate IS qacc and the pitch central difference IS the mean of two
    successive rates: the logged accelerometer and gyro are the logged motion's, exactly.

    Tolerances: the offset point p = o + R(pitch) r picks up, from the discrete rotation, a term
    h |r| |omega alpha| (Taylor expansion of the second difference of R(theta) r with the
    semi-implicit steps), 2x margin, plus round-off; the gyro is exact to round-off, and its
    central difference lags by h alpha / 2 exactly."""
    log, h = imu_run_4khz.log, 1.0 / 4000.0
    r = imu_run_4khz.sensors.imu_position
    fx, fz = _specific_force_from_positions(log, r, h)
    w = log["true.imu.gyro_y"].to_numpy()
    alpha = np.diff(w) / h  # alpha_n = (w_{n+1} - w_n) / h
    tol = 2 * h * np.hypot(r[0], r[2]) * np.abs(w[1:-1] * alpha[1:]).max() + D2_ROUNDOFF
    assert np.abs(log["true.imu.acc_x"].to_numpy()[1:-1] - fx).max() < tol
    assert np.abs(log["true.imu.acc_z"].to_numpy()[1:-1] - fz).max() < tol
    th = log["true.base.pitch"].to_numpy()
    dth = (th[2:] - th[:-2]) / (2 * h)
    assert np.abs(0.5 * (w[1:-1] + w[2:]) - dth).max() < 1e-11
    assert np.abs(w[1:-1] - dth).max() <= 0.5 * h * np.abs(alpha[1:]).max() + 1e-11
    assert np.abs(w).max() > 1e-2 and np.abs(log["true.imu.acc_x"]).max() > 0.1  # a motion to check


def test_imu_truth_at_the_log_rate(still_run: bench.BenchRun) -> None:
    """At 1 kHz (4 physics steps per sample) the accelerometer and gyro are the instantaneous
    values at the logged state, while the central differences of the logged positions are
    triangle / box averages of them over +-1 ms. The 1 ms motor-command steps put acceleration
    content above 100 Hz (92 % of the residual's power) that the averages smear. Measured here:
    acc_x 0.044 m/s^2 rms (0.15 max) against a 0.30 m/s^2 rms signal, acc_z 0.004 rms, gyro
    1.2e-4 rad/s rms (4e-4 max) against 0.07 rad/s. The bounds: |central difference - w_k| is at
    most 1 ms x max |alpha|; for the accelerations, a 20-sample mean removes the smeared content
    (residual 0.03 m/s^2 max measured in the dynamic scenario) and must agree to 0.1 m/s^2."""
    log, dt = still_run.log, 1e-3
    settled = (log.phase != "settle").to_numpy()[1:-1]
    fx, fz = _specific_force_from_positions(log, (0.0, 0.0, 0.0), dt)
    w = log["true.imu.gyro_y"].to_numpy()
    th = log["true.base.pitch"].to_numpy()
    dth = (th[2:] - th[:-2]) / (2 * dt)
    alpha = np.gradient(w, dt)
    assert np.abs(w[1:-1] - dth)[settled].max() < dt * np.abs(alpha).max()
    assert np.sqrt(np.mean((w[1:-1] - dth)[settled] ** 2)) < 0.01 * np.abs(w[1:-1][settled]).max()

    def mean20(v: np.ndarray) -> np.ndarray:
        return np.convolve(v[settled], np.ones(20) / 20, mode="valid")

    for col, f in (("acc_x", fx), ("acc_z", fz)):
        err = log[f"true.imu.{col}"].to_numpy()[1:-1] - f
        assert np.abs(mean20(err)).max() < 0.1, col
        assert np.sqrt(np.mean(err[settled] ** 2)) < 0.1, col


def test_accelerometer_reads_gravity_at_rest(still_run: bench.BenchRun) -> None:
    """Standing (after the settle) the accelerometer reads (0, +g) rotated into the base frame,
    (-g sin(pitch), g cos(pitch)), within its bias, its noise and the mean acceleration of the
    robot's residual sway over the window (|mean true - gravity model| < 0.1 m/s^2)."""
    log = still_run.log
    rest = (log.phase != "settle").to_numpy()
    th = log["true.base.pitch"].to_numpy()[rest]
    c, s = _planar_rotation(th)
    sm = still_run.sensors
    for col, g_model in (("acc_x", -G * s), ("acc_z", G * c)):
        true_dev = float(np.mean(log[f"true.imu.{col}"].to_numpy()[rest] - g_model))
        meas_dev = float(np.mean(log[f"imu.{col}"].to_numpy()[rest] - g_model))
        assert abs(true_dev) < 0.1, col  # the truth: gravity, plus the sway's mean acceleration
        assert abs(meas_dev - true_dev) < 4 * sm.accel_bias_std + 4 * sm.accel_noise / np.sqrt(rest.sum()), col
    assert abs(np.mean(log["true.imu.acc_z"].to_numpy()[rest]) - G) < 0.1  # +g up: a small pitch
    # the gyro: its mean is the pitch change over the window (the sway: ~0.04 rad in 1 s here),
    # read with its bias and noise
    t = log["time"].to_numpy()[rest]
    w_true, w_meas = (log[k].to_numpy()[rest] for k in ("true.imu.gyro_y", "imu.gyro_y"))
    assert np.mean(w_true) == pytest.approx((th[-1] - th[0]) / (t[-1] - t[0]), abs=1e-3)
    assert abs(np.mean(w_meas - w_true)) < 4 * sm.gyro_bias_std + 4 * sm.gyro_noise / np.sqrt(rest.sum())


def test_imu_noise_and_bias_statistics() -> None:
    """imu = true + constant bias + white noise: per run the bias is constant (the mean of the
    error), the white noise has the model's std (N = 2e5: std within 1 %, ~4 sigma of the
    estimate), and over seeds the biases have their std (400 runs: within 20 %, ~4 sigma)."""
    sm = bench.SensorModel()
    n = 200_000
    acc_true, gyro_true = np.zeros((n, 2)), np.zeros(n)
    acc, gyro = SensorReader(sm, seed=11).imu(acc_true, gyro_true)
    assert np.allclose(acc.std(axis=0), sm.accel_noise, rtol=0.01)
    assert gyro.std() == pytest.approx(sm.gyro_noise, rel=0.01)
    biases = np.array([SensorReader(sm, seed=s).imu(np.zeros((1, 2)), np.zeros(1))[0][0] for s in range(400)])
    gb = np.array([SensorReader(sm, seed=s).imu(np.zeros((2, 2)), np.zeros(2))[1] for s in range(400)])
    # with the white noise (0.02) on top of the bias (0.05): sqrt(0.05^2 + 0.02^2)
    assert np.allclose(biases.std(axis=0), np.hypot(sm.accel_bias_std, sm.accel_noise), rtol=0.2)
    assert gb[:, 0].std() == pytest.approx(np.hypot(sm.gyro_bias_std, sm.gyro_noise), rel=0.2)
    # the bias is one constant per run: differences between samples are noise only
    e = acc[1:] - acc[:-1]
    assert np.allclose(e.std(axis=0), np.sqrt(2) * sm.accel_noise, rtol=0.02)
    # ideal sensors: the truth
    a0, g0 = SensorReader(bench.SensorModel.ideal(), seed=11).imu(acc_true + 9.81, gyro_true + 0.1)
    assert np.array_equal(a0, acc_true + 9.81) and np.array_equal(g0, gyro_true + 0.1)


def test_imu_in_the_log_noise_scaling_and_other_columns_untouched(model: cg.RobotModel, still: bench.Scenario) -> None:
    """The IMU columns of a run are true + bias + noise with the --noise scale applied; changing
    the IMU's noise changes no other column (its generator is its own)."""
    from castigliano.demo import sensor_model

    sc = bench.Scenario(**{**still.__dict__, "settle": 0.1, "duration": 0.2})
    base = bench.simulate(model, sc, seed=2, sensors=sensor_model(1.0)).log
    quiet = bench.simulate(model, sc, seed=2, sensors=sensor_model(0.0)).log
    loud_imu = bench.SensorModel(accel_noise=0.2, accel_bias_std=0.5, gyro_noise=0.02, gyro_bias_std=0.01)
    loud = bench.simulate(model, sc, seed=2, sensors=loud_imu).log
    imu_cols = [f"{g}imu.{k}" for g in ("", "true.") for k in ("acc_x", "acc_z", "gyro_y")]
    other = [c for c in base.columns if c not in imu_cols]
    assert base[other].equals(loud[other])
    for k in ("acc_x", "acc_z", "gyro_y"):
        assert np.array_equal(quiet[f"imu.{k}"], quiet[f"true.imu.{k}"])  # --noise 0: ideal
        assert np.array_equal(base[f"true.imu.{k}"], loud[f"true.imu.{k}"])
        err, err_loud = (x[f"imu.{k}"] - x[f"true.imu.{k}"] for x in (base, loud))
        assert 5 < np.std(err_loud) / np.std(err) < 20  # 10x the noise
    sm = bench.SensorModel()
    err = base["imu.acc_z"] - base["true.imu.acc_z"]
    assert np.std(err) == pytest.approx(sm.accel_noise, rel=0.2)  # 301 samples: ~4 sigma
    assert np.std(base["imu.gyro_y"] - base["true.imu.gyro_y"]) == pytest.approx(sm.gyro_noise, rel=0.2)


def test_imu_position_is_checked(model: cg.RobotModel) -> None:
    with pytest.raises(cg.InputError) as exc:
        bench.simulate(model, "config1", duration=0.01, sensors=bench.SensorModel(imu_position=(0.0, 0.0)))
    assert exc.value.parameter == "sensors"


def test_the_cheap_first_pass_does_not_move_the_fixed_point(step_run: bench.BenchRun, model: cg.RobotModel,
                                                             monkeypatch: pytest.MonkeyPatch) -> None:  # fmt: skip
    """The odometry fixed point (O4) on a 1 kHz step: its first pass on every 4th row with linearized
    compatibility (the default) against every row with the exact geometry. The same fixed point, to
    its tolerance; the cheap first pass solves a quarter of the rows."""
    log = step_run.log
    tol = 1e-7
    solved: list[int] = []
    real = odometry.solve_pass

    def spy(estimator, sig, rows, *a, **k):  # type: ignore[no-untyped-def]
        solved.append(rows.size)
        return real(estimator, sig, rows, *a, **k)

    monkeypatch.setattr(odometry, "solve_pass", spy)
    cheap, rep_cheap, _ = deflection_consistent_signals(log, model, cg.EnergyEstimator(model), tol=tol, max_passes=10)
    first_cheap, n_cheap = solved[0], len(solved)
    monkeypatch.setattr(odometry, "first_pass_rows", lambda rows, *a, **k: rows)
    monkeypatch.setattr(odometry, "first_pass_estimator", lambda e: e)
    solved.clear()
    full, rep_full, _ = deflection_consistent_signals(log, model, cg.EnergyEstimator(model), tol=tol, max_passes=10)
    assert rep_cheap.converged and rep_full.converged
    assert first_cheap <= solved[0] // 4 + 1 and all(n == solved[0] for n in solved)
    assert rep_cheap.passes == n_cheap
    iq = [model.pin.joints[model.pin.getJointId(j)].idx_q for j in unencoded_joints(model)]
    assert np.abs(full.Q[:, iq]).max() > 1e-4  # the slides moved (about a millimetre)
    # both converged to the fixed point: within its tolerance of each other
    assert np.max(np.abs(cheap.Q[:, iq] - full.Q[:, iq])) < tol


def test_the_fixed_points_signals_equal_a_full_prepare_of_its_last_pass(step_run: bench.BenchRun,
                                                                        model: cg.RobotModel,
                                                                        monkeypatch: pytest.MonkeyPatch) -> None:  # fmt: skip
    """The passes after the first prepare their signals without the SEA measurements and take them
    (and their notes) over from the first signals: the result equals a full ``prepare`` of the last pass."""
    from castigliano import signals

    log = step_run.log.drop(columns=["motor.left_knee"])  # a missing encoder: a measurement note
    calls: list[tuple[tuple, dict]] = []
    real = signals.prepare

    def spy(*a, **k):  # type: ignore[no-untyped-def]
        calls.append((a, k))
        return real(*a, **k)

    monkeypatch.setattr(signals, "prepare", spy)
    sig, report, _ = deflection_consistent_signals(log, model, cg.EnergyEstimator(model), max_passes=3)
    monkeypatch.undo()
    args, kwargs = calls[-1]
    assert report.passes == 3 and kwargs.get("measurements") is False
    ref = signals.prepare(*args, **{k: v for k, v in kwargs.items() if k != "measurements"})
    assert sig.notes == ref.notes and any("motor encoders missing for left_knee" in n for n in sig.notes)
    for f in signals.SEA_FIELDS:
        assert np.array_equal(getattr(sig, f), getattr(ref, f), equal_nan=True), f
    assert np.array_equal(sig.Q, ref.Q) and np.array_equal(sig.QDD, ref.QDD)
