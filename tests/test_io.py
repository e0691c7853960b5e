"""castigliano.io: log files (CSV, gzipped CSV, Parquet), the schema and its validation."""

from __future__ import annotations

import csv
import math
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import castigliano as cg
from castigliano import exo2d
from castigliano.io import LogSchema, read_log, validate_log, write_table

FORMATS = (".csv", ".csv.gz", ".parquet", ".pq")


def stance_log(model: cg.RobotModel, n: int = 200, rate: float = 200.0) -> pd.DataFrame:
    """A valid exo2d log: a slow weight shift in double stance (required columns only)."""
    g = exo2d.geometry(model.spec["exo2d"])
    t = np.arange(n) / rate
    px = 0.03 * np.sin(2 * np.pi * 0.5 * t)
    pz = np.full(n, 0.88)
    pitch = 0.05 + 0.02 * np.sin(2 * np.pi * t)
    ang = exo2d.stance_trajectory(g, t, px, pz, pitch, -0.1, 0.1)
    return pd.DataFrame({"time": t, **{f"q.{k}": v for k, v in ang.items()}, "base.pitch": pitch})


def _write_text(path: Path, text: str) -> Path:
    path.write_text(text, encoding="utf-8")
    return path


# -- round trips -------------------------------------------------------------------------------

_names = st.lists(
    st.sampled_from(["q.", "qd.", "meas.", "true.", "base.", "motor."]).flatmap(
        lambda p: st.text("abcdefxyz_", min_size=1, max_size=8).map(lambda s: p + s)
    ),
    min_size=1,
    max_size=6,
    unique=True,
)
_floats = st.floats(allow_nan=True, allow_infinity=True, width=64)


@st.composite
def float_tables(draw: st.DrawFn) -> pd.DataFrame:
    names = ["time", *draw(_names)]
    n = draw(st.integers(1, 12))
    data = {c: np.array(draw(st.lists(_floats, min_size=n, max_size=n)), dtype=np.float64) for c in names}
    df = pd.DataFrame(data)
    if draw(st.booleans()):
        df["phase"] = draw(st.lists(st.text("abcdefgh_", min_size=1, max_size=6), min_size=n, max_size=n))
    order = draw(st.permutations(list(df.columns)))
    return df[order]


def _same_bits(a: np.ndarray, b: np.ndarray) -> bool:
    """Equal float64 bit patterns, any NaN equal to any NaN."""
    nan_a, nan_b = np.isnan(a), np.isnan(b)
    return bool(np.array_equal(nan_a, nan_b) and np.array_equal(a[~nan_a].view(np.uint64), b[~nan_b].view(np.uint64)))


@pytest.mark.parametrize("ext", FORMATS)
@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(df=float_tables())
def test_round_trip_is_bit_exact_and_keeps_column_order(ext, df):
    with tempfile.TemporaryDirectory() as d:
        path = write_table(df, Path(d) / "sub" / f"log{ext}")
        back = read_log(path)
    assert list(back.columns) == list(df.columns)
    assert len(back) == len(df)
    for c in df.columns:
        if c == "phase":
            assert back[c].astype(str).tolist() == df[c].tolist()
        else:
            assert back[c].dtype == np.float64
            assert _same_bits(back[c].to_numpy(), df[c].to_numpy()), c


@pytest.mark.parametrize("ext", FORMATS)
def test_round_trip_of_a_model_log_validates(model, tmp_path, ext):
    df = stance_log(model)
    back = read_log(write_table(df, tmp_path / f"a{ext}"))
    pd.testing.assert_frame_equal(back, df)
    info = validate_log(back, model)
    assert info.n_rows == len(df)
    assert info.rate == pytest.approx(200.0)


def test_csv_writes_the_shortest_exact_decimal(tmp_path):
    path = write_table(pd.DataFrame({"time": [0.1, 1 / 3, -0.0, 1e-320]}), tmp_path / "x.csv")
    lines = path.read_text().split()
    assert lines[1:] == ["0.1", "0.3333333333333333", "-0", "1e-320"]


# -- read errors ------------------------------------------------------------------------------


def test_unknown_extension_lists_the_supported_ones(tmp_path):
    with pytest.raises(cg.LogError, match=r"\.csv, \.csv\.gz, \.parquet, \.pq") as exc:
        read_log(_write_text(tmp_path / "log.txt", "time\n0\n"))
    assert exc.value.path.endswith("log.txt")
    with pytest.raises(cg.LogError, match="supported"):
        write_table(pd.DataFrame({"time": [0.0]}), tmp_path / "log.xlsx")


