"""castigliano.export: OpenSim external loads (.mot + XML) and MCAP for Foxglove (docs/lab-data.md)."""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

import castigliano as cg
from castigliano import export
from castigliano.cli import app
from castigliano.export import R_OPENSIM_FROM_WORLD, export_mcap, export_opensim, mcap_topics
from tolerances import EXACT, rel_err


def read_mot(path: Path) -> tuple[dict[str, str], list[str], np.ndarray]:
    """A tiny .mot reader: the header lines (``key=value``; the first line is the name), the column
    labels and the data (rows, columns)."""
    lines = path.read_text().split("\n")
    header: dict[str, str] = {"name": lines[0]}
    i = 1
    while lines[i] != "endheader":
        key, _, value = lines[i].partition("=")
        header[key] = value
        i += 1
    labels = lines[i + 1].split("\t")
    rows = [ln for ln in lines[i + 2 :] if ln]
    data = np.array([[float(v) for v in ln.split("\t")] for ln in rows]).reshape(len(rows), len(labels))
    return header, labels, data


def mot_vectors(labels: list[str], data: np.ndarray, contact: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Force, point of application and torque of a contact, in OpenSim's ground axes, (rows, 3)."""
    col = {lab: k for k, lab in enumerate(labels)}
    f = data[:, [col[f"{contact}_force_v{a}"] for a in "xyz"]]
    p = data[:, [col[f"{contact}_force_p{a}"] for a in "xyz"]]
    t = data[:, [col[f"{contact}_torque_{a}"] for a in "xyz"]]
    return f, p, t


def planar_table(fx, fz, my, cop_x, *, method: str = "energy") -> pd.DataFrame:  # type: ignore[no-untyped-def]
    """A planar estimate table with one contact 'left' (and 'right' without contact)."""
    n = len(fz)
    return pd.DataFrame({
        "time": np.arange(n) * 0.001,
        f"{method}.left.Fx": np.asarray(fx, float), f"{method}.left.Fz": np.asarray(fz, float),
        f"{method}.left.My": np.asarray(my, float), f"{method}.left.cop_x": np.asarray(cop_x, float),
        f"{method}.right.Fx": np.zeros(n), f"{method}.right.Fz": np.zeros(n), f"{method}.right.My": np.zeros(n),
        f"{method}.right.cop_x": np.full(n, np.nan),
        f"{method}.status": np.ones(n, dtype=np.int64), f"{method}.ok": np.ones(n, dtype=bool),
    })  # fmt: skip


def test_axis_change_is_a_rotation() -> None:
    R = R_OPENSIM_FROM_WORLD
    assert np.array_equal(R @ R.T, np.eye(3)) and np.linalg.det(R) == 1.0  # handedness kept
    # forward stays forward, up (world z) is OpenSim's y, left (world y) is OpenSim's -z (z right)
    assert np.array_equal(R @ [1, 0, 0], [1, 0, 0])
    assert np.array_equal(R @ [0, 0, 1], [0, 1, 0])
    assert np.array_equal(R @ [0, 1, 0], [0, 0, -1])


def test_pure_vertical_force(tmp_path: Path) -> None:
    n = 5
    df = planar_table(np.zeros(n), np.full(n, 480.0), np.zeros(n), np.full(n, 0.12))
    res = export_opensim(df, tmp_path / "grf.mot")
    header, labels, data = read_mot(tmp_path / "grf.mot")
    assert header["name"] == "grf.mot" and header["version"] == "1" and header["inDegrees"] == "no"
    assert int(header["nRows"]) == data.shape[0] == n == res.rows
    assert int(header["nColumns"]) == len(labels) == data.shape[1] == 1 + 9 * 2 == res.columns
    assert labels[0] == "time" and np.array_equal(data[:, 0], df["time"].to_numpy())
    f, p, t = mot_vectors(labels, data, "left")
    assert np.array_equal(f, np.tile([0.0, 480.0, 0.0], (n, 1)))  # world +z is OpenSim +y
    assert np.array_equal(p, np.tile([0.12, 0.0, 0.0], (n, 1)))  # on the ground, CoP's y zero (planar)
    assert np.array_equal(t, np.zeros((n, 3)))  # planar: no free moment
    # the right foot carries nothing: zero force at the origin (it never had a CoP)
    f, p, t = mot_vectors(labels, data, "right")
    assert not f.any() and not p.any() and not t.any()
    assert res.zero_rows == {"left": 0, "right": n} and res.method == "energy" and not res.spatial


def test_point_height_from_the_tables_contact_points(tmp_path: Path) -> None:
    # the CoP lies on the horizontal plane through the contact point: its z is point.<c>.z, row by row
    df = planar_table([0.0, 10.0], [400.0, 380.0], [0.0, -4.0], [0.1, 0.11])
    df["point.left.x"], df["point.left.z"] = [0.1, 0.1], [0.031, 0.027]
    df["point.right.x"], df["point.right.z"] = [-0.1, -0.1], [0.2, 0.2]
    res = export_opensim(df, tmp_path / "grf.mot")
    _, labels, data = read_mot(tmp_path / "grf.mot")
    _, p, _ = mot_vectors(labels, data, "left")
    assert np.array_equal(p[:, 1], [0.031, 0.027]) and res.ground_height_m is None
    res = export_opensim(df, tmp_path / "grf2.mot", ground_height_m=0.005)  # declared: overrides the table
    _, labels, data = read_mot(tmp_path / "grf2.mot")
    _, p, _ = mot_vectors(labels, data, "left")
    assert np.array_equal(p[:, 1], [0.005, 0.005]) and res.ground_height_m == 0.005


def test_horizontal_force_with_an_offset_cop(tmp_path: Path) -> None:
    # the wrench at the contact point x_p = 0.2: Fx, Fz and My; the table's CoP x_p - My / Fz
    x_p, fx, fz, my = 0.2, 30.0, 400.0, -20.0
    cop = x_p - my / fz
    df = planar_table([fx], [fz], [my], [cop])
    export_opensim(df, tmp_path / "grf.mot", ground_height_m=0.0)
    _, labels, data = read_mot(tmp_path / "grf.mot")
    f, p, t = mot_vectors(labels, data, "left")
    assert np.array_equal(f[0], [fx, fz, 0.0]) and np.array_equal(p[0], [cop, 0.0, 0.0]) and not t.any()
    # the same wrench about the contact point, in OpenSim axes: (c - p) x F + T = R (0, My, 0)
    p_os = R_OPENSIM_FROM_WORLD @ [x_p, 0.0, 0.0]
    m_os = np.cross(p[0] - p_os, f[0]) + t[0]
    assert rel_err(m_os, R_OPENSIM_FROM_WORLD @ [0.0, my, 0.0]) < EXACT
    assert rel_err(m_os, [0.0, 0.0, -my]) < EXACT  # My about world +y is about OpenSim -z


def test_free_moment_and_lateral_cop_spatial(tmp_path: Path) -> None:
    # a spatial contact: a pure vertical torque Mz rides as the free moment about OpenSim's y
    df = pd.DataFrame({"time": [0.0, 0.01], "fused.l.Fx": [0.0, 0.0], "fused.l.Fy": [0.0, 0.0],
                       "fused.l.Fz": [300.0, 300.0], "fused.l.Mx": [0.0, 0.0], "fused.l.My": [0.0, 0.0],
                       "fused.l.Mz": [4.0, -2.5], "fused.l.cop_x": [0.1, 0.1], "fused.l.cop_y": [0.09, 0.09],
                       "fused.ok": [True, True]})  # fmt: skip
    res = export_opensim(df, tmp_path / "grf.mot", bodies="l=calcn_l")
    _, labels, data = read_mot(tmp_path / "grf.mot")
    f, p, t = mot_vectors(labels, data, "l")
    assert res.spatial and res.bodies == {"l": "calcn_l"}
    assert np.array_equal(t[:, 1], [4.0, -2.5]) and not t[:, [0, 2]].any()
    assert np.array_equal(p[0], [0.1, 0.0, -0.09])  # the CoP 9 cm to the left is 9 cm to OpenSim's -z


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    wrench=st.tuples(*(st.floats(-800, 800) for _ in range(6))),
    fz=st.floats(1.0, 2000.0),
    point=st.tuples(st.floats(-2, 2), st.floats(-1, 1), st.floats(-0.5, 0.5)),
)
def test_random_wrench_round_trips_through_the_mot(tmp_path: Path, wrench, fz, point) -> None:  # type: ignore[no-untyped-def]
    """A random spatial wrench at a random contact point -> table (its CoP as castigliano computes
    it) -> .mot -> back: the force and point exactly as rotated, and the mot's force at its point
    plus its free moment is the original wrench about the contact point."""
    fx, fy, _, mx, my, mz = wrench
    x_p, y_p, z_p = point
    cop = (x_p - my / fz, y_p + mx / fz)  # docs/conventions.md
    df = pd.DataFrame({"time": [0.0], "energy.c.Fx": [fx], "energy.c.Fy": [fy], "energy.c.Fz": [fz],
                       "energy.c.Mx": [mx], "energy.c.My": [my], "energy.c.Mz": [mz],
                       "energy.c.cop_x": [cop[0]], "energy.c.cop_y": [cop[1]]})  # fmt: skip
    mot = tmp_path / "w.mot"
    export_opensim(df, mot, bodies={"c": "calcn_r"}, ground_height_m=z_p)
    _, labels, data = read_mot(mot)
    f, p, t = mot_vectors(labels, data, "c")
    R = R_OPENSIM_FROM_WORLD
    assert np.array_equal(f[0], R @ [fx, fy, fz])  # bit for bit: the text is the shortest round trip
    assert np.array_equal(p[0], R @ [cop[0], cop[1], z_p])
    assert t[0, 0] == 0.0 and t[0, 2] == 0.0  # only a moment about the vertical (OpenSim's y)
    # the equivalent wrench about the contact point, back in the world's axes
    F, c, T = R.T @ f[0], R.T @ p[0], R.T @ t[0]
    m_p = np.cross(c - np.array(point), F) + T
    scale = np.linalg.norm(F) * np.linalg.norm(c - np.array(point)) + np.linalg.norm([mx, my, mz]) + 1.0
    assert np.max(np.abs(m_p - [mx, my, mz])) < EXACT * scale


