"""castigliano.validation: metrics against hand-computed oracles, exclusions, phases, errors, properties."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from castigliano.errors import InputError, LogError
from castigliano.validation import Validation, format_value, validate
from tolerances import EXACT, rel_err

REF = np.array([1.0, 2.0, 3.0, 4.0])
EST = np.array([2.0, 2.0, 2.0, 6.0])  # errors 1, 0, -1, 2


def tiny(**extra: object) -> pd.DataFrame:
    """One quantity, one method: the oracle table."""
    d = {"time": np.arange(4) * 0.01, "meas.left.Fz": REF, "energy.left.Fz": EST, "energy.ok": [True] * 4}
    d.update(extra)
    return pd.DataFrame(d)


def row(v: Validation, quantity: str, method: str = "energy", phase: str | None = None) -> pd.Series:
    t = v.table
    sel = (t["quantity"] == quantity) & (t["method"] == method)
    if phase is not None:
        sel &= t["phase"] == phase
    assert sel.sum() == 1
    return t[sel].iloc[0]


def two_contacts(n: int = 400, seed: int = 0, k_pinv: float = 2.0) -> pd.DataFrame:
    """Two feet, three components, two joints; the pinv error is exactly k_pinv times the energy error."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / 100.0
    share = 0.5 + 0.3 * np.sin(t)
    share[n // 2 : n // 2 + n // 8] = 1.0  # a single stance on the left: right unloaded
    d: dict[str, object] = {"time": t}
    truth = {
        "left.Fx": 20 * np.sin(2 * t) * share,
        "left.Fz": 600 * share,
        "left.My": 5 * np.cos(t) * share,
        "right.Fx": -20 * np.sin(2 * t) * (1 - share),
        "right.Fz": 600 * (1 - share),
        "right.My": 5 * np.sin(t) * (1 - share),
        "tau.left_knee": 30 * np.sin(3 * t),
        "tau.right_knee": 25 * np.cos(3 * t),
    }
    for i, (q, v) in enumerate(truth.items()):
        e = rng.normal(0, 1.0 + i % 5, n)
        d[f"meas.{q}"] = v
        d[f"energy.{q}"] = v + e
        d[f"pinv.{q}"] = v + k_pinv * e
    d["energy.ok"] = np.ones(n, bool)
    d["pinv.ok"] = np.ones(n, bool)
    d["phase"] = np.where(share == 1.0, "left", "double")
    return pd.DataFrame(d)


# ---- analytic oracles ----------------------------------------------------------------------
def test_metrics_match_hand_computed_values() -> None:
    v = validate(tiny(), weight=10.0)
    r = row(v, "left.Fz")
    assert r["n"] == 4 and r["n_excluded"] == 0
    assert r["unit"] == "N"
    assert r["rmse"] == pytest.approx(math.sqrt(1.5), rel=EXACT)
    assert r["bias"] == pytest.approx(0.5, rel=EXACT)
    assert r["max_abs_error"] == 2.0
    assert r["rmse_pct_peak"] == pytest.approx(100 * math.sqrt(1.5) / 4, rel=EXACT)
    assert r["rmse_pct_bw"] == pytest.approx(100 * math.sqrt(1.5) / 10, rel=EXACT)
    # centred ref (-1.5, -0.5, 0.5, 1.5), centred est (-1, -1, -1, 3): r = 6 / sqrt(5 * 12)
    assert r["correlation"] == pytest.approx(6 / math.sqrt(60), rel=EXACT)
    assert list(v.table.columns) == [
        "method",
        "quantity",
        "unit",
        "n",
        "n_excluded",
        "rmse",
        "rmse_pct_bw",
        "rmse_pct_peak",
        "max_abs_error",
        "bias",
        "correlation",
    ]
    assert v.methods == ("energy",) and v.reference == "meas" and v.weight == 10.0


def test_constant_reference_has_no_correlation() -> None:
    df = tiny(**{"meas.left.Fz": np.full(4, 3.0)})
    r = row(validate(df, weight=10.0), "left.Fz")
    assert math.isnan(r["correlation"])
    assert r["rmse"] == pytest.approx(math.sqrt((1 + 1 + 1 + 9) / 4), rel=EXACT)


def test_reference_constant_up_to_round_off_has_no_correlation() -> None:
    share = np.array([0.1, 0.3, 0.7, 0.9])
    total = 490.0 * share + 490.0 * (1 - share)  # 490 up to an ulp
    r = row(validate(tiny(**{"meas.left.Fz": total}), weight=10.0), "left.Fz")
    assert math.isnan(r["correlation"])


def test_zero_reference_has_no_percent_of_peak() -> None:
    df = tiny(**{"meas.left.Fz": np.zeros(4)})
    r = row(validate(df, weight=10.0), "left.Fz")
    assert math.isnan(r["rmse_pct_peak"]) and math.isnan(r["correlation"])


def test_units_and_percent_of_weight_only_for_forces() -> None:
    n = 6
    x = np.linspace(0, 1, n)
    d = {"time": x, "energy.ok": np.ones(n, bool)}
    for q in ("left.Fx", "left.My", "left.cop_x", "tau.left_knee", "tau.left_pelvis_x", "defl.left_knee"):
        d[f"true.{q}"] = x
        d[f"energy.{q}"] = x + 0.1
    v = validate(pd.DataFrame(d), reference="true", weight=100.0)
    units = dict(zip(v.table["quantity"], v.table["unit"]))
    assert units == {
        "left.Fx": "N",
        "left.My": "N m",
        "left.cop_x": "m",
        "tau.left_knee": "N m",
        "tau.left_pelvis_x": "N",
        "defl.left_knee": "rad",
    }
    pct = dict(zip(v.table["quantity"], v.table["rmse_pct_bw"]))
    assert pct["left.Fx"] == pytest.approx(0.1, rel=1e-9)
    assert all(math.isnan(pct[q]) for q in pct if q != "left.Fx")
    assert list(v.table["quantity"]) == list(units)  # per-contact first, then loads, then deflections
    v2 = validate(pd.DataFrame(d), reference="true", weight=100.0, units={"tau.left_knee": "kN m"})
    assert row(v2, "tau.left_knee")["unit"] == "kN m"


# ---- exclusions ----------------------------------------------------------------------------
def test_nan_and_not_ok_rows_are_excluded_and_counted() -> None:
    ref = np.array([1.0, 2.0, np.nan, 4.0, 5.0, 6.0])
    est = np.array([1.5, np.nan, 3.0, 4.0, 100.0, 7.0])
    ok = np.array([True, True, True, True, False, True])
    df = pd.DataFrame({"meas.left.Fz": ref, "energy.left.Fz": est, "energy.ok": ok})
    r = row(validate(df, weight=1.0), "left.Fz")
    # kept rows 0, 3, 5: errors 0.5, 0, 1
    assert r["n"] == 3 and r["n_excluded"] == 3
    assert r["rmse"] == pytest.approx(math.sqrt((0.25 + 0 + 1) / 3), rel=EXACT)
    assert r["max_abs_error"] == 1.0
    assert r["rmse_pct_peak"] == pytest.approx(100 * r["rmse"] / 6.0, rel=EXACT)


def test_ok_from_status_flags_when_no_ok_column() -> None:
    # CONVERGED=1, DETERMINATE|RANK_DEFICIENT=10 are fine; MAX_ITER=32 and BAD_INPUT=1024 are failures
    df = pd.DataFrame(
        {
            "meas.left.Fz": [1.0, 2.0, 3.0, 4.0, 5.0],
            "energy.left.Fz": [1.0, 2.0, 99.0, 4.0, 99.0],
            "energy.status": [1, 10, 33, 1, 1024],
        }
    )
    r = row(validate(df, weight=1.0), "left.Fz")
    assert r["n"] == 3 and r["n_excluded"] == 2 and r["rmse"] == 0.0


def test_ok_column_survives_a_csv_round_trip(tmp_path) -> None:
    df = tiny(**{"energy.ok": [True, False, True, True]})
    path = tmp_path / "est.csv"
    df.to_csv(path, index=False)
    back = pd.read_csv(path)
    back["energy.ok"] = back["energy.ok"].astype(str)  # as a string column, e.g. from another tool
    r = row(validate(back, weight=10.0), "left.Fz")
    assert r["n"] == 3 and r["n_excluded"] == 1


def test_rows_mask_selects_rows() -> None:
    df = two_contacts()
    mask = df["time"].to_numpy() < 1.5
    a = validate(df, rows=mask, weight=600.0).table
    b = validate(df[mask].reset_index(drop=True), weight=600.0).table
    pd.testing.assert_frame_equal(a, b)
    assert validate(df, rows=mask, weight=600.0).n_rows == int(mask.sum())


# ---- phases --------------------------------------------------------------------------------
def test_by_phase_groups_rows_in_order_of_appearance() -> None:
    ref = np.array([0.0, 1.0, 2.0, 3.0, 4.0, 5.0])
    est = ref + np.array([1.0, 1.0, 0.0, 2.0, -2.0, 0.0])
    phase = pd.array(["swing", "swing", None, "stance", "stance", None], dtype=object)
    df = pd.DataFrame({"meas.left.Fz": ref, "energy.left.Fz": est, "energy.ok": [True] * 6, "phase": phase})
    v = validate(df, weight=1.0, by_phase=True)
    assert list(v.table.columns[:3]) == ["phase", "method", "quantity"]
    assert list(v.table["phase"]) == ["swing", "(none)", "stance"]
    assert row(v, "left.Fz", phase="swing")["rmse"] == 1.0
    assert row(v, "left.Fz", phase="swing")["bias"] == 1.0
    assert row(v, "left.Fz", phase="stance")["rmse"] == 2.0
    assert row(v, "left.Fz", phase="stance")["bias"] == 0.0
    assert row(v, "left.Fz", phase="(none)")["n"] == 2
    assert v.metric("left.Fz", phase="stance") == 2.0
    with pytest.raises(KeyError, match="phase"):
        v.ratio("left.Fz", "energy", "energy")


def test_by_phase_needs_a_phase_column() -> None:
    with pytest.raises(LogError) as info:
        validate(tiny(), by_phase=True, weight=1.0)
    assert info.value.column == "phase"


# ---- weight --------------------------------------------------------------------------------
def test_weight_argument_attrs_and_median_of_summed_fz() -> None:
    df = two_contacts()
    v = validate(df)
    assert v.weight_source == "median summed reference Fz"
    assert v.weight == pytest.approx(600.0, rel=EXACT)
    df.attrs["weight"] = 500.0
    assert validate(df).weight == 500.0 and validate(df).weight_source == "attrs"
    assert validate(df, weight=123.0).weight == 123.0
    with pytest.raises(ValueError, match="weight"):
        validate(df, weight=-1.0)


def test_weight_is_nan_without_vertical_forces() -> None:
    df = pd.DataFrame({"meas.tau.knee": [1.0, 2.0, 3.0], "energy.tau.knee": [1.0, 2.5, 3.0]})
    v = validate(df)
    assert math.isnan(v.weight) and v.weight_source == "none"
    assert math.isnan(row(v, "tau.knee")["rmse_pct_bw"])


# ---- methods, references, totals -----------------------------------------------------------
def test_methods_are_detected_and_true_is_never_a_method() -> None:
    df = two_contacts()
    for c in [c for c in df.columns if c.startswith("meas.")]:
        df["true." + c[5:]] = df[c]
    v = validate(df, weight=600.0)
    assert v.methods == ("energy", "pinv")
    vt = validate(df, reference="true", weight=600.0)
    assert vt.methods == ("energy", "pinv")
    pd.testing.assert_frame_equal(v.table, vt.table)
    # any prefix can be the reference: pinv measured against energy
    ve = validate(df, reference="energy", methods=["pinv"], weight=600.0)
    assert ve.methods == ("pinv",)


def test_totals_are_compared_and_equal_for_any_split() -> None:
    df = two_contacts()
    # a different split with the same total: move 50 N from left to right
    df["energy.left.Fz"] = df["meas.left.Fz"] + 50.0
    df["energy.right.Fz"] = df["meas.right.Fz"] - 50.0
    v = validate(df, weight=600.0)
    assert row(v, "left.Fz")["rmse"] == pytest.approx(50.0, rel=1e-12)
    assert row(v, "total.Fz")["rmse"] == pytest.approx(0.0, abs=1e-9)
    assert row(v, "total.Fz")["unit"] == "N"
    assert "total.My" not in v.quantities  # moments about different points do not add


def test_ratio_summary_and_split_rows() -> None:
    df = two_contacts(k_pinv=2.0)
    v = validate(df, weight=600.0)
    for q in ("left.Fx", "right.Fz", "tau.left_knee"):
        assert v.ratio(q) == pytest.approx(2.0, rel=1e-12)
        assert v.ratio(q, "energy", "pinv") == pytest.approx(0.5, rel=1e-12)
    s = v.summary()
    assert s["median_rmse_ratio"] == pytest.approx(2.0, rel=1e-12)
    assert s["median_torque_rmse_ratio"] == pytest.approx(2.0, rel=1e-12)
    fz = v.table[(v.table["method"] == "energy") & v.table["quantity"].isin(["left.Fz", "right.Fz"])]
    assert s["worst_Fz_rmse_pct_bw"] == pytest.approx(fz["rmse_pct_bw"].max(), rel=EXACT)
    assert s["worst_Fz_quantity"] in ("left.Fz", "right.Fz")
    tau = v.table[(v.table["method"] == "energy") & v.table["quantity"].str.startswith("tau.")]
    assert s["worst_torque_rmse_pct_peak"] == pytest.approx(tau["rmse_pct_peak"].max(), rel=EXACT)
    # the split rows: both feet carry > 5 % of the weight (the single stance is left out)
    loaded = (df["meas.left.Fz"] > 30.0) & (df["meas.right.Fz"] > 30.0)
    assert v.split_rows == int(loaded.sum()) == s["ratio_rows"]
    assert 0 < v.split_rows < len(df)
    assert set(v.split_table["quantity"]) == {q for q in v.quantities if not q.startswith("total.")}
    with pytest.raises(KeyError, match="quantity"):
        v.ratio("left.Mz")
    with pytest.raises(KeyError, match="method"):
        v.ratio("left.Fz", "nlp")


def test_summary_of_a_single_method_has_nan_ratios() -> None:
    s = validate(tiny(), weight=10.0).summary()
    assert math.isnan(s["median_rmse_ratio"]) and s["worst_Fz_quantity"] == "left.Fz"


# ---- output --------------------------------------------------------------------------------
def test_text_table_is_aligned_and_shows_the_values(tmp_path) -> None:
    v = validate(two_contacts(), weight=600.0)
    text = v.to_markdown()
    lines = text.splitlines()
    assert len(lines) == 2 + len(v.table)
    assert len({len(line) for line in lines}) == 1  # every line the same width
    assert lines[0].split("|")[1].strip() == "method" and "RMSE" in lines[0] and "%BW" in lines[0]
    assert set(lines[1]) <= set("|-:")
    r = row(v, "left.Fz")
    assert format_value(r["rmse"]) in text and format_value(r["rmse_pct_bw"]) in text
    assert str(v).startswith("validation against 'meas'") and text in str(v)
    path = v.to_csv(tmp_path / "m.csv")
    back = pd.read_csv(path)
    pd.testing.assert_frame_equal(back, v.table, check_dtype=False)


def test_format_value() -> None:
    assert format_value(float("nan")) == "-" and format_value(None) == "-"
    assert format_value(3) == "3" and format_value(np.int64(7)) == "7"
    assert format_value(1234.5678) == "1235" and format_value(0.000123456) == "0.0001235"


# ---- errors --------------------------------------------------------------------------------
def test_missing_reference_columns_name_the_prefix() -> None:
    with pytest.raises(LogError) as info:
        validate(tiny(), reference="true")
    assert info.value.column == "true.*" and "no reference columns" in str(info.value)


def test_missing_method_columns() -> None:
    df = pd.DataFrame({"time": [0.0, 1.0], "meas.left.Fz": [1.0, 2.0]})
    with pytest.raises(LogError) as info:
        validate(df)
    assert info.value.column == "<method>.*"
    with pytest.raises(LogError) as info:
        validate(tiny(), methods=["nlp"])
    assert info.value.column == "nlp.*"


def test_no_common_quantity() -> None:
    df = pd.DataFrame({"meas.left.Fz": [1.0, 2.0], "energy.right.Fz": [1.0, 2.0], "energy.ok": [True, True]})
    with pytest.raises(LogError):
        validate(df, methods=["energy"])


def test_mismatched_lengths_name_the_column() -> None:
    with pytest.raises(LogError) as info:
        validate({"meas.left.Fz": [1.0, 2.0, 3.0], "energy.left.Fz": [1.0, 2.0]})
    assert info.value.column == "energy.left.Fz"
    with pytest.raises(LogError) as info:
        validate(tiny(), rows=np.ones(3, bool))
    assert info.value.column == "rows"
    with pytest.raises(TypeError):
        validate(tiny(), rows=np.ones(4))


def test_mapping_input_works_like_a_frame() -> None:
    a = validate({c: tiny()[c].to_numpy() for c in tiny().columns}, weight=10.0).table
    pd.testing.assert_frame_equal(a, validate(tiny(), weight=10.0).table)


def test_non_numeric_column_is_named() -> None:
    with pytest.raises(LogError) as info:
        validate(tiny(**{"energy.left.Fz": ["a", "b", "c", "d"]}), weight=1.0)
    assert info.value.column == "energy.left.Fz"


def test_negative_inferred_weight_is_refused() -> None:
    with pytest.raises(LogError, match="weight"):
        validate(tiny(**{"meas.left.Fz": -REF}))


# ---- properties ----------------------------------------------------------------------------
finite = st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False)


