"""SQLite 3 bags read from the file's b-tree pages (castigliano.rosbag._Db3): the rows SQLite itself
returns, in its order, and rosbags' reader wherever the page reader does not apply."""

from __future__ import annotations

import sqlite3
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import castigliano as cg
import castigliano.rosbag as rosbag
from castigliano.errors import LogError
from castigliano.rosbag import BagWarning, read_bag, topics

pytest.importorskip("rosbags")
from bagfiles import IMU, JOINT_STATE, T0_NS, imu, joint_state, quat_pitch, write_bag

SEA = ("left_hip", "left_knee", "left_ankle", "right_hip", "right_knee", "right_ankle")
MS = 1_000_000  # [ns]
SCHEMA = "CREATE TABLE messages(id INTEGER PRIMARY KEY, topic_id INTEGER NOT NULL, timestamp INTEGER NOT NULL, " \
         "data BLOB NOT NULL)"  # fmt: skip


@pytest.fixture(scope="module")
def model() -> cg.RobotModel:
    return cg.load_model("exo2d")


class _Rows:
    """A stand-in for a topic's decoder: the rows fed to it, as bytes."""

    def __init__(self) -> None:
        self.rows: list[tuple[int, bytes]] = []

    def feed(self, buf, start, length, recv) -> None:  # type: ignore[no-untyped-def]
        self.rows += [(int(r), bytes(buf[s : s + n])) for s, n, r in zip(start, length, recv)]


def _db(path: Path, page_size: int, rows: list[tuple[int, int, bytes]], delete: list[int]) -> None:
    c = sqlite3.connect(path)
    c.execute(f"PRAGMA page_size={page_size}")
    c.execute("CREATE TABLE topics(id INTEGER PRIMARY KEY, name TEXT NOT NULL, type TEXT NOT NULL, "
              "serialization_format TEXT NOT NULL, offered_qos_profiles TEXT NOT NULL)")  # fmt: skip
    c.execute(SCHEMA)
    c.execute("CREATE INDEX timestamp_idx ON messages (timestamp ASC)")
    c.executemany("INSERT INTO topics VALUES (?, ?, 'std_msgs/msg/Bool', 'cdr', '')", [(i, f"/t{i}") for i in (1, 2, 3)])
    c.executemany("INSERT INTO messages (topic_id, timestamp, data) VALUES (?, ?, ?)", rows)
    c.executemany("DELETE FROM messages WHERE id = ?", [(i + 1,) for i in delete])  # freed cells and pages
    c.commit()
    c.close()


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    page_size=st.sampled_from([512, 1024, 4096]),
    rows=st.lists(st.tuples(st.integers(1, 3), st.integers(-(2**63), 2**63 - 1), st.binary(max_size=700)),
                  max_size=300),
    delete=st.lists(st.integers(0, 299), max_size=40),
    wanted=st.sets(st.integers(1, 3), min_size=1),
)
def test_the_page_reader_returns_sqlites_rows(tmp_path_factory, page_size, rows, delete, wanted) -> None:  # type: ignore[no-untyped-def]
    """Any rows (every integer width, blobs of any length, deleted rows), any page size: the page
    reader gives the rows SQLite gives, in rowid order, or declines (a read row on overflow pages)."""
    path = tmp_path_factory.mktemp("db3") / "bag.db3"
    _db(path, page_size, rows, delete)
    c = sqlite3.connect(path)
    want = {t: [(r, bytes(d)) for r, d in c.execute(
        "SELECT timestamp, data FROM messages WHERE topic_id = ? ORDER BY id", (i,))]
        for i, t in ((i, f"/t{i}") for i in wanted)}  # fmt: skip
    c.close()
    db = rosbag._Db3(path)
    decs = {t: _Rows() for t in want}
    largest = max((len(d) for rs in want.values() for _, d in rs), default=0)
    # a row's record: its data and 5 to 16 bytes of header and integers; a table leaf keeps U - 35 bytes whole
    try:
        db.read(decs)  # type: ignore[arg-type]
    except rosbag._Unusual:
        assert largest + 16 > page_size - 35  # declined only for a read row that may spill onto overflow pages
    else:
        assert {t: d.rows for t, d in decs.items()} == want
        assert largest + 5 <= page_size - 35
    finally:
        db.close()


def _link(n: int, frame_at: int | None = None):  # type: ignore[no-untyped-def]
    stamps = T0_NS + 2 * MS * np.arange(n)
    q = 0.01 * np.arange(n)[:, None] + 0.1 * np.arange(len(SEA))[None, :]
    msgs = [(int(s) + 100_000, joint_state(int(s), SEA, q[i], frame_id="base_link" if i == frame_at else ""))
            for i, s in enumerate(stamps)]  # fmt: skip
    imus = [(int(s) + 50_000, imu(int(s), quat_pitch(0.01), (0.0, 0.0, 0.0), (0.0, 0.0, 9.81))) for s in stamps]
    return stamps, q, {"/joint_states": (JOINT_STATE, msgs), "/imu": (IMU, imus)}