def test_rows_without_contact_hold_the_point(tmp_path: Path) -> None:
    """No contact (CoP NaN), a NaN wrench (a row not estimated): zero force at a held point, the
    first point before the first loaded row, the last after the last one, and between two loaded
    rows the previous point over the first half of the gap, the next over the second (a tie: the
    previous); the same in blocks of any size."""
    nan = np.nan
    cop = [nan, nan, 0.10, 0.12, 0.13, nan, 0.15, nan, nan, nan, nan, nan, nan, 0.40, nan]
    fz = [0.4, 0.0, 300.0, 310.0, nan, 0.2, 320.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 290.0, 0.0]
    n = len(fz)
    df = planar_table(np.ones(n), fz, np.zeros(n), cop)
    df.loc[4, "energy.ok"] = False
    df.loc[4, "energy.status"] = int(cg.Status.BAD_INPUT)
    held = [0.10, 0.10, 0.10, 0.12, 0.12, 0.15, 0.15, 0.15, 0.15, 0.15, 0.40, 0.40, 0.40, 0.40, 0.40]
    for block_rows in (1, 3, 4, 100):
        res = export_opensim(df, tmp_path / "grf.mot", block_rows=block_rows)
        _, labels, data = read_mot(tmp_path / "grf.mot")
        f, p, t = mot_vectors(labels, data, "left")
        assert np.array_equal(p[:, 0], held), block_rows
        loaded = np.isfinite(cop) & np.isfinite(fz)
        assert np.array_equal(f[:, 1], np.where(loaded, fz, 0.0)) and np.array_equal(f[:, 0] != 0, loaded)
        assert np.isfinite(data).all() and not t.any()
        # the point moves only between two rows without force
        moves = np.flatnonzero(np.diff(p[:, 0]) != 0)
        assert all(f[i, 1] == 0 and f[i + 1, 1] == 0 for i in moves if not (loaded[i] and loaded[i + 1]))
        assert res.zero_rows["left"] == n - 4 and res.not_ok_rows == 1
    # a plate-like threshold: the light rows are unloaded too (row 13's 290 N is not)
    res = export_opensim(df, tmp_path / "grf.mot", min_force_n=305.0)
    _, labels, data = read_mot(tmp_path / "grf.mot")
    f, p, _ = mot_vectors(labels, data, "left")
    assert np.array_equal(np.flatnonzero(f[:, 1]), [3, 6]) and res.zero_rows["left"] == n - 2
    assert np.array_equal(p[:, 0], [0.12] * 5 + [0.15] * 10)  # gap 4..5: prev 0.12 / next 0.15 (row 5)