def frame(ref: np.ndarray, est: np.ndarray) -> pd.DataFrame:
    return pd.DataFrame({"meas.left.Fz": ref, "energy.left.Fz": est, "energy.ok": np.ones(len(ref), bool)})


@settings(max_examples=60, deadline=None)
@given(arrays(float, st.integers(1, 40), elements=finite), st.data())
def test_rmse_bounds_bias_and_max_error(ref: np.ndarray, data: st.DataObject) -> None:
    est = data.draw(arrays(float, ref.shape, elements=finite))
    r = row(validate(frame(ref, est), weight=1.0), "left.Fz")
    assert r["rmse"] >= abs(r["bias"]) * (1 - 1e-12)
    assert r["rmse"] <= r["max_abs_error"] * (1 + 1e-12)


@settings(max_examples=60, deadline=None)
@given(arrays(float, st.integers(1, 40), elements=finite))
def test_identical_columns_have_zero_error(ref: np.ndarray) -> None:
    r = row(validate(frame(ref, ref.copy()), weight=1.0), "left.Fz")
    assert r["rmse"] == 0.0 and r["bias"] == 0.0 and r["max_abs_error"] == 0.0
    if np.ptp(ref) > 1e-12 * np.max(np.abs(ref)):
        assert r["correlation"] == pytest.approx(1.0, abs=1e-12)
    else:
        assert math.isnan(r["correlation"])


