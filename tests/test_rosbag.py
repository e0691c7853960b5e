"""ROS 2 bags in (castigliano.rosbag): bags written by rosbags itself, in MCAP and SQLite 3 storage."""

from __future__ import annotations

import copy
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

import castigliano as cg
from castigliano import exo2d
from castigliano.errors import InputError, LogError, ModelError
from castigliano.io import read_log, validate_log, write_table
from castigliano.pipeline import estimate_log
from castigliano.rosbag import GAP_PERIODS, BagWarning, is_bag, read_bag, resample, topics

pytest.importorskip("rosbags")
from bagfiles import (
    BOOL,
    IMU,
    JOINT_STATE,
    POSE,
    T0_NS,
    WRENCH,
    boolean,
    imu,
    joint_state,
    log_to_bag,
    pose,
    quat_pitch,
    wrench,
    write_bag,
)
from tolerances import EXACT, SOLVER, rel_err

SEA = ("left_hip", "left_knee", "left_ankle", "right_hip", "right_knee", "right_ankle")
STORAGES = ("mcap", "sqlite3")
MS = 1_000_000  # [ns]


def stance_log(model: cg.RobotModel, n: int = 300, rate: float = 200.0) -> pd.DataFrame:
    """A double-stance weight shift of exo2d with consistent sensors: link encoders, IMU (pitch,
    specific force, gyro), motor encoders at the energy estimate's deflections, plate wrenches and
    contact flags: every column a bag carries."""
    g = exo2d.geometry(model.spec["exo2d"])
    t = np.arange(n) / rate
    px = 0.10 + 0.04 * np.sin(2 * np.pi * 0.5 * t)
    pitch = 0.03 + 0.01 * np.sin(2 * np.pi * 0.5 * t)
    ang = exo2d.stance_trajectory(g, t, px, np.full(n, 0.87), pitch, -0.05, 0.25)
    df = pd.DataFrame({"time": t, **{f"q.{j}": ang[j] for j in SEA}, "base.pitch": pitch})
    df["imu.acc_x"] = -model.gravity * np.sin(pitch)
    df["imu.acc_z"] = model.gravity * np.cos(pitch)
    df["imu.gyro_y"] = np.gradient(pitch, t)
    df["contact.left"] = 1.0
    df["contact.right"] = 1.0
    est = estimate_log(df, model, "energy").table
    for j in SEA:
        df[f"motor.{j}"] = df[f"q.{j}"] + est[f"energy.defl.{j}"]
    for c in model.contact_names:
        for k in model.wrench_components:
            df[f"meas.{c}.{k}"] = est[f"energy.{c}.{k}"]
    return df


@pytest.fixture(scope="module")
def log(model: cg.RobotModel) -> pd.DataFrame:
    return stance_log(model)


@pytest.fixture(scope="module")
def csv_estimate(model: cg.RobotModel, log: pd.DataFrame, tmp_path_factory: pytest.TempPathFactory) -> pd.DataFrame:
    path = write_table(log, tmp_path_factory.mktemp("csv") / "log.csv")
    return estimate_log(read_log(path), model, ("energy", "fused", "pinv")).table


def quiet_read(*args, **kw) -> pd.DataFrame:  # type: ignore[no-untyped-def]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", BagWarning)
        return read_bag(*args, **kw)


def js_topic(stamps_ns, names, positions, velocities=None):  # type: ignore[no-untyped-def]
    """A JointState topic received 0.1 ms after each stamp."""
    pos = np.asarray(positions, dtype=float)
    return (JOINT_STATE, [(int(s) + 100_000, joint_state(int(s), names, pos[i], () if velocities is None
                                                          else np.asarray(velocities, dtype=float)[i]))
                          for i, s in enumerate(stamps_ns)])  # fmt: skip


def link_topic(model: cg.RobotModel, n: int = 50, period_ns: int = 2 * MS, names=None):  # type: ignore[no-untyped-def]
    """``/joint_states`` of the six SEA joints, stamps ``T0_NS + i period``, values ``0.01 i + 0.1 k``."""
    stamps = T0_NS + period_ns * np.arange(n)
    q = 0.01 * np.arange(n)[:, None] + 0.1 * np.arange(len(SEA))[None, :]
    return stamps, q, js_topic(stamps, names or SEA, q)