def test_external_loads_xml(tmp_path: Path) -> None:
    n = 3
    df = planar_table(np.zeros(n), np.full(n, 100.0), np.zeros(n), np.full(n, 0.0), method="fused")
    out = tmp_path / "osim"
    res = export_opensim(df, out / "grf.mot", bodies="left=toes_l,right=calcn_r", xml_path=tmp_path / "ext.xml")
    root = ET.parse(res.xml).getroot()  # well-formed
    assert root.tag == "OpenSimDocument" and res.xml == tmp_path / "ext.xml"
    loads = root.find("ExternalLoads")
    assert loads is not None
    datafile = loads.findtext("datafile")
    assert datafile is not None and (res.xml.parent / datafile).resolve() == (out / "grf.mot").resolve()
    header, labels, _ = read_mot(out / "grf.mot")
    forces = loads.findall("objects/ExternalForce")
    assert [e.get("name") for e in forces] == ["left", "right"]
    assert [e.findtext("applied_to_body") for e in forces] == ["toes_l", "calcn_r"]
    for e in forces:
        assert e.findtext("force_expressed_in_body") == "ground" == e.findtext("point_expressed_in_body")
        assert e.findtext("data_source_name") == header["name"]
        for tag in ("force_identifier", "point_identifier", "torque_identifier"):
            ident = e.findtext(tag)
            assert ident is not None
            # OpenSim takes the columns that start with the identifier: exactly three, x y z
            matched = [lab for lab in labels if lab.startswith(ident)]
            assert len(matched) == 3 and [m[-1] for m in matched] == ["x", "y", "z"], (tag, ident)
            assert matched[0].startswith(e.get("name", "?") + "_")