@settings(max_examples=60, deadline=None)
@given(
    arrays(float, st.integers(3, 40), elements=st.floats(-100, 100)),
    st.data(),
    st.floats(0.01, 100.0),
    st.booleans(),
    st.floats(-1e3, 1e3),
)
def test_correlation_is_invariant_under_affine_scaling(
    ref: np.ndarray, data: st.DataObject, a: float, negative: bool, b: float
) -> None:
    est = data.draw(arrays(float, ref.shape, elements=st.floats(-100, 100)))
    assume(np.std(ref) > 1e-3 and np.std(est) > 1e-3)
    a = -a if negative else a
    r0 = row(validate(frame(ref, est), weight=1.0), "left.Fz")["correlation"]
    r1 = row(validate(frame(ref, a * est + b), weight=1.0), "left.Fz")["correlation"]
    assert r1 == pytest.approx(math.copysign(1.0, a) * r0, abs=1e-9)


@settings(max_examples=40, deadline=None)
@given(
    arrays(float, st.integers(2, 30), elements=finite),
    st.data(),
    st.floats(1.0, 1e4),
    st.floats(1.0, 1e4),
)
def test_percent_of_weight_scales_as_inverse_weight(ref: np.ndarray, data: st.DataObject, w1: float, w2: float) -> None:
    est = data.draw(arrays(float, ref.shape, elements=finite))
    p1 = row(validate(frame(ref, est), weight=w1), "left.Fz")["rmse_pct_bw"]
    p2 = row(validate(frame(ref, est), weight=w2), "left.Fz")["rmse_pct_bw"]
    assert rel_err(p1 * w1, p2 * w2) <= 1e-12 or p1 == p2 == 0.0