def imu_topic(stamps_ns, pitch, covariance0=(0.0, 0.0, 0.0)):  # type: ignore[no-untyped-def]
    return (IMU, [(int(s) + 50_000, imu(int(s), quat_pitch(p), (0.0, 0.5 * p, 0.0), (-9.81 * np.sin(p), 0.0,
                                                               9.81 * np.cos(p)), covariance0=covariance0))
                  for s, p in zip(stamps_ns, pitch)])  # fmt: skip


# -- round trip ----------------------------------------------------------------------------------


@pytest.mark.parametrize("storage", STORAGES)
def test_round_trip_bag_equals_the_csv_path(model, log, csv_estimate, tmp_path, storage) -> None:  # type: ignore[no-untyped-def]
    bag = log_to_bag(log, tmp_path / "bag", model, storage=storage)
    assert is_bag(bag)
    df = read_bag(bag, model)
    assert df.attrs["notes"] == []
    assert list(df["stamp_ns"]) == list(T0_NS + np.round(log["time"].to_numpy() * 1e9).astype(np.int64))
    assert rel_err(df["time"].to_numpy(), log["time"].to_numpy()) < EXACT
    for c in log.columns:
        if c == "time":
            continue
        if c == "base.pitch":  # through a quaternion and back
            assert rel_err(df[c].to_numpy(), log[c].to_numpy()) < EXACT, c
        else:
            assert np.array_equal(df[c].to_numpy(), log[c].to_numpy()), c  # doubles in CDR: bit for bit
    est = estimate_log(df, model, ("energy", "fused", "pinv")).table
    cols = [c for c in csv_estimate.columns if c.startswith(("energy.", "fused.", "pinv."))]
    assert len(cols) > 30 and list(est.columns) == list(csv_estimate.columns)
    for c in cols:
        a, b = est[c].to_numpy(dtype=float), csv_estimate[c].to_numpy(dtype=float)
        assert np.array_equal(np.isnan(a), np.isnan(b)), c
        if np.isfinite(b).any():
            assert rel_err(np.nan_to_num(a), np.nan_to_num(b)) < SOLVER, c


