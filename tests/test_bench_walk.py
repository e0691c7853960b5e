"""The bench's walking: the ``walk`` scenario (walkway plates, strides, pre-stress weight
transfer), the joint bearing friction and its truth columns."""

from __future__ import annotations

import math

import numpy as np
import pytest

import castigliano as cg
from castigliano import bench
from castigliano.bench.simulate import JointFriction
from tolerances import EXACT, rel_err

mujoco = pytest.importorskip("mujoco")


def test_walk_scenario_is_well_formed() -> None:
    w = bench.SCENARIOS["walk"]
    assert len(w.steps) >= 4
    assert [c.swing for c in w.steps] == ["left", "right"] * (len(w.steps) // 2)  # alternating, left first
    assert all(c.stride > 0 and c.rewind and c.landing_fade > 0 for c in w.steps)
    assert w.friction
    # every foot lands ahead of where it lifted, on its own lane's plate, with the whole sole on it
    x = dict(w.sole_x)
    landings = []
    for c in w.steps:
        x[c.swing] += c.stride
        landings.append(x[c.swing])
    assert np.all(np.diff(landings) > 0)  # forward: each touchdown further than the one before
    g = cg.load_model("exo2d").spec["exo2d"]["foot"]
    for side, (lo, hi) in w.plates.items():
        xs = [w.sole_x[side]] + [
            w.sole_x[side] + c.stride * (i + 1) for i, c in enumerate(s for s in w.steps if s.swing == side)
        ]
        assert lo < min(xs) - g["heel"] and hi > max(xs) + g["toe"], side
    # cycles do not overlap; the pelvis path moves forward only and ends between the feet
    ends = [c.end for c in w.steps]
    assert all(b.start > a for a, b in zip(ends, w.steps[1:]))
    px = [p[1] for p in w.path]
    assert np.all(np.diff(px) >= 0) and math.isclose(px[-1], 0.5 * (x["left"] + x["right"]))
    assert w.path[-1][0] < w.duration
    # the path is C2 between knots: continuous at a knot
    t = w.path[2][0]
    assert abs(w.path_x(t - 1e-9) - w.path_x(t + 1e-9)) < 1e-6


def test_walk_scenario_arguments() -> None:
    w = bench.walk_scenario(steps=6, step_length=0.2)
    assert len(w.steps) == 6 and all(c.stride == pytest.approx(0.4) for c in w.steps)
    with pytest.raises(cg.InputError):
        bench.StepCycle("left", 0.0, transfer="bogus")


def test_default_scenarios_use_one_plate_per_foot() -> None:
    for name in ("config1", "config2", "dynamic", "step", "step_prestress"):
        assert not bench.SCENARIOS[name].plates and not bench.SCENARIOS[name].path, name
        assert bench.SCENARIOS[name].friction, name  # one machine: the bearings have friction everywhere


def test_joint_friction_model() -> None:
    f = JointFriction()
    fc, fv = f.parameters("left_knee")
    assert (fc, fv) == (f.coulomb["knee"], f.viscous["knee"])
    assert f.parameters("right_ankle") == (f.coulomb["ankle"], f.viscous["ankle"])
    assert f.parameters("left_elbow") == (f.coulomb["default"], f.viscous["default"])
    v = np.array([-1.0, -1e-3, 0.0, 1e-3, 1.0])
    load = f.load("left_hip", v)
    assert np.all(np.sign(load) == -np.sign(v))  # dissipative: opposes the motion
    assert load[2] == 0.0
    fc, fv = f.parameters("left_hip")
    # far above the velocity scale: Coulomb + viscous; well below it: a steep viscous slope fc / vs
    assert load[-1] == pytest.approx(-(fc * math.tanh(1.0 / f.velocity_scale) + fv))
    assert abs(-(fc * math.tanh(1.0 / f.velocity_scale) + fv) + (fc + fv)) < 1e-12
    assert load[3] == pytest.approx(-(fc / f.velocity_scale + fv) * 1e-3, rel=1e-2)


@pytest.fixture(scope="module")
def friction_run(model: cg.RobotModel) -> bench.BenchRun:
    sc = bench.Scenario("still-friction", "test: standing, small sway, with friction", {"left": -0.1, "right": 0.1},
                        (0.0, 0.87, 0.05), (bench.Wave("x", 0.02, 3.0), bench.Wave("z", 0.01, 2.0)), duration=1.5, settle=2.0, ramp=0.5,
                        friction=True)  # fmt: skip
    return bench.simulate(model, sc, seed=2)


def test_friction_is_in_the_truth_columns(friction_run: bench.BenchRun, model: cg.RobotModel) -> None:
    log = friction_run.log
    fric = JointFriction()
    for e in model.elements:
        tau, damp, fr = (log[f"true.{g}.{e.joint}"].to_numpy() for g in ("tau", "damp", "fric"))
        # true.tau is the total joint load; the parts are recoverable
        assert rel_err(tau - damp - fr, e.law.load(log[f"true.defl.{e.joint}"].to_numpy())) < 1e3 * EXACT
        if not e.encoder:
            assert not fr.any()  # the pelvis slides have no bearing
            continue
        assert np.abs(fr).max() > 0.1 * fric.parameters(e.joint)[0]  # the sway moves every joint
        # friction = the model's law of the joint velocity (logged at the sample, true.q central differences)
        assert np.abs(fr).max() <= sum(fric.parameters(e.joint)) * max(1.0, np.abs(np.gradient(
            log[f"true.q.{e.joint}"].to_numpy(), 1e-3)).max()) + 1e-12  # fmt: skip
    assert set(friction_run.sanity.friction_share) == {e.joint for e in model.elements if e.encoder}
    assert "friction share" in str(friction_run.sanity)


def test_friction_can_be_switched_off(model: cg.RobotModel) -> None:
    sc = bench.Scenario("still-short", "test", {"left": 0.0, "right": 0.0}, (0.03, 0.87, 0.05), duration=0.1,
                        settle=0.5, friction=False)  # fmt: skip
    run = bench.simulate(model, sc)
    assert not run.log.filter(like="true.fric.").to_numpy().any()
    assert not run.sanity.friction_share
    assert bench.simulate(model, sc, friction=True).log.filter(like="true.fric.").to_numpy().any()
    with pytest.raises(cg.InputError):
        bench.simulate(model, sc, friction=JointFriction(velocity_scale=0.0))


@pytest.mark.slow
def test_short_walk_lands_four_steps_forward(model: cg.RobotModel) -> None:
    """The registered walk (4 steps): every touchdown further forward, plates reading the weight
    in single stance, the swing plate ~0, the slip guard holding."""
    w = bench.SCENARIOS["walk"]
    run = bench.simulate(model, w, seed=1)
    log = run.log
    x_land = []
    for c in model.contact_names:
        flag = log[f"true.contact.{c}"].to_numpy().astype(int)
        for k in np.flatnonzero(np.diff(flag) > 0) + 1:
            x_land.append((log["time"][k], _sole_x(model, log, c, k + 100)))
    x_land.sort()
    assert len(x_land) >= 4
    assert np.all(np.diff([x for _, x in x_land]) > 0.1)  # each lands ahead of the previous one
    groups = bench.phase_groups(log, model.contact_names)
    single = groups["single stance"]
    assert single.sum() > 1000
    fz = (log["meas.left.Fz"] + log["meas.right.Fz"]).to_numpy()
    assert abs(fz[single].mean() - model.weight) < 5e-3 * model.weight
    ph = log.phase.to_numpy().astype(str)
    for side, other in (("left", "right"), ("right", "left")):
        sel = single & (ph == f"single_{other}")
        assert sel.any() and np.abs(log[f"meas.{side}.Fz"].to_numpy()[sel]).max() < 0.5
    assert {"double", "unloading_left", "single_right", "loading_left", "unloading_right", "single_left",
            "loading_right"} <= set(ph)  # fmt: skip


def _sole_x(model: cg.RobotModel, log, contact: str, k: int) -> float:
    """World x of a sole frame at log row ``k`` from the true kinematics."""
    import pinocchio as pin

    q = model.configuration(base=tuple(log[f"true.base.{a}"][k] for a in ("x", "z", "pitch")),
                            joints={j: log[f"true.q.{j}"][k] for j in model.joint_names})  # fmt: skip
    data = model.pin.createData()
    pin.framesForwardKinematics(model.pin, data, q)
    fid = next(c.frame_id for c in model.contacts if c.name == contact)
    return float(data.oMf[fid].translation[0])