def test_missing_and_unreadable_files(tmp_path):
    with pytest.raises(cg.LogError, match="no such file"):
        read_log(tmp_path / "nope.csv")
    with pytest.raises(cg.LogError, match="Parquet"):
        read_log(_write_text(tmp_path / "bad.parquet", "not parquet at all"))
    with pytest.raises(cg.LogError, match="cannot read"):
        read_log(_write_text(tmp_path / "bad.csv.gz", "not gzip"))
    (tmp_path / "dir.csv").mkdir()
    with pytest.raises(cg.LogError, match="not a file"):
        read_log(tmp_path / "dir.csv")


def test_duplicated_column_is_detected_from_the_raw_header(tmp_path):
    with pytest.raises(cg.LogError, match="duplicated") as exc:
        read_log(_write_text(tmp_path / "d.csv", "time,q.left_hip,q.left_hip\n0,1,2\n"))
    assert exc.value.column == "q.left_hip"
    assert "d.csv" in str(exc.value)


def test_a_column_literally_named_like_a_pandas_duplicate_is_fine(tmp_path):
    df = read_log(_write_text(tmp_path / "d.csv", "time,x,x.1\n0,1,2\n"))
    assert list(df.columns) == ["time", "x", "x.1"]


def test_non_numeric_value_names_column_row_and_value(tmp_path):
    text = "time,q.left_hip,phase\n0,0.1,stand\n0.01,0.2,stand\n0.02,oops,walk\n"
    with pytest.raises(cg.LogError, match="'oops'") as exc:
        read_log(_write_text(tmp_path / "n.csv", text))
    assert (exc.value.column, exc.value.row) == ("q.left_hip", 2)
    assert "row 2" in str(exc.value) and "n.csv" in str(exc.value)


def test_non_numeric_value_in_parquet(tmp_path):
    df = pd.DataFrame({"time": [0.0, 1.0], "base.pitch": ["0.1", "ten"]})
    df.to_parquet(tmp_path / "n.parquet")
    with pytest.raises(cg.LogError, match="'ten'") as exc:
        read_log(tmp_path / "n.parquet")
    assert (exc.value.column, exc.value.row) == ("base.pitch", 1)


def test_other_columns_are_carried_through(tmp_path):
    df = read_log(_write_text(tmp_path / "o.csv", "time,phase,note\n0,stand,a\n1,walk,\n"))
    assert df["phase"].tolist() == ["stand", "walk"]
    assert df["time"].dtype == np.float64


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("", "empty log"),
        ("time,q.left_hip\n", "no data rows"),
        ("\n\n", "empty log"),
        (",time\n0,1\n", "no name.*index=False"),
        ("time,q.a\n0,1\n1,2,3\n", "malformed"),
        ("time,q.a\n0,1,2\n", "more fields"),
        ('time,phase\n0,"open\n', "malformed"),
    ],
)
def test_malformed_csv(tmp_path, text, match):
    with pytest.raises(cg.LogError, match=match):
        read_log(_write_text(tmp_path / "m.csv", text))


def test_write_table_creates_parent_directories(tmp_path):
    path = write_table(pd.DataFrame({"time": [0.0, 1.0]}), tmp_path / "a" / "b" / "c.parquet")
    assert path.is_file()


# -- schema and validation --------------------------------------------------------------------


def test_schema_of_exo2d(model):
    s = LogSchema.for_model(model)
    legs = [f"q.{side}_{j}" for side in ("left", "right") for j in ("hip", "knee", "ankle")]
    assert s.required == ("time", *legs, "base.pitch")
    assert s.unmeasured_joints == ("left_pelvis_x", "left_pelvis_z", "right_pelvis_x", "right_pelvis_z")
    assert s.optional["base_position"] == ("base.x", "base.z")
    assert s.optional["contact_flags"] == ("contact.left", "contact.right")
    assert "meas.left.My" in s.optional["measured_wrenches"]
    assert "meas.tau.left_pelvis_z" in s.optional["measured_torques"]
    assert "true.base.pitch" in s.optional["ground_truth"] and "phase" in s.optional["ground_truth"]
    assert "q.left_pelvis_x" not in s.angle_columns and "base.pitch" in s.angle_columns