@pytest.mark.parametrize("storage", STORAGES)
def test_the_fast_path_equals_rosbags_iterator(model, log, tmp_path, storage, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    """The chunk/row readers and the fixed-layout kernel give what rosbags' own reader and
    deserializer give, bit for bit."""
    import castigliano.rosbag as rosbag

    bag = log_to_bag(log.iloc[:80], tmp_path / "bag", model, storage=storage)
    fast = read_bag(bag, model)
    monkeypatch.setattr(rosbag, "FAST_PATH", False)
    pd.testing.assert_frame_equal(read_bag(bag, model), fast)
    monkeypatch.setattr(rosbag, "CHECKED_MESSAGES", 0)
    monkeypatch.setattr(rosbag, "_layout", lambda *a: (_ for _ in ()).throw(ValueError("no layout")))
    with pytest.warns(BagWarning, match="no fixed layout"):
        slow = read_bag(bag, model)
    pd.testing.assert_frame_equal(slow, fast)  # every message through deserialize_cdr


@pytest.mark.parametrize(("storage", "compression"), [("mcap", "storage"), ("mcap", "file"), ("mcap", "message"),
                                                     ("sqlite3", "file"), ("sqlite3", "message")])  # fmt: skip
def test_compressed_bags(model, tmp_path, storage, compression) -> None:  # type: ignore[no-untyped-def]
    stamps, q, link = link_topic(model, 30)
    topics = {"/joint_states": link, "/imu": imu_topic(stamps, np.full(30, 0.01))}
    plain = read_bag(write_bag(tmp_path / "plain", topics, storage), model)
    packed = read_bag(write_bag(tmp_path / "packed", topics, storage, compression), model)
    pd.testing.assert_frame_equal(packed, plain)
    assert np.array_equal(packed["q.right_knee"], q[:, 4])


def test_single_storage_files_and_read_log(model, log, tmp_path) -> None:  # type: ignore[no-untyped-def]
    short = log.iloc[:40].copy()
    ref = None
    for storage, ext in (("mcap", ".mcap"), ("sqlite3", ".db3")):
        bag = log_to_bag(short, tmp_path / storage, model, storage=storage)
        file = next(bag.glob(f"*{ext}"))
        assert is_bag(file)
        df = read_bag(file, model)  # the storage file alone, without metadata.yaml
        ref = df if ref is None else ref
        pd.testing.assert_frame_equal(df, ref)
        pd.testing.assert_frame_equal(read_log(bag, model=model), df)
        pd.testing.assert_frame_equal(read_log(bag, model="exo2d"), df)
    with pytest.raises(LogError, match="import-bag") as exc:
        read_log(bag)
    assert exc.value.path == str(bag)


def test_cli_import_bag(model, log, tmp_path) -> None:  # type: ignore[no-untyped-def]
    from castigliano.cli import app

    bag = log_to_bag(log.iloc[:60], tmp_path / "bag", model)
    out = tmp_path / "log.parquet"
    res = CliRunner().invoke(app, ["import-bag", str(bag), "-o", str(out), "--model", "exo2d"])
    assert res.exit_code == 0, res.output
    assert "wrote 60 rows" in res.output and "q 6" in res.output and "meas 6" in res.output
    back = read_log(out)
    pd.testing.assert_frame_equal(back, read_bag(bag, model), check_dtype=False)
    assert validate_log(back, model).n_rows == 60
    res = CliRunner().invoke(app, ["import-bag", str(tmp_path / "nothing"), "-o", str(out)])
    assert res.exit_code != 0
    res = CliRunner().invoke(app, ["estimate", str(bag), "-o", str(tmp_path / "est")])
    assert res.exit_code != 0 and "import-bag" in str(res.exception)  # a bag is converted first
    mcap = next(bag.glob("*.mcap"))
    res = CliRunner().invoke(app, ["estimate", str(mcap), "-o", str(tmp_path / "est.parquet")])
    assert res.exit_code != 0 and "import-bag" in str(res.exception)
    assert topics(bag)["/joint_states"] == (JOINT_STATE, 60)


# -- names and topics ------------------------------------------------------------------------------


@pytest.mark.parametrize("storage", STORAGES)
def test_names_mapping_from_a_mapping_file_and_the_model_file(model, tmp_path, storage) -> None:  # type: ignore[no-untyped-def]
    bag_names = [f"j_{j}" for j in SEA] + ["camera_pan"]
    stamps, q, _ = link_topic(model, 30)
    qx = np.concatenate([q, np.full((30, 1), 7.0)], axis=1)
    motors = [f"{j}_motor" for j in SEA]
    bag = write_bag(tmp_path / "bag", {
        "/robot/joints": js_topic(stamps, bag_names, qx, velocities=2 * qx),
        "/robot/actuators": js_topic(stamps, motors, q + 0.01),
        "/imu": imu_topic(stamps, np.full(30, 0.02)),
    }, storage)  # fmt: skip
    mapping = tmp_path / "map.toml"
    mapping.write_text('[log]\njoint_states = "/robot/joints"\nmotor_states = "/robot/actuators"\n[log.joints]\n'
                       + "".join(f'"j_{j}" = "{j}"\n' for j in SEA))  # fmt: skip
    with pytest.warns(BagWarning, match="camera_pan"):  # unmapped: listed, not silently dropped
        df = read_bag(bag, model, mapping)
    for k, j in enumerate(SEA):
        assert np.array_equal(df[f"q.{j}"], q[:, k])
        assert np.array_equal(df[f"qd.{j}"], 2 * q[:, k])  # every message has velocities
        assert np.array_equal(df[f"motor.{j}"], q[:, k] + 0.01)  # "<joint>_motor" names
    assert not any("camera_pan" in c for c in df.columns)
    # the same mapping as the model file's [log] table
    spec = copy.deepcopy(dict(model.spec))
    spec["log"] = {"joint_states": "/robot/joints", "motor_states": "/robot/actuators",
                   "joints": {f"j_{j}": j for j in SEA}}  # fmt: skip
    mapped = cg.model_from_spec(spec)
    pd.testing.assert_frame_equal(quiet_read(bag, mapped), df)


def test_default_names_and_motor_topic_found_by_name(model, tmp_path) -> None:  # type: ignore[no-untyped-def]
    stamps, q, link = link_topic(model, 20)
    bag = write_bag(tmp_path / "bag", {
        "/joint_states": link,
        "/motor_states": js_topic(stamps, SEA, q + 0.02),
        "/imu/data": imu_topic(stamps, np.zeros(20)),
        "/cmd/joint_states": js_topic(stamps, SEA, q),  # a third JointState topic: not read, said
    })  # fmt: skip
    with pytest.warns(BagWarning, match="/cmd/joint_states"):
        df = read_bag(bag, model)
    assert np.array_equal(df["motor.left_knee"], q[:, 1] + 0.02)
    assert "qd.left_hip" not in df.columns  # no velocities in the messages


def test_motor_names_on_the_link_topic(model, tmp_path) -> None:  # type: ignore[no-untyped-def]
    stamps, q, _ = link_topic(model, 20)
    names = [*SEA, *(f"motor_{j}" for j in SEA)]
    bag = write_bag(tmp_path / "bag", {"/joint_states": js_topic(stamps, names, np.concatenate([q, q + 0.03], 1)),
                                       "/imu": imu_topic(stamps, np.zeros(20))})  # fmt: skip
    df = read_bag(bag, model)
    assert np.array_equal(df["motor.right_ankle"], q[:, 5] + 0.03)


def test_messages_with_other_layouts_are_read_one_by_one(model, tmp_path) -> None:  # type: ignore[no-untyped-def]
    """A message whose names come in another order (or another frame id) takes the slow path, correctly."""
    stamps, q, link = link_topic(model, 40)
    msgs = list(link[1])
    for i in (3, 17, 39):  # the joints reversed in three messages
        msgs[i] = (msgs[i][0], joint_state(int(stamps[i]), SEA[::-1], q[i][::-1]))
    msgs[20] = (msgs[20][0], joint_state(int(stamps[20]), SEA, q[20], frame_id="base_link"))
    bag = write_bag(tmp_path / "bag", {"/joint_states": (JOINT_STATE, msgs), "/imu": imu_topic(stamps, np.zeros(40))})
    with pytest.warns(BagWarning, match="4 of 40 messages differ"):
        df = read_bag(bag, model)
    for k, j in enumerate(SEA):
        assert np.array_equal(df[f"q.{j}"], q[:, k])


def test_zero_header_stamps_fall_back_to_the_receive_time(model, tmp_path) -> None:  # type: ignore[no-untyped-def]
    stamps, q, link = link_topic(model, 10)
    msgs = [(r, joint_state(0, SEA, q[i])) if i == 4 else (r, m) for i, (r, m) in enumerate(link[1])]
    bag = write_bag(tmp_path / "bag", {"/joint_states": (JOINT_STATE, msgs), "/imu": imu_topic(stamps, np.zeros(10))})
    with pytest.warns(BagWarning, match="1 of 10 messages have a zero header stamp"):
        df = read_bag(bag, model)
    assert df["stamp_ns"].iloc[4] == msgs[4][0] == stamps[4] + 100_000


# -- one timeline ----------------------------------------------------------------------------------


@pytest.mark.parametrize("storage", STORAGES)
def test_resampling_interpolates_holds_and_marks_gaps(model, tmp_path, storage) -> None:  # type: ignore[no-untyped-def]
    n = 200
    stamps, q, link = link_topic(model, n, period_ns=1 * MS)  # master: 1 kHz
    # IMU at 500 Hz, 0.3 ms after the master's ticks, from 20 ms on, with a 10 ms hole at 100-110 ms
    ti = np.array([T0_NS + 20 * MS + 300_000 + 2 * MS * k for k in range(80)])
    ti = ti[(ti < T0_NS + 100 * MS) | (ti > T0_NS + 110 * MS)]
    pitch = 1e-9 * (ti - T0_NS) * 0.5  # linear in time: interpolation is exact
    # contact flags at 100 Hz (no header: their receive times), wrench at 250 Hz in world axes
    tc = T0_NS + 10 * MS * np.arange(20)
    flags = (np.arange(20) % 3 == 0)
    tw = T0_NS + 4 * MS * np.arange(50)
    bag = write_bag(tmp_path / "bag", {
        "/joint_states": link,
        "/imu": imu_topic(ti, pitch),
        "/left/contact": (BOOL, [(int(s), boolean(f)) for s, f in zip(tc, flags)]),
        "/left_foot/wrench": (WRENCH, [(int(s), wrench(int(s), (1e-9 * (s - T0_NS), 0, 500.0), (0, 2.0, 0)))
                                       for s in tw]),
    }, storage)  # fmt: skip
    df = read_bag(bag, model)
    t = stamps - T0_NS
    want = 0.5e-9 * t.astype(float)
    inside = (t >= 20 * MS + 300_000) & (t <= ti[-1] - T0_NS)
    hole = (t > 98 * MS + 300_000) & (t < 110 * MS + 300_000)  # the bracketing samples are 12 ms apart > 3 x 2 ms
    got = df["base.pitch"].to_numpy()
    assert np.all(np.isnan(got[~inside | hole]))  # no extrapolation; the gap marked
    assert rel_err(got[inside & ~hole], want[inside & ~hole]) < 1e-9  # through quaternions
    assert np.allclose(df["imu.gyro_y"][inside & ~hole], 0.5 * want[inside & ~hole], rtol=0, atol=1e-15)
    # booleans held between messages (zero order), NaN after the last one
    c = df["contact.left"].to_numpy()
    k = (t // (10 * MS)).astype(int)
    held = t <= 190 * MS
    assert np.array_equal(c[held], flags[k[held]].astype(float)) and np.all(np.isnan(c[~held]))
    # the wrench: linear in between its samples, exact at them
    fx = df["meas.left.Fx"].to_numpy()
    wi = t <= 196 * MS
    assert rel_err(fx[wi], 1e-9 * t[wi].astype(float)) < EXACT and np.all(np.isnan(fx[~wi]))
    assert np.all(df["meas.left.My"][wi] == 2.0) and "meas.right.Fz" not in df.columns


def test_validate_log_bridges_short_gaps_and_refuses_long_ones(model, tmp_path) -> None:  # type: ignore[no-untyped-def]
    """A gap of the IMU becomes NaN rows, so that the pipeline's NaN-gap rules apply."""
    n = 200
    stamps, q, link = link_topic(model, n, period_ns=5 * MS)
    g = exo2d.geometry(model.spec["exo2d"])
    ang = exo2d.stance_trajectory(g, np.arange(n) * 5e-3, np.full(n, 0.1), np.full(n, 0.87), np.zeros(n), -0.05, 0.25)
    qs = np.stack([ang[j] for j in SEA], axis=1)
    link = js_topic(stamps, SEA, qs)
    keep = (np.arange(n) < 100) | (np.arange(n) > 103)  # 4 IMU messages lost: a 25 ms hole
    bag = write_bag(tmp_path / "bag", {"/joint_states": link, "/imu": imu_topic(stamps[keep], np.zeros(keep.sum()))})
    df = read_bag(bag, model)
    assert np.isnan(df["base.pitch"]).sum() == 4
    with pytest.raises(LogError, match=r"base\.pitch"):
        validate_log(df, model)  # 4 rows > max_nan_gap = 3
    assert validate_log(df, model, max_nan_gap=4).gaps


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    steps=st.lists(st.integers(1, 50), min_size=1, max_size=40),
    values=st.lists(st.floats(-1e3, 1e3), min_size=41, max_size=41),
    queries=st.lists(st.integers(-100, 1500), min_size=1, max_size=60),
    hold=st.booleans(),
)
def test_resample_properties(steps, values, queries, hold) -> None:  # type: ignore[no-untyped-def]
    t = np.concatenate([[0], np.cumsum(steps)]).astype(np.int64) * 1000
    y = np.array(values[: t.size])
    tq = np.array(sorted(queries), dtype=np.int64) * 100
    out = resample(t, y, tq, hold=hold)
    assert out.shape == tq.shape
    period = np.median(np.diff(t)) if t.size > 1 else 0
    for x, v in zip(tq, out):
        if x < t[0] or x > t[-1]:
            assert np.isnan(v)  # never extrapolated
            continue
        i = int(np.searchsorted(t, x, side="right") - 1)
        if t[i] == x:
            assert v == y[i]  # a sample time gets the sample, exactly
        elif t[i + 1] - t[i] > GAP_PERIODS * period:
            assert np.isnan(v)  # across a gap
        elif hold:
            assert v == y[i]
        else:
            lo, hi = min(y[i], y[i + 1]), max(y[i], y[i + 1])
            assert lo - 1e-9 * abs(lo) <= v <= hi + 1e-9 * abs(hi)
            w = (x - t[i]) / (t[i + 1] - t[i])
            assert abs(v - (y[i] + w * (y[i + 1] - y[i]))) <= 1e-12 * max(1.0, abs(y[i]), abs(y[i + 1]))
    # 2-D values: column by column
    both = resample(t, np.stack([y, -y], axis=1), tq, hold=hold)
    assert np.array_equal(both[:, 0], out, equal_nan=True) and np.array_equal(both[:, 1], -out, equal_nan=True)


_NAME = st.text(st.characters(codec="utf-8", exclude_characters="\x00"), min_size=0, max_size=12)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    names=st.lists(_NAME, min_size=0, max_size=6, unique=True),
    frame=_NAME,
    nvel=st.sampled_from(["all", "none", "one"]),
    neff=st.integers(0, 3),
    messages=st.lists(st.tuples(st.integers(1, 2**31 - 1), st.integers(0, 999_999_999),
                                st.lists(st.floats(allow_nan=True, width=64), min_size=12, max_size=12),
                                st.booleans()), min_size=1, max_size=6),
)  # fmt: skip
def test_the_fixed_layout_decoder_equals_rosbags(names, frame, nvel, neff, messages) -> None:  # type: ignore[no-untyped-def]
    """Hypothesis on the CDR parser: any names (UTF-8), frame id, velocity and effort lengths, and
    messages whose names are reversed (another layout): the kernel and the slow path together give
    what rosbags' deserializer gives, and JointState velocities only when every message has them."""
    from bagfiles import TS
    from castigliano.rosbag import _Decoder

    k = len(names)
    datas, want = [], []
    for sec, nsec, vals, flip in messages:
        nm = names[::-1] if flip else names
        pos = np.array(vals[:k])
        vel = {"all": np.array(vals[6 : 6 + k]), "none": np.zeros(0), "one": np.array(vals[:1])}[nvel]
        msg = joint_state(sec * 1_000_000_000 + nsec, nm, pos, vel, np.array(vals[:neff]), frame_id=frame)
        datas.append(bytes(TS.serialize_cdr(msg, JOINT_STATE)))
        want.append(msg)
    lens = np.array([len(d) for d in datas], dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(lens)[:-1]]).astype(np.int64) + 3  # unaligned starts
    buf = np.frombuffer(b"xyz" + b"".join(datas), np.uint8)
    dec = _Decoder("/js", JOINT_STATE, TS, len(datas))
    dec.feed(buf, starts, lens, np.arange(len(datas), dtype=np.int64) + 1)
    topic = dec.finish()
    assert topic.frames == {frame}
    order = np.argsort([int(m.header.stamp.sec) * 10**9 + int(m.header.stamp.nanosec) for m in want], kind="stable")
    stamps = [int(want[i].header.stamp.sec) * 10**9 + int(want[i].header.stamp.nanosec) for i in order]
    keep = [0] + [j for j in range(1, len(stamps)) if stamps[j] != stamps[j - 1]]
    assert list(topic.stamp_ns) == [stamps[j] for j in keep]
    has_vel = nvel == "all" or (nvel == "one" and k == 1)
    assert topic.velocities == has_vel or k == 0
    for row, j in enumerate(keep):
        m = want[order[j]]
        for n, v in zip(m.name, m.position):
            got = topic.values[row, topic.fields.index(f"position.{n}")]
            assert got == v or (np.isnan(got) and np.isnan(v))
        if has_vel:
            for n, v in zip(m.name, m.velocity):
                got = topic.values[row, topic.fields.index(f"velocity.{n}")]
                assert got == v or (np.isnan(got) and np.isnan(v))