def _repage(bag: Path, page_size: int) -> None:
    """The bag's SQLite file rewritten with another page size (a deeper b-tree)."""
    db = next(bag.glob("*.db3"))
    c = sqlite3.connect(db)
    c.execute(f"PRAGMA page_size={page_size}")
    c.execute("VACUUM")
    c.close()
    assert sqlite3.connect(db).execute("PRAGMA page_size").fetchone()[0] == page_size


def _read(bag: Path, model: cg.RobotModel) -> pd.DataFrame:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", BagWarning)
        return read_bag(bag, model)


def test_a_deep_b_tree_and_a_changing_length_equal_rosbags(model, tmp_path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    """Four thousand messages on 512-byte pages (a b-tree three interior levels deep), one of them
    longer than the others (another frame id: deserialized by rosbags): the page reader, without
    rosbags' Reader, gives what rosbags' reader gives."""
    stamps, q, tops = _link(4000, frame_at=1234)
    bag = write_bag(tmp_path / "bag", tops, "sqlite3")
    _repage(bag, 512)
    opened = []
    monkeypatch.setattr(rosbag._Bag, "_open_reader", lambda self, rb2: opened.append(1) or (_ for _ in ()).throw(
        AssertionError("rosbags' Reader opened")))  # fmt: skip
    with pytest.warns(BagWarning, match="1 of 4000 messages differ"):
        fast = read_bag(bag, model)
    assert topics(bag) == {"/imu": (IMU, 4000), "/joint_states": (JOINT_STATE, 4000)}
    assert not opened
    monkeypatch.undo()
    monkeypatch.setattr(rosbag, "FAST_PATH", False)
    pd.testing.assert_frame_equal(_read(bag, model), fast)
    assert np.array_equal(fast["q.right_knee"], q[:, 4])
    assert np.array_equal(fast["stamp_ns"], stamps)


@pytest.mark.parametrize("case", ["read row overflows", "unread rows overflow", "write-ahead log", "db3 alone"])
def test_bags_the_page_reader_declines_are_read_by_rosbags(model, tmp_path, monkeypatch, case) -> None:  # type: ignore[no-untyped-def]
    """512-byte pages with a read topic's row spilling onto overflow pages, or a write-ahead log beside
    the file: rosbags reads the bag; rows of an unread topic on overflow pages, or a ``.db3`` file
    without its metadata: the page reader. The same table as rosbags' reader, each time."""
    stamps, q, tops = _link(60)
    extra = [*SEA, *(f"extra_{k}" for k in range(20))]
    if case == "read row overflows":
        r, _ = tops["/joint_states"][1][10]
        tops["/joint_states"][1][10] = (r, joint_state(int(stamps[10]), extra, [*q[10], *np.zeros(20)]))
    if case == "unread rows overflow":
        tops["/arms"] = (JOINT_STATE, [(int(s) + 7, joint_state(int(s), extra, np.zeros(26))) for s in stamps])
    bag = write_bag(tmp_path / "bag", tops, "sqlite3")
    db = next(bag.glob("*.db3"))
    if case.endswith("overflow") or case.endswith("overflows"):
        _repage(bag, 512)
    if case == "write-ahead log":
        Path(f"{db}-wal").write_bytes(b"\0" * 32)
    target = db if case == "db3 alone" else bag
    calls = []
    real = rosbag._Bag._open_reader
    monkeypatch.setattr(rosbag._Bag, "_open_reader", lambda self, rb2: calls.append(1) or real(self, rb2))
    got = _read(target, model)
    assert len(calls) == (1 if case in ("read row overflows", "write-ahead log") else 0)
    if case == "db3 alone":  # no metadata: SQLite counts each topic's rows
        assert topics(db) == topics(bag) == {"/imu": (IMU, 60), "/joint_states": (JOINT_STATE, 60)}
    monkeypatch.undo()
    monkeypatch.setattr(rosbag, "FAST_PATH", False)
    pd.testing.assert_frame_equal(got, _read(target, model))
    assert np.array_equal(got["q.right_knee"], q[:, 4])


def test_a_corrupt_page_is_a_log_error(model, tmp_path) -> None:  # type: ignore[no-untyped-def]
    """A page of the messages table overwritten: the page reader declines, SQLite (through rosbags)
    finds the file malformed, and the error names the bag."""
    _, _, tops = _link(3000)
    bag = write_bag(tmp_path / "bag", tops, "sqlite3")
    db = next(bag.glob("*.db3"))
    data = bytearray(db.read_bytes())
    data[len(data) // 2 : len(data) // 2 + 4096] = b"\xff" * 4096
    db.write_bytes(bytes(data))
    with pytest.raises(LogError, match="malformed") as exc:
        read_bag(bag, model)
    assert exc.value.path == str(bag)
