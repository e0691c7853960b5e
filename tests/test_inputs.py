"""Bad input to the estimators gets a CastiglianoError that names the culprit."""

from __future__ import annotations

import numpy as np
import pytest

import castigliano as cg
from conftest import stance_q


@pytest.fixture(scope="module")
def state(model: cg.RobotModel):  # type: ignore[no-untyped-def]
    return stance_q(model), np.zeros(model.nv), np.zeros(model.nv)


def test_unknown_contact_name(model: cg.RobotModel, state) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(cg.UnknownNameError) as info:
        cg.EnergyEstimator(model).estimate(*state, contacts=["left", "middle"])
    assert info.value.name == "middle" and info.value.kind == "contact"
    assert "left, right" in str(info.value)


def test_contact_flags_of_wrong_shape(model: cg.RobotModel, state) -> None:  # type: ignore[no-untyped-def]
    Q = np.tile(state[0], (4, 1))
    Z = np.zeros((4, model.nv))
    with pytest.raises(cg.InputError, match=r"shape \(4, 2\)"):
        cg.EnergyEstimator(model).estimate_batch(Q, Z, Z, contacts=np.ones((3, 2), dtype=bool))
    with pytest.raises(cg.InputError, match=r"'left' flags must have shape \(4,\)"):
        cg.EnergyEstimator(model).estimate_batch(Q, Z, Z, contacts={"left": [True, False]})


def test_single_vs_batch_entry_points(model: cg.RobotModel, state) -> None:  # type: ignore[no-untyped-def]
    est = cg.EnergyEstimator(model)
    with pytest.raises(cg.InputError, match="estimate_batch"):
        est.estimate(np.tile(state[0], (2, 1)), np.zeros((2, model.nv)), np.zeros((2, model.nv)))
    with pytest.raises(cg.InputError, match="arrays of samples"):
        est.estimate_batch(*state)


@pytest.mark.parametrize(("option", "value"), [("tol", 0.0), ("tol", np.nan), ("rank_tol", 2.0), ("max_iter", 0)])
def test_bad_options(model: cg.RobotModel, option: str, value: float) -> None:
    with pytest.raises(cg.InputError, match=option):
        cg.EnergyEstimator(model, **{option: value})


def test_unknown_method(model: cg.RobotModel) -> None:
    with pytest.raises(cg.InputError, match="unknown method 'magic'"):
        cg.make_estimator("magic", model)
    assert isinstance(cg.make_estimator("energy", model), cg.EnergyEstimator)


def test_nlp_refuses_tabulated_laws(model: cg.RobotModel) -> None:
    from castigliano.estimators.nlp import NlpEstimator

    m = model.with_law("left_knee", cg.TabulatedLaw([-0.3, 0.0, 0.3], [-150.0, 0.0, 150.0]))
    with pytest.raises(cg.InputError, match=r"compliance.left_knee.*TabulatedLaw"):
        NlpEstimator(m)


def test_result_accessors(model: cg.RobotModel, state) -> None:  # type: ignore[no-untyped-def]
    e = cg.EnergyEstimator(model).estimate(*state)
    assert e.torque("left_knee") == e.joint_torque[model.joint_names.index("left_knee")]
    cw = e.contact("right")
    assert cw.force_in_world[2] == e.component("right", "Fz") and cw.force_in_world[1] == 0.0
    assert cw.moment_in_world[1] == e.component("right", "My")
    with pytest.raises(cg.UnknownNameError):
        e.component("right", "Fy")
    with pytest.raises(cg.UnknownNameError):
        e.torque("left_elbow")
    with pytest.raises(TypeError):
        e[0]
    assert e.ok and e.status_text() == "CONVERGED"


def test_errors_share_one_root() -> None:
    for exc in (
        cg.ModelError,
        cg.UnknownNameError,
        cg.LawError,
        cg.NonMonotoneLawError,
        cg.InputError,
        cg.SolverError,
        cg.MissingExtraError,
        cg.SingularPoseError,
    ):
        assert issubclass(exc, cg.CastiglianoError)
    assert "pip install 'castigliano[nlp]'" in str(cg.MissingExtraError("casadi", "nlp"))


def test_contact_flags_as_numbers_or_one_name_and_bad_options(model) -> None:  # type: ignore[no-untyped-def]
    q = stance_q(model, (0.05, 0.88, 0.03), -0.15, 0.15)
    z = np.zeros(model.nv)
    est = cg.EnergyEstimator(model)
    both = est.estimate(q, z, z)
    assert np.allclose(est.estimate(q, z, z, contacts=np.array([1.0, 1.0])).wrench, both.wrench, rtol=1e-6)
    left = est.estimate(q, z, z, contacts="left")  # one name, not its letters
    assert left.active.tolist() == [True, False]
    batch = est.estimate_batch(np.stack([q, q]), np.zeros((2, model.nv)), np.zeros((2, model.nv)),
                               contacts=np.array([[1, 0], [1, 1]]))  # fmt: skip
    assert batch.active.tolist() == [[True, False], [True, True]]
    with pytest.raises(cg.InputError) as exc:
        est.estimate(q, z, z, contacts=np.array([0.5, 1.0]))
    assert exc.value.parameter == "contacts"
    with pytest.raises(cg.InputError) as exc:
        cg.EnergyEstimator(model, max_iter="ten")  # type: ignore[arg-type]
    assert exc.value.parameter == "max_iter"
    with pytest.raises(cg.InputError) as exc:
        cg.EnergyEstimator(model, tol="tiny")  # type: ignore[arg-type]
    assert exc.value.parameter == "tol"


def test_a_quoted_boolean_in_a_model_file_is_refused(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from castigliano.modelfile import builtin_model_path

    text = builtin_model_path("exo2d").read_text().replace("encoder = false", 'encoder = "false"', 1)
    path = tmp_path / "quoted.toml"
    path.write_text(text)
    with pytest.raises(cg.ModelError) as exc:
        cg.load_model(path)
    assert "encoder" in str(exc.value.parameter) and "no quotes" in str(exc.value)
