"""Model files: the built-in exo2d, the format's errors, property-based fuzzing of tables."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import castigliano as cg
from castigliano.modelfile import law_from_spec, model_from_spec


def test_exo2d_loads(model: cg.RobotModel) -> None:
    assert model.base == "planar"
    assert model.n_base == 3
    assert model.wrench_components == ("Fx", "Fz", "My")
    assert model.contact_names == ("left", "right")
    assert len(model.elements) == 10
    kinds = {e.joint: e.kind for e in model.elements}
    assert kinds["left_knee"] == "rotational" and kinds["right_pelvis_z"] == "translational"
    assert not any(e.encoder for e in model.elements if "pelvis" in e.joint)


def test_exo2d_mass_is_the_sum_of_the_model_file(model: cg.RobotModel) -> None:
    s = model.spec["exo2d"]
    per_leg = sum(s[k]["mass"] for k in ("slider", "hip_bracket", "thigh", "shank", "foot"))
    total = s["pelvis"]["mass"] + s["payload"]["mass"] + 2 * per_leg
    assert model.total_mass == pytest.approx(total, rel=1e-12)
    exo = total - s["payload"]["mass"]
    assert 25.0 <= exo <= 35.0  # the realistic range for the exoskeleton itself


def test_exo2d_laws_are_stiffening_sea_springs(model: cg.RobotModel) -> None:
    for e in model.elements:
        if e.kind == "rotational":
            assert isinstance(e.law, cg.CubicLaw)
            k0, k1, k2, k3 = e.law.k
            assert 100 <= k1 <= 1000 and k3 > 0
        assert e.source, f"{e.joint} has no source note"


def test_contact_frames_are_on_the_soles(model: cg.RobotModel) -> None:
    import pinocchio as pin

    from conftest import stance_q

    q = stance_q(model, (0.0, 0.9, 0.0), -0.1, 0.2)
    data = model.pin.createData()
    pin.framesForwardKinematics(model.pin, data, q)
    for c, x in zip(model.contacts, (-0.1, 0.2)):
        p = data.oMf[c.frame_id].translation
        assert p[0] == pytest.approx(x, abs=1e-12) and p[2] == pytest.approx(0.0, abs=1e-12)
        assert np.allclose(data.oMf[c.frame_id].rotation, np.eye(3), atol=1e-12)


def test_load_from_file_and_unknown_builtin(tmp_path: Path) -> None:
    path = cg.modelfile.builtin_model_path("exo2d")
    m = cg.load_model(path)
    assert m.source == path
    with pytest.raises(cg.ModelError, match="not found"):
        cg.load_model(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[model\nname=")
    with pytest.raises(cg.ModelError, match="not valid TOML"):
        cg.load_model(bad)


def _mutate(spec: dict, fn) -> dict:  # type: ignore[no-untyped-def]
    s = copy.deepcopy(spec)
    fn(s)
    return s


@pytest.mark.parametrize(
    ("mutation", "error", "where"),
    [
        (lambda s: s["compliance"][0].update(joint="left_elbow"), cg.UnknownNameError, "compliance.left_elbow.joint"),
        (lambda s: s["contact"][0].update(frame="left_toe"), cg.UnknownNameError, "contact.left.frame"),
        (lambda s: s["exo2d"]["thigh"].pop("mass"), cg.ModelError, "exo2d.thigh.mass"),
        (lambda s: s["exo2d"]["shank"].update(mass=-3.0), cg.ModelError, "exo2d.shank.mass"),
        (lambda s: s["exo2d"]["foot"].update(inertia=[0.1, -0.1, 0.1]), cg.ModelError, "exo2d.foot.inertia"),
        (
            lambda s: s["compliance"][0].update(k=[0.0, 300.0, 0.0, -20000.0]),
            cg.NonMonotoneLawError,
            "compliance.left_hip",
        ),
        (lambda s: s["compliance"][1].update(k=[0.0, -300.0, 0.0, 100.0]), cg.ModelError, "compliance.left_knee.k"),
        (lambda s: s["compliance"][6].update(stiffness=0.0), cg.ModelError, "compliance.left_pelvis_x.stiffness"),
        (lambda s: s["compliance"][2].update(law="quintic"), cg.ModelError, "compliance.left_ankle.law"),
        (lambda s: s["compliance"][2].update(stifness=3.0), cg.ModelError, "compliance.left_ankle"),
        (lambda s: s["model"].update(base="3d"), cg.ModelError, "model.base"),
        (lambda s: s["model"].update(length_scale=-1.0), cg.ModelError, "model.length_scale"),
        (lambda s: s["compliance"].append(dict(s["compliance"][0])), cg.ModelError, "compliance"),
        (lambda s: s["contact"][1].update(name="left"), cg.ModelError, "contact"),
        (lambda s: s["contact"][0].update(sole=[[0.0, 0.0], [1.0, 0.0]]), cg.ModelError, "contact.left.sole"),
        (lambda s: s.pop("contact"), cg.ModelError, "contact"),
        (lambda s: s["multibody"].update(urdf="x.urdf"), cg.ModelError, "multibody"),
        (lambda s: s["model"].update(passive=["left_hip"]), cg.ModelError, "model.passive"),
    ],
)
def test_model_file_errors_name_the_parameter(exo_spec: dict, mutation, error, where: str) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(error) as info:
        model_from_spec(_mutate(exo_spec, mutation))
    assert f"[{where}" in str(info.value)


def test_unknown_joint_error_lists_known_names(exo_spec: dict) -> None:
    with pytest.raises(cg.UnknownNameError) as info:
        model_from_spec(_mutate(exo_spec, lambda s: s["compliance"][0].update(joint="left_elbow")))
    assert info.value.name == "left_elbow"
    assert "left_knee" in info.value.known


def test_contact_point_offset_creates_a_frame(exo_spec: dict) -> None:
    m = model_from_spec(_mutate(exo_spec, lambda s: s["contact"][0].update(point=[0.05, 0.0, 0.0])))
    assert m.contacts[0].frame == "left_contact_point"


def test_with_law_replaces_one_element(model: cg.RobotModel) -> None:
    soft = model.with_law("left_knee", cg.LinearLaw(100.0))
    assert isinstance(soft.elements[1].law, cg.LinearLaw)
    assert isinstance(model.elements[1].law, cg.CubicLaw)
    with pytest.raises(cg.UnknownNameError):
        model.with_law("left_elbow", cg.LinearLaw(100.0))


# ---- property-based: any table gives a law or a clean ModelError -------------------------

values = st.recursive(
    st.none() | st.booleans() | st.floats(allow_nan=True) | st.integers(-10, 10) | st.text(max_size=5),
    lambda inner: st.lists(inner, max_size=5),
    max_leaves=8,
)


@settings(max_examples=300, deadline=None)
@given(
    law=st.sampled_from(["linear", "cubic", "tabulated", "other"]),
    fields=st.dictionaries(
        st.sampled_from(["stiffness", "preload", "k", "deflection_range", "deflection", "load", "extra"]),
        values,
        max_size=4,
    ),
)
def test_law_parser_never_crashes(law: str, fields: dict) -> None:
    spec = {"joint": "j", "law": law, **fields}
    try:
        result = law_from_spec(spec, "compliance.j")
    except cg.ModelError as exc:
        assert "compliance.j" in str(exc)
    else:
        assert isinstance(result, cg.ComplianceLaw)
        assert np.all(np.diff(result.load(np.linspace(-0.3, 0.3, 7))) > 0)


def test_model_paths_that_are_not_toml_text_files(tmp_path) -> None:  # type: ignore[no-untyped-def]
    import castigliano as cg
    from castigliano.modelfile import builtin_model_path

    with pytest.raises(cg.ModelError, match="directory"):
        cg.load_model(tmp_path)
    binary = tmp_path / "robot.toml"
    binary.write_bytes(bytes(range(128, 256)))
    with pytest.raises(cg.ModelError, match="not a text file"):
        cg.load_model(binary)
    bom = tmp_path / "bom.toml"  # a UTF-8 byte-order mark, as some editors write it
    bom.write_bytes(b"\xef\xbb\xbf" + builtin_model_path("exo2d").read_bytes())
    assert cg.load_model(bom).name == "exo2d"


@pytest.mark.parametrize(
    ("inertial", "why"),
    [
        ('<mass value="-1.0"/><inertia ixx="0.1" iyy="0.1" izz="0.1" ixy="0" ixz="0" iyz="0"/>', "mass"),
        ('<mass value="1.0"/><inertia ixx="-0.1" iyy="0.1" izz="0.1" ixy="0" ixz="0" iyz="0"/>', "not physical"),
        ('<mass value="1.0"/><inertia ixx="0.01" iyy="0.01" izz="0.1" ixy="0" ixz="0" iyz="0"/>', "not physical"),
    ],
)
def test_non_physical_urdf_inertials_are_refused_by_link(tmp_path, inertial, why) -> None:  # type: ignore[no-untyped-def]
    import castigliano as cg
    from castigliano.modelfile import _check_inertials

    xml = f'<robot name="r"><link name="thigh"><inertial>{inertial}</inertial></link></robot>'
    with pytest.raises(cg.ModelError, match=why) as exc:
        _check_inertials(xml, "multibody.urdf")
    assert exc.value.value == "thigh"
    ok = '<robot name="r"><link name="p"><inertial><mass value="1"/><inertia ixx="0" iyy="0" izz="0" ixy="0" ixz="0" iyz="0"/></inertial></link></robot>'
    _check_inertials(ok, "multibody.urdf")  # a point mass is physical


def test_mimic_joints_are_refused_by_name() -> None:
    import castigliano as cg
    from castigliano.modelfile import _check_inertials

    xml = (
        '<robot name="r"><link name="a"/><link name="b"/>'
        '<joint name="finger" type="revolute"><parent link="a"/><child link="b"/><mimic joint="thumb"/></joint></robot>'
    )
    with pytest.raises(cg.ModelError, match="mimic") as exc:
        _check_inertials(xml, "multibody.urdf")
    assert exc.value.value == "finger"
