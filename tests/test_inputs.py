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


# -- issue 8: segments, spikes, units, leftovers ------------------------------------------------


@pytest.fixture(scope="module")
def weight_shift(model: cg.RobotModel):  # type: ignore[no-untyped-def]
    from castigliano.reliability import base_log

    return base_log(model)


def test_a_hole_in_time_splits_the_log(model: cg.RobotModel, weight_shift) -> None:  # type: ignore[no-untyped-def]
    from castigliano.pipeline import estimate_log
    from castigliano.signals import RowFlag

    whole = estimate_log(weight_shift, model, "energy").table
    cut = weight_shift.drop(index=range(200, 230)).reset_index(drop=True)
    run = estimate_log(cut, model, "energy")
    assert run.signals.info.segments == ((0, 200), (200, 370))
    flags = run.table["signal_flags"].to_numpy()
    assert flags[199] & RowFlag.EDGE and flags[200] & RowFlag.EDGE and len(run.table) == len(cut)
    # far from the cut each segment gives what the whole log gives (nothing bridged across)
    a = whole["energy.left.Fz"].to_numpy()[:100]
    b = run.table["energy.left.Fz"].to_numpy()[:100]
    assert np.abs(a - b)[~(flags[:100] & RowFlag.EDGE).astype(bool)].max() < 1e-6 * model.weight


def test_an_isolated_spike_is_bridged_and_a_broken_column_refused(model: cg.RobotModel, weight_shift) -> None:  # type: ignore[no-untyped-def]
    from castigliano.pipeline import estimate_log

    df = weight_shift.copy()
    df.loc[150, "q.left_knee"] = 1e12
    run = estimate_log(df, model, "energy")
    assert not run.table["energy.ok"][150] and run.table["energy.ok"].drop(index=150).all()
    assert run.signals.info.spikes["q.left_knee"].tolist() == [150]
    df.loc[100:300:10, "q.left_knee"] = 5.0  # 21 glitches: 5 % of the rows
    with pytest.raises(cg.LogError, match="outliers") as exc:
        estimate_log(df, model, "energy")
    assert exc.value.column == "q.left_knee"


def test_units_are_checked_and_declared(model: cg.RobotModel, weight_shift, tmp_path) -> None:  # type: ignore[no-untyped-def]
    import pyarrow as pa
    import pyarrow.parquet as pq

    from castigliano.io import read_log
    from castigliano.pipeline import estimate_log

    deg = weight_shift.copy()
    deg["base.pitch"] = np.degrees(deg["base.pitch"])  # 1.7-4 "rad": range cannot tell
    with pytest.raises(cg.LogError, match="degrees") as exc:
        estimate_log(deg, model, "energy")
    assert exc.value.column == "base.pitch"
    mm = weight_shift.copy()
    mm["base.x"] *= 1000.0
    with pytest.raises(cg.LogError, match="millimetres"):
        estimate_log(mm, model, "energy")
    table = pa.Table.from_pandas(deg, preserve_index=False)
    i = table.schema.get_field_index("base.pitch")
    table = table.set_column(i, table.schema.field(i).with_metadata({"unit": "deg"}), table.column(i))
    pq.write_table(table, tmp_path / "deg.parquet")
    back = read_log(tmp_path / "deg.parquet")
    assert np.allclose(back["base.pitch"], weight_shift["base.pitch"])
    assert np.allclose(read_log(tmp_path / "deg.parquet", units="base.pitch=rad")["base.pitch"], deg["base.pitch"])
    with pytest.raises(cg.InputError, match="unknown unit"):
        read_log(tmp_path / "deg.parquet", units="q=furlong")


def test_estimate_table_is_not_suggested_as_a_log(model: cg.RobotModel, weight_shift) -> None:  # type: ignore[no-untyped-def]
    from castigliano.io import validate_log
    from castigliano.pipeline import estimate_log

    table = estimate_log(weight_shift, model, "energy").table
    with pytest.raises(cg.LogError, match="estimate table") as exc:
        validate_log(table, model)
    assert "energy.tau.left_hip" not in str(exc.value)


def test_cop_beyond_the_margin_is_an_error(model: cg.RobotModel, state) -> None:  # type: ignore[no-untyped-def]
    q, qd, qdd = state
    est = cg.EnergyEstimator(model).estimate(q, qd, qdd, contacts=["left", "right"])
    assert est.ok and not est.status & cg.Status.COP_BEYOND_MARGIN
    assert cg.Status.COP_BEYOND_MARGIN & cg.Status.failures() and not cg.Status.COP_OUTSIDE_SOLE & cg.Status.failures()
