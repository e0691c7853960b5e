"""The 3D view (castigliano.view, `castigliano view`): the scene of an estimate table and its recording."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pinocchio as pin
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

import castigliano as cg
from castigliano import view
from castigliano.cli import app
from castigliano.io import write_table
from castigliano.pipeline import estimate_log, state_columns, state_configurations, state_names
from conftest import stance_q
from test_pipeline import weight_shift_log
from tolerances import EXACT, SOLVER, rel_err

needs_viser = pytest.mark.skipif(
    __import__("importlib").util.find_spec("viser") is None,
    reason="viser is not installed (extra: pip install 'castigliano[view]')",
)


def _log_with_plates(model: cg.RobotModel) -> pd.DataFrame:
    log = weight_shift_log(model).drop(columns=["base.x", "base.z"])  # the base from the stance feet (odometry)
    for c in model.contact_names:
        for k in model.wrench_components:
            log[f"meas.{c}.{k}"] = 0.0
        log[f"meas.{c}.Fz"] = 0.5 * model.weight
    log["meas.left.My"] = -0.02 * 0.5 * model.weight  # the plate's CoP 2 cm ahead of the left contact point
    return log


@pytest.fixture(scope="module")
def run(model: cg.RobotModel):  # type: ignore[no-untyped-def]
    """A 2 s weight shift (200 Hz) estimated with energy and pinv, plates at half the weight each."""
    log = _log_with_plates(model)
    return log, estimate_log(log, model, "energy,pinv")


@pytest.fixture(scope="module")
def scene(model: cg.RobotModel, run) -> view.ViewScene:  # type: ignore[no-untyped-def]
    return view.build_scene(model, run[1].table)


def _world_frame(model: cg.RobotModel, q: np.ndarray, frame: str) -> pin.SE3:
    d = model.pin.createData()
    pin.forwardKinematics(model.pin, d, q)
    return pin.updateFramePlacement(model.pin, d, model.pin.getFrameId(frame))


# -- the state.* columns ---------------------------------------------------------------------------


def test_the_estimate_table_carries_the_configurations_the_estimators_used(model: cg.RobotModel, run) -> None:  # type: ignore[no-untyped-def]
    _, r = run
    assert [c for c in r.table.columns if c.startswith("state.")] == list(state_names(model))
    Q = state_configurations(model, r.table)
    assert np.array_equal(Q, r.signals.Q)  # the odometry's base and pelvis slides, bit for bit
    assert np.ptp(r.table["state.q.left_pelvis_x"]) > 0  # the slides at their estimated deflections, not zero


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(-3.0, 3.0, allow_nan=False), min_size=13, max_size=13), st.integers(1, 4))
def test_state_columns_round_trip(model: cg.RobotModel, values: list[float], n: int) -> None:
    Q = np.tile(np.array(values), (n, 1))
    back = state_configurations(model, pd.DataFrame(state_columns(model, Q)))
    assert rel_err(back, Q) <= EXACT


# -- the scene -------------------------------------------------------------------------------------


def test_the_scene_has_every_link_the_sources_and_their_cops(model: cg.RobotModel, scene: view.ViewScene) -> None:
    names = {b.name for b in scene.bodies}
    links = {f.name for f in model.pin.frames if f.type == pin.FrameType.BODY and f.name.endswith(("thigh", "shank"))}
    assert links <= names and {"pelvis", "payload", "left_foot", "right_foot", "sole/left", "sole/right"} <= names
    src = {b.name: b.source for b in scene.bodies}
    assert src["left_thigh"] == "capsules" and src["payload"] == "inertia" and src["sole/left"] == "sole"
    assert scene.methods == ("energy", "pinv") and scene.reference == "meas" and scene.states == "table"
    assert {(t.source, t.contact) for t in scene.tracks} == {
        (s, c) for s in ("energy", "pinv", "meas") for c in ("left", "right")
    }
    S = len(scene.time)
    assert scene.position.shape == (S, len(scene.bodies), 3) and scene.wxyz.shape == (S, len(scene.bodies), 4)
    assert np.allclose(np.linalg.norm(scene.wxyz, axis=-1), 1.0, atol=EXACT)
    # the plates' CoP: 2 cm ahead of the left contact point (My = -0.02 Fz), on its horizontal plane
    t = scene.track("meas", "left")
    assert rel_err(t.cop[:, 0] - t.point[:, 0], np.full(S, 0.02)) < EXACT * 1e3
    assert np.array_equal(t.cop[:, 2], t.point[:, 2])


def test_body_poses_follow_the_configurations(model: cg.RobotModel, run, scene: view.ViewScene) -> None:  # type: ignore[no-untyped-def]
    Q = run[1].signals.Q
    i = [b.name for b in scene.bodies].index("left_shank")
    for row in (0, 137, len(Q) - 1):
        M = _world_frame(model, Q[row], "left_shank")
        assert rel_err(scene.position[row, i], M.translation) < EXACT * 1e3
        w, x, y, z = scene.wxyz[row, i]
        assert rel_err(pin.Quaternion(w, x, y, z).toRotationMatrix(), M.rotation) < EXACT * 1e3


def test_an_arrow_is_the_wrench_in_world_axes_from_its_cop(model: cg.RobotModel) -> None:
    """A known wrench on each foot: the arrow is force_scale * (Fx, 0, Fz) from x_cop = x_p - My/Fz (REP-103:
    x forward, y left, z up; the left foot at +y)."""
    q = stance_q(model, (0.1, 0.86, 0.05), 0.0, 0.3)  # right foot 0.3 m ahead
    n = 3
    cols = {"time": np.arange(n) * 0.01, **state_columns(model, np.tile(q, (n, 1)))}
    wrench = {"left": (30.0, 200.0, -4.0), "right": (-30.0, 280.0, 8.4)}
    for c, (fx, fz, my) in wrench.items():
        cols |= {f"energy.{c}.Fx": fx, f"energy.{c}.Fz": fz, f"energy.{c}.My": my}
    cols["energy.status"] = 0
    sc = view.build_scene(model, pd.DataFrame(cols), force_scale=2e-3, spacing=0.0, reference="meas")
    assert sc.reference is None and any("no meas.*" in note for note in sc.notes)
    for c, (fx, fz, my) in wrench.items():
        p = _world_frame(model, q, f"{c}_sole").translation
        tail, head = sc.arrow("energy", c, 1)
        assert rel_err(head - tail, 2e-3 * np.array([fx, 0.0, fz])) < EXACT
        assert rel_err(tail, p + np.array([-my / fz, 0.0, 0.0])) < EXACT
        assert (head - tail)[2] > 0  # Fz > 0 pushes the foot up: the arrow points up
    assert _world_frame(model, q, "left_sole").translation[1] > 0 > _world_frame(model, q, "right_sole").translation[1]
    assert sc.track("energy", "right").point[0, 0] - sc.track("energy", "left").point[0, 0] == pytest.approx(0.3)


def test_unloaded_contacts_and_spacing(model: cg.RobotModel) -> None:
    q = stance_q(model, (0.0, 0.88, 0.0), 0.0, 0.0)
    cols = {"time": [0.0, 0.01], **state_columns(model, np.tile(q, (2, 1)))}
    for m, fz in (("energy", [300.0, 0.5]), ("pinv", [300.0, np.nan])):
        for c in model.contact_names:
            cols |= {f"{m}.{c}.Fx": [0.0, 0.0], f"{m}.{c}.Fz": fz, f"{m}.{c}.My": [0.0, 0.0]}
        cols[f"{m}.ok"] = [True, True]
    sc = view.build_scene(model, pd.DataFrame(cols), spacing=0.05)
    e, p = sc.track("energy", "left"), sc.track("pinv", "left")
    assert p.tail[0, 1] - e.tail[0, 1] == pytest.approx(0.05) and p.tail[0, 0] == e.tail[0, 0]
    assert np.isnan(e.cop[1]).all() and np.array_equal(e.tail[1], e.point[1] + e.offset)  # 0.5 N: no CoP
    assert sc.arrow("pinv", "left", 1) is None  # NaN wrench: no arrow


def test_urdf_visuals_are_drawn_where_present(tmp_path) -> None:  # type: ignore[no-untyped-def]
    trimesh = pytest.importorskip("trimesh", reason="trimesh comes with the view extra (viser)")
    from biped import biped_urdf, stance_configuration, write_biped

    path = write_biped(tmp_path)
    (tmp_path / "meshes").mkdir()
    trimesh.creation.box(extents=(0.2, 0.1, 0.04)).export(tmp_path / "meshes" / "foot.stl")
    urdf = biped_urdf().replace(
        '<link name="left_foot">',
        '<link name="left_foot"><visual><origin xyz="0.05 0 -0.06" rpy="0 0 0"/><geometry>'
        '<mesh filename="meshes/foot.stl" scale="1 1 1"/></geometry></visual>',
    ).replace('<link name="right_foot">', '<link name="right_foot"><visual><geometry><box size="0.2 0.1 0.04"/>'
              "</geometry></visual><visual><geometry><mesh filename=\"package://nowhere/x.stl\"/></geometry></visual>")
    (tmp_path / "biped.urdf").write_text(urdf)
    model = cg.load_model(path)
    q = stance_configuration(model, knee=0.5)
    cols = {"time": [0.0, 0.01], **state_columns(model, np.tile(q, (2, 1)))}
    for c in model.contact_names:
        cols |= {f"energy.{c}.{k}": [0.0, 0.0] for k in model.wrench_components}
        cols |= {f"energy.{c}.Fz": [250.0, 250.0], f"energy.{c}.Mx": [5.0, 5.0]}
    cols["energy.status"] = [0, 0]
    sc = view.build_scene(model, pd.DataFrame(cols))
    bodies = {b.name: b for b in sc.bodies}
    foot = bodies["left_foot"]
    assert foot.source == "urdf"
    assert np.allclose(foot.vertices.min(axis=0), [-0.05, -0.05, -0.08]) and np.allclose(
        foot.vertices.max(axis=0), [0.15, 0.05, -0.04]
    )
    assert bodies["right_foot"].source != "urdf"  # one visual not found: simple shapes, said in a note
    assert any("package://nowhere/x.stl" in n for n in sc.notes)
    t = sc.track("energy", "left")  # spatial: y_cop = y_p + Mx / Fz, no side-by-side offset
    assert rel_err(t.cop[0, 1], t.point[0, 1] + 5.0 / 250.0) < EXACT and not t.offset.any()


# -- errors ----------------------------------------------------------------------------------------


def test_missing_columns_are_named(model: cg.RobotModel, run) -> None:  # type: ignore[no-untyped-def]
    table = run[1].table
    with pytest.raises(cg.LogError) as e:
        view.build_scene(model, table.drop(columns=["state.base.x"]))
    assert e.value.column == "state.base.x" and "input log" in str(e.value)
    with pytest.raises(cg.LogError) as e:
        view.build_scene(model, table.drop(columns=["energy.left.My"]), methods=["energy"])
    assert e.value.column == "energy.left.My" and "pinv" in str(e.value)
    with pytest.raises(cg.LogError) as e:
        view.build_scene(model, table.drop(columns=["time"]))
    assert e.value.column == "time"
    with pytest.raises(cg.LogError) as e:
        view.build_scene(model, table[["time", *state_names(model)]])
    assert "no method" in str(e.value)
    with pytest.raises(cg.InputError) as e:
        view.build_scene(model, table, force_scale=-1.0)
    assert e.value.parameter == "force_scale"
    with pytest.raises(cg.InputError):
        view.build_scene(model, table, reference="plates")


def test_the_input_log_rebuilds_the_estimators_configurations(model: cg.RobotModel, run) -> None:  # type: ignore[no-untyped-def]
    log, r = run
    bare = r.table.drop(columns=list(state_names(model)))
    sc = view.build_scene(model, bare, log=log)
    assert sc.states == "log"
    assert rel_err(sc.position, view.build_scene(model, r.table).position) < SOLVER
    with pytest.raises(cg.LogError) as e:
        view.build_scene(model, bare, log=log.iloc[:-1])
    assert "rows" in str(e.value)
    shifted = log.copy()
    shifted.loc[5, "time"] += 1e-4
    with pytest.raises(cg.LogError) as e:
        view.build_scene(model, bare, log=shifted)
    assert e.value.row == 5


# -- the recording (viser) -------------------------------------------------------------------------


@needs_viser
def test_save_writes_a_recording_that_loads_back(scene: view.ViewScene, tmp_path) -> None:  # type: ignore[no-untyped-def]
    for name in ("view.html", "view.viser"):
        out = view.show(scene, save=tmp_path / name, fps=20.0)
        rec = view.load_recording(out)
        span = scene.time[-1] - scene.time[0]
        assert abs(rec["durationSeconds"] - span) <= 1.0 / 20.0
        names = {m[1].get("name") for m in rec["messages"]}
        assert {"/robot/left_thigh", "/forces/energy/left", "/forces/meas/right", "/cop/pinv/left"} <= names
        moves = [m for m in rec["messages"] if m[1]["type"] == "SetPositionMessage" and m[1]["name"] == "/robot/pelvis"]
        assert len(moves) >= 10 and moves[-1][0] > moves[0][0]
    with pytest.raises(cg.LogError):
        view.load_recording(tmp_path / "none.html") if (tmp_path / "none.html").write_text("<html/>") else None
    with pytest.raises(cg.InputError):
        view.show(scene, save=tmp_path / "view.png")


@needs_viser
def test_cli_view_saves_the_html(model: cg.RobotModel, run, tmp_path) -> None:  # type: ignore[no-untyped-def]
    est = write_table(run[1].table, tmp_path / "est.parquet")
    out = tmp_path / "view.html"
    res = CliRunner().invoke(app, ["view", str(est), "--model", "exo2d", "--save", str(out), "--method", "energy"])
    assert res.exit_code == 0, res.output
    assert "wrote" in res.output and out.stat().st_size > 800_000  # the viewer itself is ~0.8 MB
    names = {m[1].get("name") for m in view.load_recording(out)["messages"]}
    assert "/forces/energy/left" in names and "/forces/pinv/left" not in names and "/forces/meas/left" in names


@needs_viser
def test_serve_answers_http(scene: view.ViewScene, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    import urllib.request

    shown: list[int] = []
    at = view._Drawn.at
    monkeypatch.setattr(view._Drawn, "at", lambda self, row: (shown.append(row), at(self, row)))
    server = view.show(scene, serve=True, port=18480, block=False, start=0.5)
    assert shown == [int(np.searchsorted(scene.time, 0.5))]  # the live view opens at --start
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{server.get_port()}/", timeout=10) as r:
            assert r.status == 200 and b"<html" in r.read(2000).lower()
    finally:
        server.stop()


def test_a_missing_viser_names_the_extra(scene: view.ViewScene, tmp_path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    monkeypatch.setitem(__import__("sys").modules, "viser", None)  # import viser raises ImportError
    with pytest.raises(cg.MissingExtraError) as e:
        view.show(scene, save=tmp_path / "v.html")
    assert e.value.extra == "view" and "castigliano[view]" in str(e.value)
    assert not (tmp_path / "v.html").exists()