def test_method_choice(tmp_path: Path) -> None:
    df = planar_table([1.0], [100.0], [0.0], [0.0])
    other = planar_table([2.0], [200.0], [0.0], [0.0], method="fused").drop(columns="time")
    both = pd.concat([df, other], axis=1)
    assert export_opensim(both, tmp_path / "a.mot").method == "fused"  # the default prefers fused
    res = export_opensim(both, tmp_path / "a.mot", method="energy")
    _, labels, data = read_mot(tmp_path / "a.mot")
    assert res.method == "energy" and mot_vectors(labels, data, "left")[0][0, 1] == 100.0
    with pytest.raises(cg.InputError, match="unknown method 'enrgy'") as e:
        export_opensim(both, tmp_path / "a.mot", method="enrgy")
    assert e.value.parameter == "method" and "energy, fused" in str(e.value)
    with pytest.raises(cg.InputError, match="'pinv' is not in the table") as e:
        export_opensim(both, tmp_path / "a.mot", method="pinv")


def test_bad_input_is_refused(tmp_path: Path) -> None:
    df = planar_table([1.0, 1.0], [100.0, 100.0], [0.0, 0.0], [0.0, 0.0])
    mot = tmp_path / "grf.mot"
    # a log, not an estimate table
    log = pd.DataFrame({"time": [0.0, 0.01], "q.left_knee": [0.1, 0.1], "meas.left.Fz": [10.0, 10.0]})
    with pytest.raises(cg.LogError, match=r"no estimate columns .* time, q\.\*, meas\.\*"):
        export_opensim(log, mot)
    with pytest.raises(cg.InputError, match="unknown contact 'front'") as e:
        export_opensim(df, mot, bodies="front=calcn_l")
    assert e.value.parameter == "bodies"
    with pytest.raises(cg.InputError, match="expected contact=body"):
        export_opensim(df, mot, bodies="left:calcn_l")
    renamed = df.rename(columns=lambda c: c.replace(".right.", ".front."))
    with pytest.raises(cg.InputError, match=r"no OpenSim body for contact\(s\) front: name them, e.g. front=<body>"):
        export_opensim(renamed, mot)
    with pytest.raises(cg.LogError, match="centre of pressure") as e:
        export_opensim(df.drop(columns="energy.left.cop_x"), mot)
    assert e.value.column == "energy.left.cop_x"
    with pytest.raises(cg.InputError, match=r"must end in \.mot"):
        export_opensim(df, tmp_path / "grf.csv")
    back = df.copy()
    back["time"] = [0.0, 0.0]
    with pytest.raises(cg.LogError, match="increase strictly") as e:
        export_opensim(back, mot)
    assert e.value.column == "time" and e.value.row == 1
    back["time"] = [0.0, np.nan]
    with pytest.raises(cg.LogError, match="finite time") as e:
        export_mcap(back, tmp_path / "x.mcap")
    assert e.value.row == 1
    assert not mot.exists() and not list(tmp_path.glob("*.partial"))  # nothing half-written is left