def test_valid_log_info(model):
    df = stance_log(model)
    df["contact.left"] = 1.0
    df["contact.right"] = 1
    df["meas.left.Fz"] = 300.0
    df["true.base.x"] = 0.0
    df["phase"] = "stand"
    info = validate_log(df, model)
    assert info.n_rows == 200 and info.rate == pytest.approx(200.0) and info.dt == pytest.approx(0.005)
    assert info.has_contact_flags and not info.has_velocities and not info.has_base_position
    assert info.has_measured_wrenches and info.has_ground_truth and not info.has_measured_torques
    assert not info.irregular and info.warnings == [] and not info.gap_rows.any()


def test_missing_required_columns_are_all_listed_with_close_matches(model):
    df = stance_log(model).rename(columns={"q.left_knee": "q.left_kne", "base.pitch": "pitch"})
    df = df.drop(columns=["q.right_ankle"])
    with pytest.raises(cg.LogError, match="missing required") as exc:
        validate_log(df, model)
    msg = str(exc.value)
    for col in ("q.left_knee", "q.right_ankle", "base.pitch"):
        assert col in msg
    assert "'q.left_kne'" in msg and "'pitch'" in msg
    assert exc.value.column == "q.left_knee"


@pytest.mark.parametrize(("row", "value", "what"), [(57, None, "repeated"), (120, -1.0, "decreasing")])
def test_time_must_increase(model, row, value, what):
    df = stance_log(model)
    t = df["time"].to_numpy().copy()
    t[row] = t[row - 1] if value is None else value
    df["time"] = t
    with pytest.raises(cg.LogError, match=what) as exc:
        validate_log(df, model)
    assert (exc.value.column, exc.value.row) == ("time", row)


def test_nan_in_time_is_refused(model):
    df = stance_log(model)
    df.loc[10, "time"] = np.nan
    with pytest.raises(cg.LogError) as exc:
        validate_log(df, model)
    assert (exc.value.column, exc.value.row) == ("time", 10)


def test_long_nan_span_is_refused_with_its_first_row_and_length(model):
    df = stance_log(model)
    df.loc[40:49, "q.right_knee"] = np.nan
    with pytest.raises(cg.LogError, match=r"rows 40-49 \(10 rows\)") as exc:
        validate_log(df, model)
    assert (exc.value.column, exc.value.row) == ("q.right_knee", 40)


def test_short_nan_gaps_are_flagged_per_row(model):
    df = stance_log(model)
    df.loc[[5, 6, 100], "q.left_hip"] = np.nan
    df.loc[199, "base.pitch"] = np.nan
    info = validate_log(df, model)
    assert np.flatnonzero(info.gap_rows).tolist() == [5, 6, 100, 199]
    assert ("q.left_hip", 5, 2) in info.gaps and ("base.pitch", 199, 1) in info.gaps
    assert any("NaN" in w for w in info.warnings)
    with pytest.raises(cg.LogError, match="at most 0"):
        validate_log(df, model, max_nan_gap=0)


def test_inf_is_refused(model):
    df = stance_log(model)
    df.loc[3, "q.left_ankle"] = -np.inf
    with pytest.raises(cg.LogError, match="infinite") as exc:
        validate_log(df, model)
    assert (exc.value.column, exc.value.row) == ("q.left_ankle", 3)


@pytest.mark.parametrize("col", ["q.left_knee", "base.pitch"])
def test_degrees_are_refused(model, col):
    df = stance_log(model)
    df[col] = np.degrees(df[col])
    if col == "base.pitch":  # small pitch in degrees: a range check catches a big sweep
        df[col] = np.linspace(-5.0, 5.0, len(df))
    with pytest.raises(cg.LogError, match="looks like degrees; convert to radians") as exc:
        validate_log(df, model)
    assert exc.value.column == col


def test_contact_flags_must_be_zero_or_one(model):
    df = stance_log(model)
    df["contact.left"] = 1.0
    df["contact.right"] = 1.0
    df.loc[33, "contact.right"] = 0.5
    with pytest.raises(cg.LogError, match="0 or 1") as exc:
        validate_log(df, model)
    assert (exc.value.column, exc.value.row) == ("contact.right", 33)


def test_irregular_sampling_warns(model):
    df = stance_log(model)
    t = df["time"].to_numpy().copy()
    t[100:] += 0.004  # one step of 9 ms in 5 ms steps
    df["time"] = t
    info = validate_log(df, model)
    assert info.irregular and info.rate == pytest.approx(200.0)
    assert any("irregular sampling" in w and "row 99" in w for w in info.warnings)