def test_resample_refuses_unsorted_times() -> None:
    with pytest.raises(InputError, match="strictly increasing"):
        resample(np.array([0, 2, 1]), np.zeros(3), np.array([1]))


# -- IMU, wrenches, base pose ----------------------------------------------------------------------


def test_imu_mount_and_missing_readings(model, tmp_path) -> None:  # type: ignore[no-untyped-def]
    stamps, q, link = link_topic(model, 30)
    pitch = 0.02 + 0.001 * np.arange(30)
    bag = write_bag(tmp_path / "bag", {"/joint_states": link, "/imu": imu_topic(stamps, pitch)})
    spec = copy.deepcopy(dict(model.spec))
    spec["imu"] = {"rpy": [0.0, 0.1, 0.0]}  # the IMU pitched 0.1 rad on the base: base = imu - 0.1
    tilted = cg.model_from_spec(spec)
    df = read_bag(bag, tilted)
    assert rel_err(df["base.pitch"].to_numpy(), pitch - 0.1) < EXACT
    assert rel_err(df["imu.acc_x"].to_numpy(), -9.81 * np.sin(pitch)) < EXACT  # in IMU axes, as read
    # no accelerometer/gyro in the messages (covariance[0] = -1): no columns, said
    bag2 = write_bag(tmp_path / "bag2", {"/joint_states": link, "/imu": imu_topic(stamps, pitch, (0.0, -1.0, -1.0))})
    with pytest.warns(BagWarning, match="not provided"):
        df2 = read_bag(bag2, model)
    assert "imu.acc_x" not in df2.columns and "imu.gyro_y" not in df2.columns and "base.pitch" in df2.columns
    # no orientation: the planar model's base.pitch is missing, the error names the topic
    bag3 = write_bag(tmp_path / "bag3", {"/joint_states": link, "/imu": imu_topic(stamps, pitch, (-1.0, 0.0, 0.0))})
    with pytest.raises(LogError, match=r"'/imu' provides no orientation") as exc:
        read_bag(bag3, model)
    assert exc.value.column == "base.pitch"