# -- planar tables: the contacts' lateral position -------------------------------------------------------


def two_feet(n: int = 6) -> pd.DataFrame:
    """A planar table, both feet loaded (the right one only after row 2: its first rows hold a point)."""
    df = planar_table(np.full(n, 12.0), np.linspace(300.0, 350.0, n), np.full(n, 2.0), np.full(n, 0.05))
    df["energy.right.Fz"] = np.r_[np.zeros(2), np.full(n - 2, 180.0)]
    df["energy.right.cop_x"] = np.r_[np.full(2, np.nan), np.full(n - 2, 0.31)]
    return df


def test_planar_lateral_positions_given(tmp_path: Path) -> None:
    """--lateral: each foot's points of application at its world y (OpenSim z = -y); forces unchanged;
    the held points of the unloaded rows too; the frontal-plane moment about the origin is y × Fz."""
    df = two_feet()
    base = export_opensim(df, tmp_path / "a.mot")
    res = export_opensim(df, tmp_path / "b.mot", lateral="left=0.11,right=-0.09")
    assert res.lateral_m == {"left": 0.11, "right": -0.09} and res.lateral_source == {"left": "lateral", "right": "lateral"}
    assert not res.notes and "the CoP's world y: left +0.11 m (lateral), right -0.09 m (lateral)" in res.summary()
    _, labels, a = read_mot(tmp_path / "a.mot")
    _, _, b = read_mot(tmp_path / "b.mot")
    for c, y in res.lateral_m.items():
        fa, pa, ta = mot_vectors(labels, a, c)
        fb, pb, tb = mot_vectors(labels, b, c)
        assert np.array_equal(fa, fb) and np.array_equal(ta, tb) and np.array_equal(pa[:, :2], pb[:, :2])
        assert np.array_equal(pb[:, 2], np.full(len(df), -y))  # z_os = -y, on every row (held ones included)
        world = pb @ R_OPENSIM_FROM_WORLD  # back to world axes: the moment of the force about the world origin
        mx = np.cross(world, fb @ R_OPENSIM_FROM_WORLD)[:, 0]
        assert rel_err(mx, y * df[f"energy.{c}.Fz"].to_numpy()) < EXACT
    assert base.lateral_source == {"left": "unknown", "right": "unknown"}
    assert not mot_vectors(labels, a, "left")[1][:, 2].any()


def test_planar_lateral_positions_from_the_model(tmp_path: Path) -> None:
    from castigliano.exo2d import geometry

    model = cg.load_model("exo2d")
    half = geometry(model.spec["exo2d"]).hip_half_width  # the builder puts each leg at y = +/- hip_half_width
    assert export.model_lateral_positions(model) == pytest.approx({"left": half, "right": -half}, abs=EXACT)
    df = two_feet()
    df.attrs["model"] = "exo2d"
    res = export_opensim(df, tmp_path / "m.mot", model="exo2d")
    assert res.lateral_source == {"left": "model exo2d", "right": "model exo2d"} and not res.notes
    _, labels, data = read_mot(tmp_path / "m.mot")
    assert rel_err(mot_vectors(labels, data, "left")[1][:, 2], np.full(len(df), -half)) < EXACT
    # --lateral overrides the model per contact
    res = export_opensim(df, tmp_path / "o.mot", model=model, lateral={"right": -0.2})
    assert res.lateral_m == pytest.approx({"left": half, "right": -0.2}, abs=EXACT)
    assert res.lateral_source == {"left": "model exo2d", "right": "lateral"}
    # a model other than the table's is said
    df.attrs["model"] = "mirad"
    assert any("estimated with model 'mirad'" in n for n in export_opensim(df, tmp_path / "n.mot", model=model).notes)
    # a sole off its frame's axis: the middle of its width (a model file)
    from castigliano.modelfile import builtin_model_path

    text = builtin_model_path("exo2d").read_text()
    sole = "sole = [[-0.07, -0.05], [0.19, -0.05], [0.19, 0.05], [-0.07, 0.05]]"
    assert text.count(sole) == 2
    (tmp_path / "wide.toml").write_text(text.replace(sole, "sole = [[-0.07, 0.0], [0.19, 0.0], [0.19, 0.08], [-0.07, 0.08]]", 1))
    assert export.model_lateral_positions(tmp_path / "wide.toml") == pytest.approx({"left": half + 0.04, "right": -half},
                                                                                   abs=EXACT)  # fmt: skip