def test_partial_groups_and_unknown_columns_warn(model):
    df = stance_log(model)
    df["qd.left_hip"] = 0.0
    df["base.x"] = 0.0
    df["q.left_kneee"] = 0.0
    info = validate_log(df, model)
    assert not info.has_velocities and not info.has_base_position
    assert any(w.startswith("velocities: only 1 of 6") for w in info.warnings)
    assert any("'q.left_kneee'" in w and "did you mean 'q.left_knee'" in w for w in info.warnings)
    assert "q.left_kneee" in info.extra_columns


def test_object_columns_are_converted_or_refused(model):
    df = stance_log(model)
    df["q.left_hip"] = df["q.left_hip"].astype(object)
    validate_log(df, model)
    df.loc[7, "q.left_hip"] = "x"
    with pytest.raises(cg.LogError, match="'x'") as exc:
        validate_log(df, model)
    assert (exc.value.column, exc.value.row) == ("q.left_hip", 7)


def test_too_short_and_wrong_types(model):
    df = stance_log(model).iloc[:1]
    with pytest.raises(cg.LogError, match="at least 2 rows"):
        validate_log(df, model)
    with pytest.raises(cg.LogError, match="no data rows"):
        validate_log(stance_log(model).iloc[:0], model)
    with pytest.raises(cg.LogError, match="DataFrame"):
        validate_log({"time": [0.0]}, model)  # type: ignore[arg-type]


def test_spatial_base_quaternion_must_be_unit(tmp_path):
    from biped import write_biped

    model = cg.load_model(write_biped(tmp_path))
    s = LogSchema.for_model(model)
    assert s.required[-7:] == ("base.x", "base.y", "base.z", "base.qx", "base.qy", "base.qz", "base.qw")
    n = 20
    df = pd.DataFrame({c: np.zeros(n) for c in s.required})
    df["time"] = np.arange(n) * 0.01
    df["base.qw"] = 1.0
    validate_log(df, model)
    df.loc[4, "base.qw"] = 2.0
    with pytest.raises(cg.LogError, match="unit norm") as exc:
        validate_log(df, model)
    assert exc.value.row == 4


# -- fuzzing: only LogError may come out ------------------------------------------------------

_junk = st.one_of(
    st.text(max_size=6),
    st.sampled_from(["", "nan", "NaN", "inf", "-inf", "1e999", "0x1p3", "1,5", "  2 ", "TRUE", "None", '"', "\\"]),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.integers(-(10**20), 10**20).map(str),
)


@st.composite
def junk_csv(draw: st.DrawFn, required: tuple[str, ...]) -> list[list[str]]:
    pool = [*required, "qd.left_hip", "contact.left", "contact.right", "base.x", "base.z", "phase", "x"]
    header = draw(st.lists(st.one_of(st.sampled_from(pool), st.text(max_size=5)), min_size=0, max_size=14))
    n = draw(st.integers(0, 8))
    rows = [
        draw(st.lists(_junk, min_size=len(header), max_size=len(header) + draw(st.integers(0, 1)))) for _ in range(n)
    ]
    return [header, *rows]


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_fuzzed_csv_raises_only_log_error(model, data):
    from castigliano.signals import prepare

    rows = data.draw(junk_csv(LogSchema.for_model(model).required))
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "f.csv"
        with path.open("w", newline="", encoding="utf-8") as fh:
            csv.writer(fh).writerows(rows)
        try:
            df = read_log(path)
            validate_log(df, model)
            prepare(df, model)
        except cg.LogError:
            pass


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    drop=st.lists(st.sampled_from(LogSchema.for_model(cg.load_model("exo2d")).required), max_size=3),
    shuffle=st.booleans(),
    duplicate=st.integers(0, 3),
    nan_rows=st.lists(st.integers(0, 59), max_size=6),
    flags=st.one_of(st.none(), st.lists(st.sampled_from([0.0, 1.0, 2.0, np.nan]), min_size=60, max_size=60)),
    seed=st.integers(0, 2**16),
)
def test_fuzzed_tables_raise_only_log_error(model, drop, shuffle, duplicate, nan_rows, flags, seed):
    from castigliano.signals import prepare

    rng = np.random.default_rng(seed)
    df = stance_log(model, n=60)
    if duplicate:
        t = df["time"].to_numpy().copy()
        i = rng.integers(1, 60, duplicate)
        t[i] = t[i - 1]
        df["time"] = t
    if shuffle:
        df = df.sample(frac=1.0, random_state=seed).reset_index(drop=True)
    for r in nan_rows:
        df.iloc[r, int(rng.integers(0, df.shape[1]))] = np.nan
    if flags is not None:
        df["contact.left"] = flags
        df["contact.right"] = 1.0
    df = df.drop(columns=sorted(set(drop)))
    try:
        info = validate_log(df, model)
        sig = prepare(df, model, info=info)
        assert sig.Q.shape == (60, model.nq) and np.isfinite(sig.Q).all()
    except cg.LogError:
        pass