# ---- the streamed path (validate_file): the same table as in memory, block by block ------------
METRICS = ("n", "n_excluded", "rmse", "rmse_pct_bw", "rmse_pct_peak", "max_abs_error", "bias", "correlation")


def long_table(n: int = 4000, seed: int = 3) -> pd.DataFrame:
    """A 100 Hz estimate table with runs of phases (blocks that hold one, two or three of them), a
    settle phase and EDGE rows, NaN rows and NaN runs longer than a block in the reference and the
    estimates, rows not ok, a quantity on a large offset and a constant total."""
    d = two_contacts(n, seed=seed)
    rng = np.random.default_rng(seed)
    phase = np.array(["double"] * n, dtype=object)
    phase[:300] = "settle"
    phase[1200:1260] = "left"
    phase[2000:2900] = "right"
    phase[3100:3103] = None  # missing labels: "(none)"
    d["phase"] = phase
    flags = np.zeros(n, dtype=np.int64)
    flags[300:340] = 4  # EDGE
    flags[-25:] = 4 | 1
    d["signal_flags"] = flags
    d["meas.tau.offset_knee"] = 1e6 + 30 * np.sin(np.arange(n) / 37.0)  # Σx² would cancel 1e12 - 1e12
    d["energy.tau.offset_knee"] = d["meas.tau.offset_knee"] + rng.normal(0, 0.5, n)
    d["pinv.tau.offset_knee"] = d["meas.tau.offset_knee"] + rng.normal(0, 2.0, n)
    for c, rows in (("meas.left.Fx", rng.integers(0, n, 40)), ("energy.right.My", rng.integers(0, n, 60))):
        d.loc[rows, c] = np.nan
    d.loc[1500:2150, "meas.right.Fx"] = np.nan  # a NaN run across blocks and windows' edges
    d.loc[3990:, "meas.left.My"] = np.nan  # to the end of the table
    d.loc[:120, "meas.tau.left_knee"] = np.nan  # from its start
    d.loc[rng.integers(0, n, 80), "pinv.ok"] = False
    d.loc[rng.integers(0, n, 30), "energy.ok"] = False
    return d