def test_planar_lateral_position_unknown_is_said(tmp_path: Path) -> None:
    res = export_opensim(two_feet(), tmp_path / "u.mot", lateral="left=0.1")
    assert res.lateral_source == {"left": "lateral", "right": "unknown"}
    note = next(n for n in res.notes if "no lateral position" in n)
    assert "for right;" in note and "--lateral right=-0.1" in note and "note: planar table" in res.summary()


def test_lateral_position_errors(tmp_path: Path) -> None:
    df = two_feet()
    mot = tmp_path / "e.mot"
    for bad, text in (("left:0.1", "expected contact=y"), ("front=0.1", "unknown contact 'front'"),
                      ("left=nan", "finite number"), ("left=x", "finite number"), ("left=0.1,left=0.2", "twice")):
        with pytest.raises(cg.InputError, match=text) as e:
            export_opensim(df, mot, lateral=bad)
        assert e.value.parameter == "lateral"
    spatial = df.assign(**{"energy.left.Fy": 0.0, "energy.left.cop_y": 0.02})
    with pytest.raises(cg.InputError, match="spatial table") as e:
        export_opensim(spatial, mot, lateral="left=0.1")
    assert e.value.parameter == "lateral" and not mot.exists()


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.text(alphabet="leftrighn=,.-+0123456789e xa", max_size=30))
def test_lateral_parser_only_raises_input_errors(text: str) -> None:
    try:
        out = export.parse_lateral(text, ["left", "right"])
    except cg.InputError as e:
        assert e.parameter == "lateral"
        return
    assert set(out) <= {"left", "right"} and all(np.isfinite(v) for v in out.values())


def test_cli_export_lateral(tmp_path: Path) -> None:
    cg.io.write_table(two_feet(), tmp_path / "est.parquet")
    args = ["export", str(tmp_path / "est.parquet"), "--opensim", str(tmp_path / "grf.mot")]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    assert "note: planar table: no lateral position for left, right" in res.output
    res = CliRunner().invoke(app, [*args, "--lateral", "left=0.1,right=-0.1"])
    assert res.exit_code == 0 and "left +0.1 m (lateral), right -0.1 m (lateral)" in res.output, res.output
    res = CliRunner().invoke(app, [*args, "--model", "exo2d"])
    assert res.exit_code == 0 and "left +0.16 m (model exo2d)" in res.output, res.output
    res = CliRunner().invoke(app, ["export", str(tmp_path / "est.parquet"), "--mcap", str(tmp_path / "a.mcap"),
                                   "--lateral", "left=0.1"])  # fmt: skip
    assert isinstance(res.exception, cg.InputError) and res.exception.parameter == "lateral"


# -- MCAP -------------------------------------------------------------------------------------------


def rich_table(n: int = 23) -> pd.DataFrame:
    """An estimate table with every kind of column: two methods (fused with stds), references,
    inputs, ints, bools, strings, NaN rows."""
    rng = np.random.default_rng(3)
    cols: dict[str, object] = {"time": 0.5 + np.arange(n) / 1000.0, "signal_flags": rng.integers(0, 8, n)}
    for src in ("fused", "pinv", "meas", "true"):
        for c in ("left", "right"):
            for k in ("Fx", "Fz", "My", "cop_x"):
                cols[f"{src}.{c}.{k}"] = rng.normal(0, 100, n)
        if src == "fused":
            for c in ("left", "right"):
                for k in ("Fx", "Fz", "My"):
                    cols[f"fused.{c}.{k}_std"] = rng.uniform(0, 5, n)
        for j in ("left_knee", "right_knee"):
            cols[f"{src}.tau.{j}"] = rng.normal(0, 10, n)
    for m in ("fused", "pinv"):
        cols[f"{m}.status"] = rng.integers(0, 1 << 12, n)
        cols[f"{m}.ok"] = rng.random(n) > 0.3
    cols["fused.chi2"] = rng.random(n)
    cols["q.left_knee"] = rng.normal(0, 1, n)
    cols["contact.left.p"] = rng.random(n)
    cols["contact_mode"] = rng.choice(["left+right", "left", 'odd "quoted"\tname', "none"], n)
    cols["phase"] = rng.choice(["settle", "shift"], n)
    df = pd.DataFrame(cols)
    df.loc[[r for r in (2, 3, 11) if r < n], "fused.left.Fz"] = np.nan
    df.loc[5 % n, [c for c in df.columns if c.startswith("pinv.") and df[c].dtype == float]] = np.nan
    df.loc[7 % n, "true.right.cop_x"] = np.inf  # not JSON: written as null
    return df