def test_wrench_frames(model, tmp_path) -> None:  # type: ignore[no-untyped-def]
    stamps, q, link = link_topic(model, 10)
    topics = {"/joint_states": link, "/imu": imu_topic(stamps, np.zeros(10)),
              "/ft/right": (WRENCH, [(int(s), wrench(int(s), (0, 0, 300.0), (0, 0, 0), "r_ankle_ft")) for s in stamps])}  # fmt: skip
    bag = write_bag(tmp_path / "bag", topics)
    with pytest.raises(LogError, match=r"'/ft/right' is in frame 'r_ankle_ft'.*wrench_frames") as exc:
        read_bag(bag, model)
    assert exc.value.column == "meas.right"
    df = read_bag(bag, model, {"wrench_frames": ["r_ankle_ft"]})  # declared world-aligned at the contact point
    assert np.all(df["meas.right.Fz"] == 300.0)


def test_spatial_model_takes_the_base_pose_topic(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from biped import write_biped

    model = cg.load_model(write_biped(tmp_path / "m"))
    joints = [j for j in model.joint_names]
    n = 20
    stamps = T0_NS + 2 * MS * np.arange(n)
    q = 0.01 * np.arange(n)[:, None] + np.zeros((1, len(joints)))
    yaw = 0.3 + 0.01 * np.arange(n)
    quat = np.stack([np.zeros(n), np.zeros(n), np.sin(yaw / 2), np.cos(yaw / 2)], axis=1)
    topics = {"/joint_states": js_topic(stamps, joints, q),
              "/base_pose": (POSE, [(int(s), pose(int(s), (0.1 * i, 0.0, 0.9), quat[i])) for i, s in enumerate(stamps)]),
              "/imu": imu_topic(stamps, np.zeros(n))}  # fmt: skip
    bag = write_bag(tmp_path / "bag", topics)
    with pytest.raises(LogError, match=r"base\.x.*base_pose"):
        read_bag(bag, model)  # the IMU gives the orientation only
    with pytest.warns(BagWarning, match="from the pose topic"):
        df = read_bag(bag, model, {"base_pose": "/base_pose"})
    assert rel_err(df[["base.qx", "base.qy", "base.qz", "base.qw"]].to_numpy(), quat) < EXACT
    assert rel_err(df["base.x"].to_numpy(), 0.1 * np.arange(n)) < EXACT
    assert rel_err(df["imu.acc_z"].to_numpy(), np.full(n, 9.81)) < EXACT and "imu.acc_y" in df.columns
    validate_log(df, model)


# -- bad input -------------------------------------------------------------------------------------


def test_bad_input_is_named(model, tmp_path) -> None:  # type: ignore[no-untyped-def]
    stamps, q, link = link_topic(model, 10, names=[*SEA[:4], "right_kne", SEA[5]])
    bag = write_bag(tmp_path / "bag", {"/joint_states": link, "/imu": imu_topic(stamps, np.zeros(10)),
                                       "/left/contact": (BOOL, [(int(s), boolean(True)) for s in stamps])})  # fmt: skip
    with pytest.raises(LogError, match=r"no position for joint\(s\) 'right_knee' \(close: 'right_kne'\)") as exc:
        read_bag(bag, model)  # a required joint missing, its close match named
    assert exc.value.column == "q.right_knee" and exc.value.path == str(bag)
    good = {"joints": {"right_kne": "right_knee"}}
    assert "q.right_knee" in read_bag(bag, model, good).columns
    with pytest.raises(InputError, match=r"'right_knees'.*did you mean 'right_knee'") as exc:
        read_bag(bag, model, {"joints": {"right_kne": "right_knees"}})  # unknown joint in the mapping
    assert exc.value.parameter == "log.joints.right_kne"
    with pytest.raises(LogError, match=r"no such topic in the bag \(did you mean '/imu'\?\)"):
        read_bag(bag, model, {**good, "imu": "/imu/data"})  # a missing topic
    with pytest.raises(LogError, match=r"'/left/contact' is a std_msgs/msg/Bool topic, expected sensor_msgs/msg/Imu"):
        read_bag(bag, model, {**good, "imu": "/left/contact"})  # a wrong message type
    with pytest.raises(LogError, match=r"\[log.joints\] maps 'elbow'"):
        read_bag(bag, model, {"joints": {**good["joints"], "elbow": "left_hip"}})
    with pytest.raises(InputError, match=r"unknown key 'joint'.*did you mean 'joints'"):
        read_bag(bag, model, {"joint": {}})
    with pytest.raises(InputError, match="unknown contact 'middle'"):
        read_bag(bag, model, {"contact": {"middle": "/left/contact"}})
    with pytest.raises(LogError, match="not a ROS 2 bag"):
        read_bag(tmp_path, model)
    with pytest.raises(LogError, match="no such bag"):
        read_bag(tmp_path / "missing.mcap", model)
    spec = copy.deepcopy(dict(model.spec))
    spec["log"] = {"joint_state": "/js"}
    with pytest.raises(ModelError, match="joint_state") as mexc:
        cg.model_from_spec(spec)  # the model file's [log] table is checked at load time
    assert mexc.value.parameter == "log.joint_state"


def test_topics_missing_or_ambiguous(model, tmp_path) -> None:  # type: ignore[no-untyped-def]
    stamps, q, link = link_topic(model, 10)
    imu10 = imu_topic(stamps, np.zeros(10))
    bag = write_bag(tmp_path / "a", {"/left_leg/joints": link, "/right_leg/joints": link, "/imu": imu10})
    with pytest.raises(LogError, match=r"several sensor_msgs/msg/JointState topic.*joint_states = "):
        read_bag(bag, model)
    bag = write_bag(tmp_path / "b", {"/imu": imu10})
    with pytest.raises(LogError, match=r"no sensor_msgs/msg/JointState topic.*all topics: /imu"):
        read_bag(bag, model)
    bag = write_bag(tmp_path / "c", {"/joint_states": link})
    with pytest.raises(LogError, match=r"needs base.pitch.*no sensor_msgs/msg/Imu topic"):
        read_bag(bag, model)
    w = (WRENCH, [(int(s), wrench(int(s), (0, 0, 1.0), (0, 0, 0))) for s in stamps])
    bag = write_bag(tmp_path / "d", {"/joint_states": link, "/imu": imu10, "/left/heel/wrench": w,
                                     "/left/toe/wrench": w})  # fmt: skip
    with pytest.raises(LogError, match=r"several geometry_msgs/msg/WrenchStamped topics name contact 'left'"):
        read_bag(bag, model)
    df = quiet_read(bag, model, {"wrench": {"left": "/left/toe/wrench"}})
    assert "meas.left.Fz" in df.columns
    with pytest.warns(BagWarning, match="'/left/heel/wrench' is not read"):
        read_bag(bag, model, {"wrench": {"left": "/left/toe/wrench"}})


def test_a_cut_or_corrupt_bag_is_a_log_error(model, log, tmp_path) -> None:  # type: ignore[no-untyped-def]
    bag = log_to_bag(log.iloc[:40], tmp_path / "bag", model)
    mcap = next(Path(bag).glob("*.mcap"))
    data = mcap.read_bytes()
    mcap.write_bytes(data[: len(data) // 2])  # a recording cut short: no summary, no footer
    with pytest.raises(LogError, match="cannot") as exc:
        read_bag(mcap, model)
    assert exc.value.path == str(mcap)
    # a message record's length field overwritten inside an indexed chunk
    from rosbags.rosbag2 import Reader

    mcap.write_bytes(data)
    with Reader(mcap) as r:
        chunk = r.storage.chunks[0]
    assert chunk.compression == ""
    at = chunk.chunk_start_offset + 9 + 40  # the chunk's records
    while data[at] != 0x05:  # schemas and channels first, then the first message record
        at += 9 + int.from_bytes(data[at + 1 : at + 9], "little")
    broken = bytearray(data)
    broken[at + 1 : at + 9] = (2**40).to_bytes(8, "little")
    mcap.write_bytes(bytes(broken))
    with pytest.raises(LogError, match="malformed record") as exc:
        read_bag(mcap, model)
    assert exc.value.path == str(mcap)