def same_validation(a: Validation, b: Validation) -> None:
    """b (streamed) equals a (in memory): the same rows, labels and counts, every metric to EXACT."""
    assert (b.reference, b.methods, b.weight, b.weight_source, b.by_phase) == (
        a.reference, a.methods, a.weight, a.weight_source, a.by_phase)  # fmt: skip
    assert (b.n_rows, b.split_rows) == (a.n_rows, a.split_rows)
    for ta, tb in ((a.table, b.table), (a.split_table, b.split_table)):
        if ta is None:
            assert tb is None
            continue
        assert list(tb.columns) == list(ta.columns)
        labels = [c for c in ("phase", "method", "quantity", "unit") if c in ta.columns]
        assert tb[labels].equals(ta[labels])
        assert tb["n"].equals(ta["n"]) and tb["n_excluded"].equals(ta["n_excluded"])
        for c in METRICS[2:]:
            va, vb = ta[c].to_numpy(float), tb[c].to_numpy(float)
            assert np.array_equal(np.isnan(va), np.isnan(vb)), c
            ok = ~np.isnan(va)
            if ok.any():
                assert rel_err(vb[ok], va[ok]) <= EXACT, (c, rel_err(vb[ok], va[ok]))


@pytest.mark.parametrize("block_rows", [29, 1000, 100_000])
@pytest.mark.parametrize("by_phase", [False, True])
def test_streamed_metrics_equal_the_in_memory_ones(tmp_path, block_rows: int, by_phase: bool) -> None:
    from castigliano.io import read_log, write_table
    from castigliano.pipeline import scored_rows
    from castigliano.validation import validate_file

    path = write_table(long_table(), tmp_path / "est.parquet")
    df = read_log(path)
    for weight in (None, 500.0):  # inferred (the median of the selected rows) and given
        for scored in (False, True):
            a = validate(df, by_phase=by_phase, weight=weight, rows=scored_rows(df) if scored else None)
            b = validate_file(path, by_phase=by_phase, weight=weight, rows=scored_rows if scored else None,
                              block_rows=block_rows)  # fmt: skip
            same_validation(a, b)
            assert b.n_rows < len(df) if scored else b.n_rows == len(df)
    mask = np.random.default_rng(0).random(len(df)) < 0.7  # a mask array
    same_validation(validate(df, rows=mask, by_phase=by_phase), validate_file(path, rows=mask, by_phase=by_phase,
                                                                               block_rows=block_rows))  # fmt: skip