def read_mcap(path: Path) -> tuple[dict[str, list], dict[str, dict], dict[str, tuple[str, str]]]:
    """Messages per topic (log_time, decoded JSON), the schemas per topic and the encodings."""
    from mcap.reader import make_reader

    msgs: dict[str, list] = {}
    schemas: dict[str, dict] = {}
    enc: dict[str, tuple[str, str]] = {}
    last = -1
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            assert message.log_time >= last and message.publish_time == message.log_time
            last = message.log_time
            msgs.setdefault(channel.topic, []).append((message.log_time, json.loads(message.data)))
            schemas[channel.topic] = json.loads(schema.data)
            enc[channel.topic] = (schema.encoding, channel.message_encoding)
    return msgs, schemas, enc


def _get(obj: dict, path: tuple[str, ...]) -> object:
    for k in path:
        obj = obj[k]  # type: ignore[assignment]
    return obj


def test_mcap_equals_the_table(tmp_path: Path) -> None:
    df = rich_table()
    res = export_mcap(df, tmp_path / "est.mcap", block_rows=7)  # blocks of 7 rows: 4 blocks
    msgs, schemas, enc = read_mcap(tmp_path / "est.mcap")
    topics = mcap_topics(list(df.columns))
    assert res.topics == tuple(t.topic for t in topics) and set(msgs) == set(res.topics)
    assert res.messages == len(df) * len(topics) == sum(len(v) for v in msgs.values())
    for expected in ("/castigliano/fused/left/wrench", "/castigliano/fused/left/wrench_std", "/castigliano/fused/tau",
                     "/castigliano/fused/status", "/castigliano/status", "/castigliano/meas/right/wrench",
                     "/castigliano/true/tau", "/castigliano/q", "/castigliano/contact/left"):  # fmt: skip
        assert expected in msgs, expected
    assert all(e == ("jsonschema", "json") for e in enc.values())
    ns = np.round(df["time"].to_numpy() * 1e9).astype(np.int64)
    seen: list[str] = []
    for tp in topics:
        rows = msgs[tp.topic]
        assert [r[0] for r in rows] == ns.tolist()  # log times in ns, one message per row
        props = schemas[tp.topic]["properties"]
        for path, col in tp.fields:
            schema_path = [x for k in path[:-1] for x in (k, "properties")]
            assert _get(props, (*schema_path, path[-1])) is not None
            got = [_get(r[1], path) for r in rows]
            if col is None:  # a planar table's missing component
                assert got == [0] * len(df)
                continue
            seen.append(col)
            want = df[col]
            if want.dtype == float:
                arr = np.array([np.nan if v is None else v for v in got], dtype=float)
                w = want.to_numpy()
                w = np.where(np.isfinite(w), w, np.nan)  # inf is not JSON: null
                assert np.array_equal(arr, w, equal_nan=True), col  # bit for bit: EXACT holds a fortiori
            else:
                assert got == want.tolist(), col
    assert sorted(seen) == sorted(df.columns)  # every column once
    fw = msgs["/castigliano/fused/left/wrench"][0][1]
    assert set(fw) == {"force", "torque", "cop"} and fw["force"]["y"] == 0 and set(fw["cop"]) == {"x"}
    assert fw["force"]["z"] == df["fused.left.Fz"][0] and fw["torque"]["y"] == df["fused.left.My"][0]
    assert set(msgs["/castigliano/fused/left/wrench_std"][0][1]["force"]) == {"x", "z"}


def test_mcap_from_a_parquet_file_streams_the_same(tmp_path: Path) -> None:
    df = rich_table(40)
    df.attrs = {"weight": 482.6, "model": "exo2d"}
    cg.io.write_table(df, tmp_path / "est.parquet")
    export_mcap(tmp_path / "est.parquet", tmp_path / "a.mcap", block_rows=9)
    export_mcap(df, tmp_path / "b.mcap", block_rows=1000)
    a, b = read_mcap(tmp_path / "a.mcap"), read_mcap(tmp_path / "b.mcap")
    assert a[0] == b[0] and a[1] == b[1]  # the same messages and schemas, whatever the blocks
    from mcap.reader import make_reader

    with open(tmp_path / "a.mcap", "rb") as f:
        meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    assert meta["castigliano"]["source"] == "est.parquet" and meta["castigliano"]["model"] == "exo2d"
    assert json.loads(meta["castigliano"]["weight"]) == 482.6