def test_time_column_of_datetimes_is_refused(model):
    df = stance_log(model, n=10)
    df["time"] = pd.date_range("2024-01-01", periods=10, freq="5ms")
    with pytest.raises(cg.LogError, match="seconds") as exc:
        validate_log(df, model)
    assert exc.value.column == "time"


def test_rate_is_the_median_step(model):
    df = stance_log(model, n=50, rate=1000.0)
    assert math.isclose(validate_log(df, model).rate, 1000.0, rel_tol=1e-9)


def test_a_csv_cut_inside_its_last_value_drops_that_row_with_a_note(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from castigliano.io import read_log

    full = "time,q.a\n0.0,0.1\n0.01,0.2\n0.02,0.0859123\n"
    cut = tmp_path / "cut.csv"
    cut.write_text(full[:-6])  # the writer stopped inside the last number: "0.0859123" -> "0.0"
    df = read_log(cut)
    assert len(df) == 2 and df["q.a"].tolist() == [0.1, 0.2]
    assert "no line end" in df.attrs["notes"][0]
    whole = tmp_path / "whole.csv"
    whole.write_text(full)
    assert len(read_log(whole)) == 3 and "notes" not in read_log(whole).attrs


def test_a_parquet_log_with_time_as_its_index(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from castigliano.io import read_log

    df = pd.DataFrame({"time": [0.0, 0.01, 0.02], "q.a": [0.1, 0.2, 0.3]}).set_index("time")
    path = tmp_path / "indexed.parquet"
    df.to_parquet(path)  # pandas stores `time` as the index
    back = read_log(path)
    assert list(back.columns) == ["time", "q.a"] and back["time"].tolist() == [0.0, 0.01, 0.02]
    plain = tmp_path / "plain.parquet"
    df.reset_index().iloc[[2, 0, 1]].to_parquet(plain)  # an unnamed, shuffled index is not a column
    assert list(read_log(plain).columns) == ["time", "q.a"]


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.lists(st.floats(-1e3, 1e3, allow_nan=False), min_size=12, max_size=80),
    st.integers(1, 5),
    st.integers(0, 3),
)
def test_the_spike_detectors_compiled_medians_are_numpys(values, half_window, decimals) -> None:
    """The spike detector's sliding medians (compiled, castigliano._hampel) are numpy.median's
    numbers to the bit, ties (rounded values) and even windows (the steps') included."""
    from castigliano._hampel import hampel_medians

    y = np.round(np.asarray(values), decimals)
    h = min(half_window, (y.size - 1) // 2)
    pad = np.concatenate([y[h:0:-1], y, y[-2 : -h - 2 : -1]])
    win = np.lib.stride_tricks.sliding_window_view(pad, 2 * h + 1)
    med = np.median(win, axis=1)
    mad = np.median(np.abs(win - med[:, None]), axis=1)
    step = np.median(np.lib.stride_tricks.sliding_window_view(np.abs(np.diff(pad)), 2 * h), axis=1)
    got = hampel_medians(pad, h)
    assert all(np.array_equal(a, b) for a, b in zip(got, (med, mad, step), strict=True))


def test_prefetched_iterates_in_order_forwards_errors_and_stops_early() -> None:
    import threading
    import time

    from castigliano.io import prefetched

    assert list(prefetched(iter(range(1000)), depth=3)) == list(range(1000))

    def failing():  # type: ignore[no-untyped-def]
        yield 1
        raise ValueError("bad batch")

    got = []
    with pytest.raises(ValueError, match="bad batch"):
        for x in prefetched(failing()):
            got.append(x)
    assert got == [1]
    gen = prefetched(iter(range(10**9)), depth=2)
    assert next(gen) == 0
    gen.close()  # the consumer leaves: the thread stops instead of producing forever
    deadline = time.monotonic() + 5.0
    while any(t.name == "castigliano-prefetch" for t in threading.enumerate()) and time.monotonic() < deadline:
        time.sleep(0.01)
    assert not any(t.name == "castigliano-prefetch" for t in threading.enumerate())