def test_streamed_large_offsets_keep_their_correlation(tmp_path) -> None:
    """Shifted sums: a quantity on a 1e6 offset with 30 N m of signal keeps its correlation (raw
    Σx², Σxy of 1e12 would leave ~1e-4 of it) and equals the in-memory value to EXACT."""
    from castigliano.io import write_table
    from castigliano.validation import validate_file

    d = long_table()
    path = write_table(d, tmp_path / "est.parquet")
    a = row(validate(d), "tau.offset_knee")
    b = row(validate_file(path, block_rows=37), "tau.offset_knee")
    assert 0.9 < b["correlation"] < 1.0
    assert b["correlation"] == pytest.approx(a["correlation"], rel=EXACT)
    assert b["rmse"] == pytest.approx(a["rmse"], rel=EXACT)


@pytest.mark.parametrize("block_rows", [37, 500, 100_000])
def test_streamed_reference_cutoff_equals_the_in_memory_filter(tmp_path, block_rows: int) -> None:
    """The zero-lag low-pass of the reference in windows with a halo (NaN runs bridged across the
    windows' edges as over the whole table) equals the whole-table filter to EXACT. Not on a large
    offset: filtering 1e6 + 30 sin leaves round-off of ~1e-10 of the offset that differs between a
    window and the whole table (measured in docs/validation.md), so that quantity is left out."""
    from castigliano.io import read_log, write_table
    from castigliano.pipeline import scored_rows
    from castigliano.validation import validate_file

    d = long_table().drop(columns=["meas.tau.offset_knee", "energy.tau.offset_knee", "pinv.tau.offset_knee"])
    path = write_table(d, tmp_path / "est.parquet")
    df = read_log(path)
    for cutoff, by_phase in ((6.0, False), (2.0, True), (20.0, True)):
        a = validate(df, reference_cutoff_hz=cutoff, by_phase=by_phase, rows=scored_rows(df))
        b = validate_file(path, reference_cutoff_hz=cutoff, by_phase=by_phase, rows=scored_rows,
                          block_rows=block_rows)  # fmt: skip
        same_validation(a, b)
    raw = validate(df, by_phase=True, rows=scored_rows(df))
    assert not np.allclose(a.table["rmse"], raw.table["rmse"])  # the filter did something
    with pytest.raises(InputError):
        validate_file(path, reference_cutoff_hz=60.0)  # above Nyquist (50 Hz)