def test_mcap_topic_selection(tmp_path: Path) -> None:
    df = rich_table(5)
    res = export_mcap(df, tmp_path / "x.mcap", topics="/castigliano/fused/*, /castigliano/status")
    msgs, _, _ = read_mcap(tmp_path / "x.mcap")
    want = [t.topic for t in mcap_topics(list(df.columns)) if t.topic.startswith("/castigliano/fused/")]
    assert set(msgs) == set(res.topics) == {*want, "/castigliano/status"} and res.messages == 5 * len(res.topics)
    with pytest.raises(cg.InputError, match=r"'/castigliano/enrgy/\*' matches no topic") as e:
        export_mcap(df, tmp_path / "x.mcap", topics=["/castigliano/enrgy/*"])
    assert e.value.parameter == "topics"


def test_mcap_missing_extra(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    import sys

    monkeypatch.setitem(sys.modules, "mcap.writer", None)
    with pytest.raises(cg.MissingExtraError, match=r"pip install 'castigliano\[mcap\]'"):
        export_mcap(rich_table(3), tmp_path / "x.mcap")


def test_mcap_refuses_negative_time(tmp_path: Path) -> None:
    df = rich_table(4)
    df["time"] = df["time"] - 0.502
    with pytest.raises(cg.LogError, match="negative") as e:
        export_mcap(df, tmp_path / "x.mcap")
    assert e.value.column == "time" and e.value.row == 0 and not (tmp_path / "x.mcap").exists()


# -- the command line on a real estimate table --------------------------------------------------------


def test_cli_export_of_an_estimate(tmp_path: Path) -> None:
    from test_pipeline import handwritten_csv

    model = cg.load_model("exo2d")
    handwritten_csv(model, tmp_path / "log.csv", rows=60)
    res = CliRunner().invoke(app, ["estimate", str(tmp_path / "log.csv"), "-o", str(tmp_path / "est.parquet")])
    assert res.exit_code == 0, res.output
    res = CliRunner().invoke(app, ["export", str(tmp_path / "est.parquet"), "--opensim", str(tmp_path / "grf.mot"),
                                   "--mcap", str(tmp_path / "est.mcap"), "--method", "energy"])  # fmt: skip
    assert res.exit_code == 0, res.output
    assert "OpenSim external loads from energy: 60 rows x 19 columns" in res.output and "MCAP: 60 rows" in res.output
    est = cg.io.read_log(tmp_path / "est.parquet")
    _, labels, data = read_mot(tmp_path / "grf.mot")
    fz = sum(mot_vectors(labels, data, c)[0][:, 1] for c in ("left", "right"))
    assert rel_err(fz, np.full(60, model.weight)) < 1e-6  # a static stance: the weight (as in test_pipeline)
    assert np.array_equal(mot_vectors(labels, data, "right")[1][:, 0], est["energy.right.cop_x"].to_numpy())
    assert (tmp_path / "grf.xml").is_file() and (tmp_path / "est.mcap").stat().st_size > 0
    # no output asked for; a method or bodies without --opensim
    res = CliRunner().invoke(app, ["export", str(tmp_path / "est.parquet")])
    assert isinstance(res.exception, cg.InputError) and res.exception.parameter == "opensim"
    res = CliRunner().invoke(app, ["export", str(tmp_path / "est.parquet"), "--mcap", str(tmp_path / "b.mcap"),
                                   "--bodies", "left=calcn_l"])  # fmt: skip
    assert isinstance(res.exception, cg.InputError) and res.exception.parameter == "bodies"


def test_csv_estimate_table(tmp_path: Path) -> None:
    df = planar_table([3.0, 4.0], [100.0, 200.0], [1.0, 2.0], [0.3, 0.4])
    cg.io.write_table(df, tmp_path / "est.csv")
    export_opensim(tmp_path / "est.csv", tmp_path / "a.mot")
    export_opensim(df, tmp_path / "b.mot")
    a, b = ((tmp_path / n).read_text().split("\n", 1) for n in ("a.mot", "b.mot"))
    assert a[0] == "a.mot" and a[1] == b[1]  # the same rows from the CSV as from the table
    with pytest.raises(cg.LogError, match="no such file"):
        export_opensim(tmp_path / "missing.parquet", tmp_path / "c.mot")
    assert export.DEFAULT_BODIES == {"left": "calcn_l", "right": "calcn_r"}