def test_streamed_csv_and_validate_of_a_path(tmp_path) -> None:
    from castigliano.io import read_log, write_table
    from castigliano.validation import validate_file

    d = long_table(1500)
    csv = write_table(d, tmp_path / "est.csv")
    a = validate(read_log(csv), by_phase=True)
    same_validation(a, validate_file(csv, by_phase=True, block_rows=100))
    same_validation(a, validate(csv, by_phase=True))  # a path goes through validate_file
    pq_path = write_table(d, tmp_path / "est.parquet")
    same_validation(validate(read_log(pq_path), weight=480.0), validate(str(pq_path), weight=480.0))


def test_streamed_weight_from_the_files_attrs(tmp_path) -> None:
    from castigliano.io import read_log, write_table
    from castigliano.validation import validate_file

    d = long_table(800)
    d.attrs["weight"] = 612.5
    path = write_table(d, tmp_path / "est.parquet")
    assert read_log(path).attrs["weight"] == 612.5  # what the in-memory path sees
    v = validate_file(path, block_rows=64)
    assert (v.weight, v.weight_source) == (612.5, "attrs")
    same_validation(validate(read_log(path)), v)


def test_streamed_errors_are_those_of_validate(tmp_path) -> None:
    from castigliano.io import write_table
    from castigliano.validation import validate_file

    path = write_table(tiny(), tmp_path / "tiny.parquet")
    with pytest.raises(LogError, match="phase"):
        validate_file(path, by_phase=True)
    with pytest.raises(LogError, match="rows mask"):
        validate_file(path, rows=np.ones(3, bool))
    with pytest.raises(LogError, match="rows mask"):
        validate_file(path, rows=lambda block: np.ones(len(block) + 1, bool))
    with pytest.raises(LogError, match="reference columns 'true"):
        validate_file(path, reference="true")
    with pytest.raises(LogError, match="no such file"):
        validate_file(tmp_path / "missing.parquet")
    v = validate_file(path, weight=10.0, block_rows=3)
    r = row(v, "left.Fz")
    assert r["rmse"] == pytest.approx(math.sqrt(1.5), rel=EXACT) and r["bias"] == pytest.approx(0.5, rel=EXACT)
    assert r["correlation"] == pytest.approx(6 / math.sqrt(60), rel=EXACT)


def test_scored_block_is_pipeline_scored_rows() -> None:
    from castigliano.pipeline import scored_rows
    from castigliano.signals import RowFlag
    from castigliano.validation import _EDGE, scored_block

    assert _EDGE == int(RowFlag.EDGE)
    d = long_table()
    keep = scored_block(d)
    assert np.array_equal(keep, scored_rows(d))
    assert 0 < keep.sum() < len(d)


def test_cli_validate_streams_the_file(tmp_path) -> None:
    from typer.testing import CliRunner

    from castigliano.cli import app
    from castigliano.io import read_log, write_table
    from castigliano.pipeline import scored_rows

    path = write_table(long_table(), tmp_path / "est.parquet")
    df = read_log(path)
    for extra, kw in (([], {}), (["--by-phase", "--reference-cutoff", "6"], dict(by_phase=True, reference_cutoff_hz=6.0))):
        res = CliRunner().invoke(app, ["validate", str(path), *extra, "-o", str(tmp_path / "m.csv")])
        assert res.exit_code == 0, res.output
        expected = validate(df, rows=scored_rows(df), **kw)
        assert str(expected) in res.output
        got = pd.read_csv(tmp_path / "m.csv")
        for c in METRICS[2:]:
            va, vb = expected.table[c].to_numpy(float), got[c].to_numpy(float)
            ok = ~np.isnan(va)
            assert np.array_equal(ok, ~np.isnan(vb)) and rel_err(vb[ok], va[ok]) <= EXACT
