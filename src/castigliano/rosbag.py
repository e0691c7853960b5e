"""ROS 2 bags in: a rosbag2 bag (MCAP or SQLite 3) read into a castigliano log table.

>>> from castigliano.rosbag import read_bag
>>> df = read_bag("run_0/", model)          # a bag directory (metadata.yaml), a .mcap or a .db3 file

The pure-Python ``rosbags`` package reads the containers and the message definitions (extra
``ros``: ``pip install 'castigliano[ros]'``, no ROS installation). Which topic and which
``JointState`` name fills which log column is a :class:`BagMapping`: the model file's ``[log]``
table, a small TOML mapping file, or the defaults that match names (``docs/log-format.md`` §
ROS 2 bags, where the rules below are the reference):

* ``sensor_msgs/msg/JointState`` -> ``q.<joint>`` (``qd.<joint>`` when every message has
  velocities) from the link topic, ``motor.<joint>`` from the motor topic;
* ``sensor_msgs/msg/Imu`` -> ``imu.acc_*``, ``imu.gyro_*`` and the base orientation
  (``base.pitch`` planar, ``base.qx..qw`` spatial) from its orientation quaternion and the
  model's ``[imu]`` mount;
* ``geometry_msgs/msg/WrenchStamped`` -> ``meas.<contact>.<component>`` (world axes at the
  contact point: a message in another frame is refused);
* ``std_msgs/msg/Bool`` -> ``contact.<contact>``; ``geometry_msgs/msg/PoseStamped`` (mapped only)
  -> the base pose.

One timeline: the header stamps (the bag's receive time where a stamp is zero, and for ``Bool``,
which has none); the master clock is the link ``JointState`` topic's stamps, every other topic is
interpolated linearly at those times (booleans held), never extrapolated (NaN outside its span),
NaN across a gap longer than :data:`GAP_PERIODS` of its median period (:func:`resample`).

Speed: rosbags' generic deserializer is pure Python (~10 us a message). The messages read here
have a fixed CDR layout once their strings (frame id, joint names) are known, so each topic's
first message fixes a byte layout (checked against ``rosbags``' ``deserialize_cdr`` on the
first :data:`CHECKED_MESSAGES` messages) and a compiled kernel copies the values of every
message whose length and non-numeric bytes (strings, counts) match it; any other message is
deserialized by ``rosbags``. MCAP chunks are read and decompressed once for all topics and their
records scanned by the kernel; an uncompressed SQLite 3 bag's ``messages`` table is read from the
file's b-tree pages (:class:`_Db3`; ``sqlite3`` gives the schema and the row count), SQLite's rows
through rosbags (fetched in batches) where that reader declines.
"""

from __future__ import annotations

import contextlib
import difflib
import gc
import itertools
import os
import re
import warnings
import zlib
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from llvmlite import ir
from numba import njit, types
from numba.extending import intrinsic

from castigliano.errors import InputError, LogError, MissingExtraError
from castigliano.model import RobotModel

JOINT_STATE = "sensor_msgs/msg/JointState"
IMU = "sensor_msgs/msg/Imu"
WRENCH = "geometry_msgs/msg/WrenchStamped"
BOOL = "std_msgs/msg/Bool"
POSE = "geometry_msgs/msg/PoseStamped"

#: a gap between two samples of a resampled topic longer than this many of its median periods is NaN
GAP_PERIODS = 3.0
#: header ``frame_id`` values taken as world axes at the contact point for wrench topics (default)
WORLD_FRAMES: tuple[str, ...] = ("", "world", "map", "odom")
#: the link topic's default name
LINK_TOPIC = "/joint_states"
#: messages of each topic decoded both ways (the fixed-layout kernel and rosbags) and compared
CHECKED_MESSAGES = 16
#: rows fetched per SQLite batch
SQLITE_BATCH = 100_000
#: bytes of SQLite leaf pages read and scanned at once
DB3_READ_BYTES = 8 << 20
#: read MCAP chunks and SQLite rows directly (False: rosbags' message iterator, one message at a time)
FAST_PATH = True

_MAPPING_KEYS = frozenset(
    {"joint_states", "motor_states", "imu", "base_pose", "joints", "motors", "wrench", "contact", "wrench_frames"}
)


class BagWarning(UserWarning):
    """Something in a bag was not read (an unmapped joint or topic) or was read by a fallback rule."""


def is_bag(path: str | Path) -> bool:
    """Whether ``path`` is a ROS 2 bag: a directory with ``metadata.yaml``, a ``.mcap`` or a ``.db3`` file."""
    p = Path(path)
    if p.is_dir():
        return (p / "metadata.yaml").is_file()
    return p.suffix.lower() in (".mcap", ".db3")


def _rosbags() -> Any:
    try:
        import rosbags.rosbag2 as rb2
        import rosbags.typesys  # noqa: F401
    except ImportError as exc:  # pragma: no cover - the extra is installed in the test environment
        raise MissingExtraError("rosbags", "ros") from exc
    return rb2


# -- the mapping ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class BagMapping:
    """Which bag topic and which ``JointState`` name fills which log column.

    ``None`` (the default) means *found by name* (``docs/log-format.md`` § ROS 2 bags); an empty
    string means *none*.

    Attributes:
        joint_states: the link encoders' ``JointState`` topic, the master clock (default
            ``/joint_states``, else the only ``JointState`` topic without ``motor`` in its name).
        motor_states: the motor encoders' ``JointState`` topic (default: the only other
            ``JointState`` topic with ``motor`` in its name).
        imu: the ``sensor_msgs/msg/Imu`` topic (default: the only one).
        base_pose: a ``geometry_msgs/msg/PoseStamped`` topic of the base pose (only when given).
        joints: ``JointState`` name -> model joint on the link topic (default: equal names).
        motors: ``JointState`` name -> model joint for ``motor.<joint>`` (default: the joint's name
            on the motor topic, ``motor_<joint>`` or ``<joint>_motor`` on either topic).
        wrench: contact -> ``WrenchStamped`` topic (default: the topic whose name holds the
            contact's name as a word, e.g. ``/left/wrench`` for ``left``).
        contact: contact -> ``std_msgs/msg/Bool`` topic (default: as for ``wrench``).
        wrench_frames: header frame ids of wrench messages that are world axes at the contact point.
    """

    joint_states: str | None = None
    motor_states: str | None = None
    imu: str | None = None
    base_pose: str | None = None
    joints: Mapping[str, str] = field(default_factory=dict)
    motors: Mapping[str, str] = field(default_factory=dict)
    wrench: Mapping[str, str] = field(default_factory=dict)
    contact: Mapping[str, str] = field(default_factory=dict)
    wrench_frames: tuple[str, ...] = WORLD_FRAMES

    @classmethod
    def from_table(cls, table: Mapping[str, Any], parameter: str = "log") -> BagMapping:
        """A mapping from a parsed TOML table (the model file's ``[log]`` or a mapping file).

        Raises :class:`InputError` naming ``parameter.key`` for an unknown key or a wrong type."""
        if not isinstance(table, Mapping):
            raise InputError(f"must be a table, got {type(table).__name__}", parameter=parameter)
        unknown = sorted(set(table) - _MAPPING_KEYS)
        if unknown:
            close = difflib.get_close_matches(unknown[0], sorted(_MAPPING_KEYS), n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise InputError(
                f"unknown key {unknown[0]!r}{hint}; known keys: {', '.join(sorted(_MAPPING_KEYS))}",
                parameter=f"{parameter}.{unknown[0]}",
            )
        kw: dict[str, Any] = {}
        for key in ("joint_states", "motor_states", "imu", "base_pose"):
            if key in table:
                if not isinstance(table[key], str):
                    raise InputError(
                        f"must be a topic name (string), got {table[key]!r}", parameter=f"{parameter}.{key}"
                    )
                kw[key] = table[key]
        for key in ("joints", "motors", "wrench", "contact"):
            if key in table:
                sub = table[key]
                if not isinstance(sub, Mapping) or not all(
                    isinstance(k, str) and isinstance(v, str) for k, v in sub.items()
                ):
                    raise InputError("must be a table of strings", parameter=f"{parameter}.{key}")
                kw[key] = dict(sub)
        if "wrench_frames" in table:
            wf = table["wrench_frames"]
            if not isinstance(wf, list) or not all(isinstance(x, str) for x in wf):
                raise InputError("must be a list of frame ids (strings)", parameter=f"{parameter}.wrench_frames")
            kw["wrench_frames"] = tuple(wf)
        return cls(**kw)


def load_mapping(path: str | Path) -> BagMapping:
    """A mapping file (TOML): a ``[log]`` table, or the same keys at the top level."""
    import tomllib

    p = Path(path)
    try:
        spec = tomllib.loads(p.read_bytes().decode("utf-8-sig"))
    except OSError as exc:
        raise InputError(f"cannot read the mapping file {str(p)!r}: {exc}", parameter="mapping") from exc
    except (UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise InputError(f"{p}: not a valid TOML mapping file: {exc}", parameter="mapping") from exc
    if "log" in spec and set(spec) == {"log"}:
        return BagMapping.from_table(spec["log"], "log")
    return BagMapping.from_table(spec, "mapping")


def model_mapping(model: RobotModel) -> BagMapping:
    """The model file's ``[log]`` table (the defaults when it has none)."""
    table = model.spec.get("log") if model.spec else None
    return BagMapping() if table is None else BagMapping.from_table(table, "log")


def _as_mapping(mapping: BagMapping | Mapping[str, Any] | str | Path | None, model: RobotModel) -> BagMapping:
    if mapping is None:
        return model_mapping(model)
    if isinstance(mapping, BagMapping):
        return mapping
    if isinstance(mapping, str | Path):
        return load_mapping(mapping)
    return BagMapping.from_table(mapping, "mapping")


def check_mapping(m: BagMapping, model: RobotModel) -> None:
    """Mapped joints and contacts must exist in the model (:class:`InputError` naming the entry)."""
    joints = list(model.joint_names)
    motor_joints = [e.joint for e in model.elements if e.encoder]
    for key, table, known in (("joints", m.joints, joints), ("motors", m.motors, motor_joints)):
        for name, joint in table.items():
            if joint not in known:
                close = difflib.get_close_matches(joint, known, n=1)
                hint = f" (did you mean {close[0]!r}?)" if close else ""
                what = "joint" if key == "joints" else "SEA joint with a link encoder"
                raise InputError(
                    f"JointState name {name!r} is mapped to {joint!r}, not a {what} of the model{hint}; "
                    f"known: {', '.join(known)}",
                    parameter=f"log.{key}.{name}",
                )
    for key, table in (("wrench", m.wrench), ("contact", m.contact)):
        for contact in table:
            if contact not in model.contact_names:
                raise InputError(
                    f"unknown contact {contact!r}; the model's contacts: {', '.join(model.contact_names)}",
                    parameter=f"log.{key}.{contact}",
                )


# -- resampling -----------------------------------------------------------------------------------


def resample(
    t_src: np.ndarray,
    values: np.ndarray,
    t_dst: np.ndarray,
    *,
    hold: bool = False,
    gap_periods: float = GAP_PERIODS,
    copy: bool = True,
) -> np.ndarray:
    """``values`` sampled at ``t_src`` evaluated at ``t_dst`` (the master clock).

    Times are integers [ns], ``t_src`` strictly increasing. Linear interpolation between the
    bracketing samples ``i, i+1`` (``hold``: the value of sample ``i``, zero-order, for booleans);
    a time equal to a sample's gets that sample exactly. NaN before the first and after the last
    sample (no extrapolation) and where the bracketing samples are more than ``gap_periods``
    median periods apart. ``values`` is ``(n,)`` or ``(n, k)``; the result ``(len(t_dst),)`` or
    ``(len(t_dst), k)``, float64 (``copy=False``: ``values`` itself when ``t_src`` equals ``t_dst``).
    """
    t_src = np.asarray(t_src, dtype=np.int64)
    t_dst = np.asarray(t_dst, dtype=np.int64)
    y = np.asarray(values, dtype=np.float64)
    flat = y.ndim == 1
    y2 = y[:, None] if flat else y
    n = t_src.size
    if n and n == t_dst.size and np.array_equal(t_src, t_dst):  # on the master's clock already
        return y.copy() if copy else y
    out = np.full((t_dst.size, y2.shape[1]), np.nan)
    if n == 0 or t_dst.size == 0:
        return out[:, 0] if flat else out
    if n > 1 and np.any(np.diff(t_src) <= 0):
        raise InputError("the sample times must be strictly increasing", parameter="t_src")
    i = np.searchsorted(t_src, t_dst, side="right") - 1
    inside = (i >= 0) & (t_dst <= t_src[-1])
    ii = np.where(inside, i, 0)
    exact = inside & (t_src[ii] == t_dst)
    between = inside & ~exact
    if n > 1:
        period = float(np.median(np.diff(t_src)))
        jj = np.minimum(ii + 1, n - 1)
        gap = (t_src[jj] - t_src[ii]).astype(np.float64)
        between &= gap <= gap_periods * period
    rows = np.flatnonzero(exact)
    out[rows] = y2[ii[rows]]
    rows = np.flatnonzero(between)
    if rows.size:
        a = ii[rows]
        if hold:
            out[rows] = y2[a]
        else:
            w = ((t_dst[rows] - t_src[a]) / (t_src[a + 1] - t_src[a]).astype(np.float64))[:, None]
            out[rows] = y2[a] + (y2[a + 1] - y2[a]) * w
    return out[:, 0] if flat else out


# -- fixed CDR layouts ----------------------------------------------------------------------------


@dataclass(frozen=True)
class _Layout:
    """The byte layout of one topic's messages (CDR, little-endian), fixed by a reference message.

    ``fixed_*``: the bytes every message of this layout must repeat (the encapsulation, string
    lengths and characters, sequence counts), as 8-byte words at ``fixed_pos`` compared under
    ``fixed_mask`` with ``fixed_val`` (a message shorter than 8 bytes, a ``Bool``: byte by byte,
    ``fixed_bpos``, ``fixed_bval``); ``segments``: ``(source offset,
    bytes, destination offset)`` copied into a row of ``row_bytes`` (8 bytes of stamp, then the
    values: float64, a ``Bool`` in one byte); ``fields``: the value names."""

    length: int
    fixed_pos: np.ndarray
    fixed_mask: np.ndarray
    fixed_val: np.ndarray
    fixed_bpos: np.ndarray
    fixed_bval: np.ndarray
    segments: np.ndarray
    row_bytes: int
    fields: tuple[str, ...]
    frame_id: str | None
    has_stamp: bool
    velocities: bool = True  # JointState: the message has a velocity per name


class _Walk:
    """Walks a CDR payload (alignment relative to the 4-byte encapsulation header)."""

    def __init__(self, data: bytes):
        if len(data) < 4 or data[0:2] != b"\x00\x01":  # CDR little-endian only (the fast path)
            raise ValueError("not little-endian CDR")
        self.b = data
        self.pos = 4
        self.fixed: list[tuple[int, int]] = [(0, 2)]  # encapsulation kind; the options bytes vary
        self.segments: list[tuple[int, int]] = []

    def align(self, n: int) -> None:
        self.pos = 4 + -(-(self.pos - 4) // n) * n  # padding bytes: not checked

    def u32(self) -> int:
        self.align(4)
        if self.pos + 4 > len(self.b):
            raise ValueError("truncated")
        v = int.from_bytes(self.b[self.pos : self.pos + 4], "little")
        self.fixed.append((self.pos, self.pos + 4))
        self.pos += 4
        return v

    def string(self) -> str:
        n = self.u32()
        if n < 1 or self.pos + n > len(self.b):
            raise ValueError("bad string")
        s = self.b[self.pos : self.pos + n - 1].decode("utf-8")
        self.fixed.append((self.pos, self.pos + n))
        self.pos += n
        return s

    def header(self) -> str:
        self.segments.append((4, 8))  # stamp: int32 sec, uint32 nanosec
        self.pos = 12
        return self.string()

    def doubles(self, k: int) -> None:
        if k:
            self.align(8)
            if self.pos + 8 * k > len(self.b):
                raise ValueError("truncated")
            self.segments.append((self.pos, 8 * k))
            self.pos += 8 * k

    def skip_doubles(self, k: int) -> None:
        if k:
            self.align(8)
            self.pos += 8 * k

    def layout(self, fields: Sequence[str], *, frame_id: str | None, has_stamp: bool, **kw: Any) -> _Layout:
        if self.pos > len(self.b) or len(self.b) - self.pos >= 8:  # at most a trailing alignment pad
            raise ValueError("unexpected length")
        L = len(self.b)
        mask = np.zeros(L, dtype=bool)
        for a, b in self.fixed:
            mask[a:b] = True
        raw = np.frombuffer(self.b, np.uint8)
        words = sorted({min(8 * (i // 8), L - 8) for i in np.flatnonzero(mask)}) if L >= 8 else []
        pos = np.array(words, dtype=np.int64)
        wmask = np.array([(mask[w : w + 8] * np.uint8(255)).view("<u8")[0] for w in words], dtype=np.uint64)
        val = np.array([raw[w : w + 8].copy().view("<u8")[0] for w in words], dtype=np.uint64) & wmask
        bpos = np.flatnonzero(mask).astype(np.int64) if L < 8 else np.zeros(0, dtype=np.int64)
        bval = raw[bpos].copy()
        segs, dst = [], 0 if has_stamp else 8
        for src, n in self.segments:
            segs.append((src, n, dst))
            dst += n
        row = max(dst, 16) if not has_stamp else dst
        row = -(-row // 8) * 8
        segments = np.array(segs, dtype=np.int64).reshape(-1, 3)
        return _Layout(L, pos, wmask, val, bpos, bval, segments, row, tuple(fields), frame_id, has_stamp, **kw)


_IMU_FIELDS = (
    "orientation.x", "orientation.y", "orientation.z", "orientation.w", "orientation_covariance0",
    "angular_velocity.x", "angular_velocity.y", "angular_velocity.z", "angular_velocity_covariance0",
    "linear_acceleration.x", "linear_acceleration.y", "linear_acceleration.z", "linear_acceleration_covariance0",
)  # fmt: skip
_WRENCH_FIELDS = ("force.x", "force.y", "force.z", "torque.x", "torque.y", "torque.z")
_POSE_FIELDS = ("position.x", "position.y", "position.z", "orientation.x", "orientation.y", "orientation.z",
                "orientation.w")  # fmt: skip


def _layout(msgtype: str, data: bytes, velocities: bool = True) -> _Layout:
    """The fixed layout of a message like ``data`` (ValueError if it has none); ``velocities``:
    read a ``JointState``'s velocities (when it has one per name)."""
    w = _Walk(data)
    if msgtype == BOOL:
        if len(data) < 5:
            raise ValueError("truncated")
        w.segments.append((4, 1))
        w.pos = 5
        return w.layout(("data",), frame_id=None, has_stamp=False)
    frame = w.header()
    if msgtype == JOINT_STATE:
        names = [w.string() for _ in range(w.u32())]
        npos = w.u32()
        w.doubles(npos)
        nvel = w.u32()
        if nvel == len(names) and velocities:
            w.doubles(nvel)
        else:
            w.skip_doubles(nvel)
        w.skip_doubles(w.u32())  # effort: not read
        if npos != len(names) or len(set(names)) != len(names):
            raise ValueError("positions do not match the names")
        vel = nvel == len(names) and velocities
        fields = [f"position.{n}" for n in names] + ([f"velocity.{n}" for n in names] if vel else [])
        return w.layout(fields, frame_id=frame, has_stamp=True, velocities=vel)
    if msgtype == IMU:
        w.align(8)
        base = w.pos
        for off, k in ((0, 4), (32, 1), (104, 3), (128, 1), (200, 3), (224, 1)):  # the 13 values of _IMU_FIELDS
            w.segments.append((base + off, 8 * k))
        w.pos = base + 8 * 37
        return w.layout(_IMU_FIELDS, frame_id=frame, has_stamp=True)
    if msgtype in (WRENCH, POSE):
        w.doubles(6 if msgtype == WRENCH else 7)
        return w.layout(_WRENCH_FIELDS if msgtype == WRENCH else _POSE_FIELDS, frame_id=frame, has_stamp=True)
    raise ValueError(f"no layout for {msgtype}")


def _fields_of(msgtype: str, msg: Any) -> tuple[int, str | None, dict[str, float], bool]:
    """``(stamp [ns], frame_id, {field: value}, has_velocities)`` of a message deserialized by rosbags."""
    if msgtype == BOOL:
        return 0, None, {"data": float(bool(msg.data))}, True
    st = msg.header.stamp
    stamp = int(st.sec) * 1_000_000_000 + int(st.nanosec)
    frame = str(msg.header.frame_id)
    if msgtype == JOINT_STATE:
        names = [str(n) for n in msg.name]
        pos = np.asarray(msg.position, dtype=float)
        vel = np.asarray(msg.velocity, dtype=float)
        out = {f"position.{n}": float(v) for n, v in zip(names, pos)}
        has_vel = vel.size == len(names)
        if has_vel:
            out.update({f"velocity.{n}": float(v) for n, v in zip(names, vel)})
        return stamp, frame, out, has_vel
    if msgtype == IMU:
        o, a, lin = msg.orientation, msg.angular_velocity, msg.linear_acceleration
        vals = (o.x, o.y, o.z, o.w, msg.orientation_covariance[0], a.x, a.y, a.z, msg.angular_velocity_covariance[0],
                lin.x, lin.y, lin.z, msg.linear_acceleration_covariance[0])  # fmt: skip
        return stamp, frame, dict(zip(_IMU_FIELDS, map(float, vals))), True
    if msgtype == WRENCH:
        f, t = msg.wrench.force, msg.wrench.torque
        return stamp, frame, dict(zip(_WRENCH_FIELDS, map(float, (f.x, f.y, f.z, t.x, t.y, t.z)))), True
    if msgtype == POSE:
        p, o = msg.pose.position, msg.pose.orientation
        return stamp, frame, dict(zip(_POSE_FIELDS, map(float, (p.x, p.y, p.z, o.x, o.y, o.z, o.w)))), True
    raise ValueError(msgtype)  # pragma: no cover - only the types above are decoded


@intrinsic
def _u64(typingctx, buf, pos):  # pragma: no cover - compiled
    """The little-endian uint64 at byte ``pos`` of the uint8 array ``buf``: one unaligned load (x86,
    ARM64 and the other little-endian targets numba supports; no bounds check)."""
    sig = types.uint64(buf, types.int64)

    def codegen(context, builder, signature, args):  # type: ignore[no-untyped-def]
        ary = context.make_array(signature.args[0])(context, builder, args[0])
        ptr = builder.bitcast(builder.gep(ary.data, [args[1]]), ir.IntType(64).as_pointer())
        return builder.load(ptr, align=1)

    return sig, codegen


@njit(cache=True)
def _extract(buf, start, length, ref_len, fixed_pos, fixed_mask, fixed_val, fixed_bpos, fixed_bval, segments, out,
             row0):  # pragma: no cover
    """Copy the value segments of every message of ``ref_len`` bytes whose fixed bytes match into
    ``out[row0 + i]`` (uint8 rows, 8-byte aligned); returns a mask of the messages copied (numba)."""
    n = start.size
    ok = np.zeros(n, dtype=np.bool_)
    nf = fixed_pos.size
    out64 = out.reshape(-1).view(np.uint64)
    words = out.shape[1] // 8
    for i in range(n):
        if length[i] != ref_len:
            continue
        s = start[i]
        bad = np.uint64(0)
        for j in range(nf):
            bad |= (_u64(buf, s + fixed_pos[j]) & fixed_mask[j]) ^ fixed_val[j]
        for j in range(fixed_bpos.size):
            bad |= np.uint64(buf[s + fixed_bpos[j]] ^ fixed_bval[j])
        if bad != 0:
            continue
        ok[i] = True
        r = row0 + i
        for k in range(segments.shape[0]):
            src = s + segments[k, 0]
            nb = segments[k, 1]
            dst = segments[k, 2]
            if nb % 8 == 0 and dst % 8 == 0:
                w0 = r * words + dst // 8
                for w in range(nb // 8):
                    out64[w0 + w] = _u64(buf, src + 8 * w)
            else:
                for b in range(nb):
                    out[r, dst + b] = buf[src + b]
    return ok


@njit(cache=True)
def _scan_mcap(buf, channels):  # pragma: no cover - numba
    """The message records of ``channels`` in an MCAP chunk's records: their channel, data start,
    data length and log time [ns]. Stops (returns ``bad``) at a malformed record."""
    n = buf.size
    cap = n // 31 + 1
    ch = np.empty(cap, dtype=np.int64)
    st = np.empty(cap, dtype=np.int64)
    ln = np.empty(cap, dtype=np.int64)
    tm = np.empty(cap, dtype=np.int64)
    m = 0
    pos = 0
    bad = False
    while pos < n:
        if pos + 9 > n:
            bad = True
            break
        op = buf[pos]
        size = np.int64(_u64(buf, pos + 1))
        if size < 0 or pos + 9 + size > n:
            bad = True
            break
        if op == 5:
            if size < 22:
                bad = True
                break
            c = np.int64(buf[pos + 9]) | (np.int64(buf[pos + 10]) << 8)
            for k in range(channels.size):
                if channels[k] == c:
                    ch[m] = c
                    st[m] = pos + 31
                    ln[m] = size - 22
                    tm[m] = np.int64(_u64(buf, pos + 15))
                    m += 1
                    break
        pos += 9 + size
    return ch[:m], st[:m], ln[:m], tm[:m], bad


@njit(cache=True)
def _varint(buf, pos):  # pragma: no cover - numba
    """A SQLite varint at ``pos``: (value, position after it)."""
    v = np.int64(0)
    for k in range(8):
        b = np.int64(buf[pos + k])
        v = (v << 7) | (b & 0x7F)
        if b < 0x80:
            return v, pos + k + 1
    return (v << 8) | np.int64(buf[pos + 8]), pos + 9


@njit(cache=True)
def _be_int(buf, pos, nbytes):  # pragma: no cover - numba
    """A big-endian two's-complement integer of ``nbytes`` (1-8) at ``pos``."""
    v = np.int64(0)
    for k in range(nbytes):
        v = (v << 8) | np.int64(buf[pos + k])
    if nbytes < 8 and v >= (np.int64(1) << (8 * nbytes - 1)):
        v -= np.int64(1) << (8 * nbytes)
    return v


@njit(cache=True)
def _btree_children(page, hdr):  # pragma: no cover - numba
    """The child page numbers of an interior table b-tree page, left to right (-1 at a malformed page)."""
    n = (np.int64(page[hdr + 3]) << 8) | page[hdr + 4]
    out = np.empty(n + 1, dtype=np.int64)
    size = page.size
    for i in range(n):
        p = hdr + 12 + 2 * i
        if p + 2 > size:
            out[:] = -1
            return out
        c = (np.int64(page[p]) << 8) | page[p + 1]
        if c + 4 > size:
            out[:] = -1
            return out
        out[i] = _be_int(page, c, 4)
    out[n] = _be_int(page, hdr + 8, 4)
    return out


@njit(cache=True)
def _scan_db3_leaves(buf, npages, page_size, usable, topic_ids, last_rowid):  # pragma: no cover - numba
    """The rows of ``npages`` leaf pages of the ``messages`` table (rosbag2's schema: ``id INTEGER
    PRIMARY KEY, topic_id, timestamp, data``) laid one after another in ``buf``: every row's topic id,
    and for the rows of ``topic_ids`` their data start, data length and timestamp. ``bad``: a page or
    row this reader does not handle (not a leaf, another record layout, a row of ``topic_ids`` that
    overflows its page, rowids not increasing), for SQLite itself to read."""
    cap = npages * (usable // 9 + 1)  # a row takes at least 7 bytes and its 2-byte pointer
    tid = np.empty(cap, dtype=np.int64)
    st = np.empty(cap, dtype=np.int64)
    ln = np.empty(cap, dtype=np.int64)
    tm = np.empty(cap, dtype=np.int64)
    m = 0
    total = 0
    x = usable - 35  # the largest payload kept whole in a table leaf page
    prev = last_rowid
    for pg in range(npages):
        base = pg * page_size
        if buf[base] != 13:
            return tid[:0], st[:0], ln[:0], tm[:0], total, prev, True
        ncell = (np.int64(buf[base + 3]) << 8) | buf[base + 4]
        if 9 * ncell > usable:
            return tid[:0], st[:0], ln[:0], tm[:0], total, prev, True
        for i in range(ncell):
            cp = base + 8 + 2 * i
            c = base + ((np.int64(buf[cp]) << 8) | buf[cp + 1])
            if c < base + 8 + 2 * ncell or c >= base + usable:  # (``buf`` has 64 bytes of slack at its end)
                return tid[:0], st[:0], ln[:0], tm[:0], total, prev, True
            plen, p = _varint(buf, c)
            rowid, p = _varint(buf, p)
            if rowid <= prev:
                return tid[:0], st[:0], ln[:0], tm[:0], total, prev, True
            prev = rowid
            rec = p
            hsize, h = _varint(buf, rec)
            t0, h = _varint(buf, h)
            t1, h = _varint(buf, h)
            t2, h = _varint(buf, h)
            t3, h = _varint(buf, h)
            if (h > rec + hsize or t0 != 0 or t1 < 1 or t1 > 9 or t1 == 7 or t2 < 1 or t2 > 9 or t2 == 7
                    or t3 < 12 or t3 % 2 == 1):
                return tid[:0], st[:0], ln[:0], tm[:0], total, prev, True
            n1 = t1 if t1 <= 4 else (6 if t1 == 5 else (8 if t1 == 6 else 0))
            n2 = t2 if t2 <= 4 else (6 if t2 == 5 else (8 if t2 == 6 else 0))
            p = rec + hsize
            if p + n1 + n2 > base + usable:
                return tid[:0], st[:0], ln[:0], tm[:0], total, prev, True
            topic = _be_int(buf, p, n1) if n1 else np.int64(t1 - 8)
            stamp = _be_int(buf, p + n1, n2) if n2 else np.int64(t2 - 8)
            dlen = (t3 - 12) // 2
            total += 1
            for k in range(topic_ids.size):
                if topic_ids[k] == topic:
                    dstart = p + n1 + n2
                    if plen > x or dstart + dlen > base + usable or dstart + dlen != rec + plen:
                        return tid[:0], st[:0], ln[:0], tm[:0], total, prev, True  # overflow pages
                    tid[m] = topic
                    st[m] = dstart
                    ln[m] = dlen
                    tm[m] = stamp
                    m += 1
                    break
    return tid[:m], st[:m], ln[:m], tm[:m], total, prev, False


# -- one topic ------------------------------------------------------------------------------------


@dataclass
class _Topic:
    """One topic, decoded: sorted unique stamps [ns] and the value columns (NaN where absent)."""

    name: str
    msgtype: str
    stamp_ns: np.ndarray
    fields: tuple[str, ...]
    values: np.ndarray
    frames: set[str]
    velocities: bool
    notes: list[str]
    latency_ns: float | None = None  # median receive time - header stamp

    def column(self, name: str) -> np.ndarray:
        return self.values[:, self.fields.index(name)]


class _Decoder:
    """Accumulates one topic's messages, batch by batch (see the module docstring)."""

    def __init__(self, topic: str, msgtype: str, typestore: Any, expected: int, velocities: bool = True):
        self.topic, self.msgtype, self.ts = topic, msgtype, typestore
        self.velocities = velocities
        self.layout: _Layout | None = None
        self.no_layout = False
        self.out = np.zeros((max(expected, 1), 16), dtype=np.uint8)
        self.n = 0
        self.recv: list[np.ndarray] = []
        self.slow: list[tuple[int, int, str | None, dict[str, float], bool]] = []
        self.checked = 0
        self.mismatch = False

    def _grow(self, need: int) -> None:
        if need > self.out.shape[0]:
            more = np.zeros((max(need, 2 * self.out.shape[0]), self.out.shape[1]), dtype=np.uint8)
            more[: self.n] = self.out[: self.n]
            self.out = more

    def _deserialize(self, data: bytes) -> tuple[int, str | None, dict[str, float], bool]:
        try:
            msg = self.ts.deserialize_cdr(data, self.msgtype)
        except Exception as exc:
            raise LogError(
                f"topic {self.topic!r}: a {self.msgtype} message cannot be deserialized: {type(exc).__name__}: {exc}"
            ) from exc
        return _fields_of(self.msgtype, msg)

    def feed(self, buf: np.ndarray, start: np.ndarray, length: np.ndarray, recv: np.ndarray) -> None:
        m = start.size
        if m == 0:
            return
        if self.layout is None and not self.no_layout:
            first = bytes(buf[start[0] : start[0] + length[0]])
            try:
                self.layout = _layout(self.msgtype, first, self.velocities)
            except (ValueError, UnicodeDecodeError):
                self.no_layout = True
            else:
                if self.layout.row_bytes > self.out.shape[1]:
                    self.out = np.zeros((self.out.shape[0], self.layout.row_bytes), dtype=np.uint8)
        self._grow(self.n + m)
        if self.layout is not None:
            lay = self.layout
            ok = _extract(buf, start, length, lay.length, lay.fixed_pos, lay.fixed_mask, lay.fixed_val, lay.fixed_bpos,
                          lay.fixed_bval, lay.segments, self.out, self.n)  # fmt: skip
        else:
            ok = np.zeros(m, dtype=bool)
        if self.layout is not None and self.checked < CHECKED_MESSAGES:
            first = self.checked == 0
            for i in np.flatnonzero(ok)[: CHECKED_MESSAGES - self.checked]:
                if not self._check(bytes(buf[start[i] : start[i] + length[i]]), self.n + int(i)):
                    if not first:  # pragma: no cover - rows of this layout were checked before
                        raise LogError(f"topic {self.topic!r}: the fixed-layout decoder disagrees with rosbags")
                    self.layout, self.no_layout = None, True  # rosbags decodes the whole topic
                    self.mismatch = True
                    ok = np.zeros(m, dtype=bool)
                    break
                self.checked += 1
        for i in np.flatnonzero(~ok):
            stamp, frame, vals, vel = self._deserialize(bytes(buf[start[i] : start[i] + length[i]]))
            if not self.velocities:
                vals = {f: v for f, v in vals.items() if not f.startswith("velocity.")}
            self.slow.append((self.n + int(i), stamp, frame, vals, vel))
        self.recv.append(np.asarray(recv, dtype=np.int64))
        self.n += m

    def _fast_row(self, row: int) -> tuple[int, np.ndarray]:
        lay = self.layout
        assert lay is not None
        r = self.out[row, : lay.row_bytes]
        stamp = int(r[0:4].view("<i4")[0]) * 1_000_000_000 + int(r[4:8].view("<u4")[0]) if lay.has_stamp else 0
        if self.msgtype == BOOL:
            return stamp, np.array([float(r[8] != 0)])
        return stamp, r[8:].view("<f8")[: len(lay.fields)]

    def _check(self, data: bytes, row: int) -> bool:
        """Whether the kernel's values of one message equal rosbags'."""
        assert self.layout is not None
        stamp, frame, vals, vel = self._deserialize(data)
        vel = vel and self.velocities
        fstamp, fvals = self._fast_row(row)
        ref = np.array([vals.get(f, np.nan) for f in self.layout.fields])
        if self.msgtype == JOINT_STATE and self.layout.velocities != vel:
            return False
        return fstamp == stamp and frame == self.layout.frame_id and np.array_equal(fvals, ref, equal_nan=True)

    def finish(self) -> _Topic:
        n = self.n
        recv = np.concatenate(self.recv) if self.recv else np.zeros(0, dtype=np.int64)
        lay = self.layout
        fields = list(lay.fields) if lay is not None else []
        for _, _, _, vals, _ in self.slow:
            for f in vals:
                if f not in fields:
                    fields.append(f)
        if self.msgtype == JOINT_STATE:  # positions first, then velocities, in first-seen order
            fields = [f for f in fields if f.startswith("position.")] + [f for f in fields if f.startswith("velocity.")]
        stamp = np.zeros(n, dtype=np.int64)
        frames: set[str] = set()
        velocities = True
        slow_rows = np.array([s[0] for s in self.slow], dtype=np.int64)
        if lay is None:
            values = np.full((n, len(fields)), np.nan)
        else:
            rows = self.out[:n]  # the kernel's rows: 8 bytes of stamp, then the values (views, no copy)
            if lay.has_stamp:
                stamp = rows[:, 0:4].view("<i4")[:, 0] * np.int64(1_000_000_000) + rows[:, 4:8].view("<u4")[:, 0]
            if self.msgtype == BOOL:
                block = (rows[:, 8:9] != 0).astype(np.float64)
            else:
                block = rows[:, 8 : 8 + 8 * len(lay.fields)].view("<f8")
            if fields == list(lay.fields):
                values = block
            else:
                values = np.full((n, len(fields)), np.nan)
                values[:, [fields.index(f) for f in lay.fields]] = block
            if slow_rows.size < n:
                if lay.frame_id is not None:
                    frames.add(lay.frame_id)
                velocities = lay.velocities
        if slow_rows.size:
            values[slow_rows] = np.nan
        index = {f: j for j, f in enumerate(fields)}
        for row, st, frame, vals, vel in self.slow:
            stamp[row] = st
            for f, v in vals.items():
                values[row, index[f]] = v
            if frame is not None:
                frames.add(frame)
            velocities &= vel
        notes: list[str] = []
        latency = None
        if self.msgtype == BOOL:
            stamp = recv.copy()
        else:
            zero = stamp == 0
            if zero.any():
                notes.append(
                    f"topic {self.topic!r}: {int(zero.sum())} of {n} messages have a zero header stamp: their bag "
                    "receive time is used"
                )
                stamp = np.where(zero, recv, stamp)
            if (~zero).any():
                latency = float(np.median((recv - stamp)[~zero]))
        if self.mismatch:  # pragma: no cover - a layout rosbags reads otherwise
            notes.append(f"topic {self.topic!r}: the fixed-layout decoder disagreed with rosbags on the first "
                         "message: every message was deserialized by rosbags (slow)")  # fmt: skip
        elif lay is None and n:
            notes.append(f"topic {self.topic!r}: its first message has no fixed layout (big-endian CDR, positions not "
                         f"matching the names, ...): {n} messages deserialized one by one (slow)")  # fmt: skip
        if len(self.slow) and lay is not None:
            notes.append(
                f"topic {self.topic!r}: {len(self.slow)} of {n} messages differ from the first one's layout "
                "(names, frame id or sizes) and were deserialized one by one (slow)"
            )
        order = np.argsort(stamp, kind="stable") if n > 1 and np.any(np.diff(stamp) < 0) else None
        if order is not None:
            stamp, values = stamp[order], values[order]
        if n > 1:
            keep = np.concatenate([[True], np.diff(stamp) > 0])
            if not keep.all():
                notes.append(
                    f"topic {self.topic!r}: {int((~keep).sum())} messages repeat an earlier stamp: the first one "
                    "is kept"
                )
                stamp, values = stamp[keep], values[keep]
        return _Topic(self.topic, self.msgtype, stamp, tuple(fields), values, frames, velocities, notes, latency)


# -- the bag --------------------------------------------------------------------------------------


class _Unusual(Exception):
    """A SQLite 3 bag the page reader does not read (a layout, a row or a file it does not expect)."""


def _db3_files(path: Path) -> tuple[list[Path], dict[str, int]] | None:
    """The ``.db3`` files of an uncompressed SQLite 3 bag and its metadata's message counts per topic
    (none for a ``.db3`` file alone); None for any other bag, or metadata this does not parse."""
    if path.is_file():
        return ([path], {}) if path.suffix.lower() == ".db3" else None
    try:
        from ruamel.yaml import YAML

        info = YAML(typ="safe").load((path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
        if info.get("storage_identifier") != "sqlite3" or info.get("compression_mode") or info.get(
            "compression_format"
        ):
            return None
        files = [path / str(f) for f in info["relative_file_paths"]]
        counts: dict[str, int] = {}
        for t in info.get("topics_with_message_count") or ():
            name = str(t["topic_metadata"]["name"])
            counts[name] = counts.get(name, 0) + int(t["message_count"])
    except Exception:  # rosbags reads it, or says what is wrong with it
        return None
    if not files or not all(f.suffix.lower() == ".db3" and f.is_file() for f in files):
        return None
    return files, counts


class _Db3:
    """One rosbag2 SQLite 3 file, its ``messages`` table read from the file's pages.

    SQLite's row interface costs ~1 us a row and rosbags' ``Reader.open`` counts each topic's rows
    with a join over the whole table; here ``sqlite3`` (read-only, immutable as rosbags opens it)
    gives only the schema, the topics, the table's root page and its row count, and the table's
    b-tree is walked from the file: its interior pages level by level, then its leaf pages in rowid
    (= receive) order, read in runs into one reusable buffer and scanned by a compiled kernel
    (:func:`_scan_db3_leaves`) whose rows feed the decoders as the MCAP records do. Anything else
    (another column layout, a row of a read topic spilling onto overflow pages, a write-ahead log,
    fewer rows found than SQLite counts) raises :class:`_Unusual`: rosbags and SQLite read the bag."""

    def __init__(self, path: Path):
        import sqlite3
        from urllib.parse import quote

        self.path = path
        wal = Path(f"{path}-wal")
        if wal.exists() and wal.stat().st_size:
            raise _Unusual("a write-ahead log")
        self.conn = sqlite3.connect(f"file:{quote(str(path.resolve()))}?mode=ro&immutable=1", uri=True)
        try:
            cols = [(r[1], r[2].upper(), r[5]) for r in self.conn.execute("PRAGMA table_info(messages)")]
            if [c[0] for c in cols[:4]] != ["id", "topic_id", "timestamp", "data"] or cols[0][1:] != ("INTEGER", 1):
                raise _Unusual("another messages table")
            self.topics: dict[int, tuple[str, str]] = {}
            for i, name, msgtype, fmt in self.conn.execute("SELECT id, name, type, serialization_format FROM topics"):
                if fmt != "cdr":
                    raise _Unusual(f"serialization format {fmt!r}")
                self.topics[int(i)] = (str(name), str(msgtype))
            (root,) = self.conn.execute("SELECT rootpage FROM sqlite_master WHERE type='table' AND name='messages'"
                                        ).fetchone()  # fmt: skip
            self.root = int(root)
            (self.rows,) = self.conn.execute("SELECT count(*) FROM messages").fetchone()
            with open(path, "rb") as f:
                head = f.read(100)
            if len(head) < 100 or head[:16] != b"SQLite format 3\x00":
                raise _Unusual("not a SQLite 3 file")
            ps = int.from_bytes(head[16:18], "big")
            self.page_size = 65536 if ps == 1 else ps
            self.usable = self.page_size - head[20]
        except BaseException:
            self.conn.close()
            raise

    def close(self) -> None:
        self.conn.close()

    def counts(self) -> dict[int, int]:
        return dict(self.conn.execute("SELECT topic_id, count(*) FROM messages GROUP BY topic_id").fetchall())

    def _pread(self, fd: int, view: memoryview, offset: int) -> None:
        got = 0
        while got < len(view):
            k = os.preadv(fd, [view[got:]], offset + got)
            if not k:
                raise _Unusual("the file ends inside the table")
            got += k

    def _leaves(self, fd: int) -> np.ndarray:
        """The table's leaf pages in key order (every leaf of a SQLite b-tree is at the same depth)."""
        ps = self.page_size
        page = np.empty(ps, dtype=np.uint8)
        level = np.array([self.root], dtype=np.int64)
        for _ in range(64):
            self._pread(fd, memoryview(page), (int(level[0]) - 1) * ps)
            if page[0] == 13:
                return level
            if page[0] != 5:
                raise _Unusual("not a table b-tree page")
            nxt = []
            for pg in level:
                if pg != level[0]:
                    self._pread(fd, memoryview(page), (int(pg) - 1) * ps)
                if page[0] != 5:
                    raise _Unusual("an unbalanced b-tree")
                kids = _btree_children(page, 0)
                if kids.size and kids.min() < 2:
                    raise _Unusual("a malformed interior page")
                nxt.append(kids)
            level = np.concatenate(nxt)
        raise _Unusual("a b-tree 64 levels deep")

    def read(self, decs: Mapping[str, _Decoder]) -> None:
        ids = {i: name for i, (name, _) in self.topics.items() if name in decs}
        if not ids:
            return
        id_arr = np.array(sorted(ids), dtype=np.int64)
        ps, chunk = self.page_size, max(1, DB3_READ_BYTES // self.page_size)
        scratch = np.empty(chunk * ps + 64, dtype=np.uint8)  # slack: the kernel reads a cell's varints unchecked
        view = memoryview(scratch)
        fd = os.open(self.path, os.O_RDONLY)
        try:
            leaves = self._leaves(fd)
            if leaves.size and leaves.min() < 2:
                raise _Unusual("a leaf on the first page")
            found, last = 0, np.int64(np.iinfo(np.int64).min)
            for a in range(0, leaves.size, chunk):
                pages = leaves[a : a + chunk]
                cut = np.flatnonzero(np.diff(pages) != 1) + 1  # runs of consecutive pages: one read each
                for s, e in zip(np.r_[0, cut], np.r_[cut, pages.size]):
                    self._pread(fd, view[s * ps : e * ps], (int(pages[s]) - 1) * ps)
                tid, start, length, recv, total, last, bad = _scan_db3_leaves(scratch, pages.size, ps, self.usable,
                                                                             id_arr, last)  # fmt: skip
                if bad:
                    raise _Unusual("a row this reader does not read")
                found += total
                for cid, topic in ids.items():
                    sel = tid == cid
                    if sel.all():
                        decs[topic].feed(scratch, start, length, recv)
                    elif sel.any():
                        decs[topic].feed(scratch, start[sel], length[sel], recv[sel])
            if found != self.rows:
                raise _Unusual(f"{found} rows found, {self.rows} counted")
        finally:
            os.close(fd)


class _Bag:
    """An open rosbag2 bag (rosbags' Reader) and a reader of raw message batches per topic."""

    def __init__(self, path: Path, exact_counts: bool = False):
        rb2 = _rosbags()
        from rosbags.typesys import Stores, get_typestore

        self.path = path
        self.reader: Any = None
        self.typestore = get_typestore(Stores.LATEST)
        self.topics: dict[str, str] = {}
        self.counts: dict[str, int] = {}
        self.db3: list[_Db3] | None = None
        found = _db3_files(path) if FAST_PATH else None
        if found is not None:  # SQLite 3: the page reader, without rosbags' Reader.open (its counts: ~10 s an hour)
            import sqlite3

            self.db3 = []
            try:
                for f in found[0]:
                    self.db3.append(_Db3(f))
            except (_Unusual, sqlite3.Error, OSError, TypeError, ValueError):
                self._close_db3()
            else:
                try:
                    for db in self.db3:
                        self._add_topics((msgtype, name) for name, msgtype in db.topics.values())
                except LogError:
                    self._close_db3()
                    raise
                if found[1] and set(found[1]) >= set(self.topics):
                    self.counts = found[1]
                else:
                    for db in self.db3:
                        per = db.counts() if exact_counts else {i: db.rows for i in db.topics}  # a bound, to allocate
                        for i, n in per.items():
                            if i in db.topics:
                                t = db.topics[i][0]
                                self.counts[t] = self.counts.get(t, 0) + int(n)
                return
        self._open_reader(rb2)

    def _close_db3(self) -> None:
        for db in self.db3 or ():
            db.close()
        self.db3 = None

    def _add_topics(self, pairs: Any) -> None:
        for msgtype, topic in pairs:
            if topic in self.topics and self.topics[topic] != msgtype:
                raise LogError(
                    f"topic {topic!r} carries two message types ({self.topics[topic]}, {msgtype})", path=str(self.path)
                )
            self.topics[topic] = msgtype

    def _open_reader(self, rb2: Any) -> None:
        """rosbags' Reader: every bag but an uncompressed SQLite 3 one, and the fallback for those."""
        try:
            reader = rb2.Reader(self.path)
            reader.open()
        except Exception as exc:  # ReaderError, FileNotFoundError, yaml errors, a corrupt file
            raise LogError(f"cannot open the ROS 2 bag: {type(exc).__name__}: {exc}", path=str(self.path)) from exc
        self.reader = reader
        self.topics, self.counts = {}, {}
        self._add_topics((c.msgtype, c.topic) for c in self.reader.connections)
        for c in self.reader.connections:
            self.counts[c.topic] = self.counts.get(c.topic, 0) + int(c.msgcount)

    def close(self) -> None:
        self._close_db3()
        if self.reader is not None:
            self.reader.close()

    def __enter__(self) -> _Bag:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _storages(self) -> list[Any]:
        st = self.reader.storage
        return list(st.storages) if hasattr(st, "storages") else [st]

    def decode(self, topics: Sequence[str], positions_only: Sequence[str] = ()) -> dict[str, _Topic]:
        """Every message of ``topics``, decoded; one pass over the bag's storage. ``positions_only``:
        JointState topics whose velocities are not read."""
        def decoders() -> dict[str, _Decoder]:
            return {t: _Decoder(t, self.topics[t], self.typestore, self.counts.get(t, 0), t not in positions_only)
                    for t in topics}  # fmt: skip

        decs = decoders()
        if not decs:
            return {}
        if self.db3 is not None:
            try:
                with self._errors():
                    for db in self.db3:
                        db.read(decs)
                return {t: d.finish() for t, d in decs.items()}
            except _Unusual:  # SQLite itself reads this bag, through rosbags
                self._close_db3()
                self._open_reader(_rosbags())
                decs = decoders()
        import rosbags.rosbag2.storage_mcap as smcap
        from rosbags.rosbag2.storage_sqlite3 import Sqlite3Reader

        storages = self._storages()
        message_compressed = getattr(self.reader.storage, "metadata", None) is not None and (
            getattr(self.reader.storage.metadata, "compression_mode", None) == "message"
        )
        # the fast paths use rosbags' storage objects (its MCAP chunk index, its SQLite connection): any
        # other layout of those internals, or a bag they cannot serve, goes through the message iterator
        mcap_ok = hasattr(smcap, "DECOMPRESSORS")
        fast = FAST_PATH and not message_compressed and all(
            (isinstance(s, smcap.McapReader) and mcap_ok and getattr(s, "chunks", None) and hasattr(s, "bio"))
            or (isinstance(s, Sqlite3Reader) and getattr(s, "dbconn", None) is not None)
            for s in storages
        )
        with self._errors():
            if fast:
                for s in storages:
                    if isinstance(s, smcap.McapReader):
                        self._mcap(s, decs)
                    else:
                        self._sqlite(s, decs)
            else:
                self._generic(decs)
        return {t: d.finish() for t, d in decs.items()}

    @contextlib.contextmanager
    def _errors(self) -> Iterator[None]:
        """A reader's error as a LogError naming the bag (:class:`_Unusual` passes)."""
        try:
            yield
        except (LogError, _Unusual) as exc:
            if isinstance(exc, LogError) and exc.path is None:
                exc.path = str(self.path)
                exc.args = (f"[{self.path}] {exc.args[0]}",)
            raise
        except Exception as exc:  # a corrupt container
            raise LogError(f"cannot read the bag's messages: {type(exc).__name__}: {exc}", path=str(self.path)) from exc

    def _generic(self, decs: Mapping[str, _Decoder]) -> None:
        """rosbags' message iterator (compressed messages, unindexed MCAP): one message at a time."""
        conns = [c for c in self.reader.connections if c.topic in decs]
        pending: dict[str, tuple[list[bytes], list[int]]] = {t: ([], []) for t in decs}

        def flush(t: str) -> None:
            datas, recv = pending[t]
            if datas:
                lens = np.array([len(d) for d in datas], dtype=np.int64)
                starts = np.concatenate([[0], np.cumsum(lens)[:-1]]).astype(np.int64)
                decs[t].feed(np.frombuffer(b"".join(datas), np.uint8), starts, lens, np.array(recv, dtype=np.int64))
                pending[t] = ([], [])

        for conn, stamp, data in self.reader.messages(connections=conns):
            datas, recv = pending[conn.topic]
            datas.append(bytes(data))
            recv.append(stamp)
            if len(datas) >= SQLITE_BATCH:
                flush(conn.topic)
        for t in decs:
            flush(t)

    def _mcap(self, st: Any, decs: Mapping[str, _Decoder]) -> None:
        from rosbags.rosbag2.storage_mcap import DECOMPRESSORS

        ids = {c.id: c.topic for c in st.connections if c.topic in decs}
        if not ids:
            return
        channels = np.array(sorted(ids), dtype=np.int64)
        chunks = sorted(
            (c for c in st.chunks if any(c.channel_count.get(i, 0) for i in ids) or not c.channel_count),
            key=lambda c: c.message_start_time,
        )
        if not chunks:
            return
        # one reusable buffer, filled by readinto (a fresh 1 MB bytes object per chunk costs page faults)
        scratch = np.empty(max(c.compressed_size + len(c.compression) for c in chunks) + 16, dtype=np.uint8)
        with open(st.path, "rb", buffering=0) as f:
            for c in chunks:
                if c.compression not in DECOMPRESSORS:
                    raise LogError(f"unsupported MCAP chunk compression {c.compression!r}")
                head = 16 + len(c.compression)  # crc u32, compression string (u32 + bytes), records size u64
                n = head + c.compressed_size
                f.seek(c.chunk_start_offset + 9 + 24)
                view, got = memoryview(scratch)[:n], 0
                while got < n:
                    k = f.readinto(view[got:])
                    if not k:
                        raise LogError(f"the MCAP file ends inside the chunk at byte {c.chunk_start_offset}")
                    got += k
                crc = int(scratch[0:4].view("<u4")[0])
                data = scratch[head:n]
                if c.compression:
                    raw = DECOMPRESSORS[c.compression](data, c.uncompressed_size)
                    buf = np.frombuffer(raw, np.uint8)
                else:
                    buf = data
                if buf.size != c.uncompressed_size or (crc and zlib.crc32(buf) != crc):
                    raise LogError(f"a corrupt MCAP chunk at byte {c.chunk_start_offset} (size or checksum)")
                _Bag._mcap_chunk(buf, channels, ids, decs, c.chunk_start_offset)

    @staticmethod
    def _mcap_chunk(buf: np.ndarray, channels: np.ndarray, ids: Mapping[int, str],
                    decs: Mapping[str, _Decoder], where: int) -> None:  # fmt: skip
        """The message records of one decompressed chunk, fed to their topics' decoders."""
        ch, start, length, recv, bad = _scan_mcap(buf, channels)
        if bad:
            raise LogError(f"a malformed record in the MCAP chunk at byte {where}")
        if ch.size and np.any(np.diff(recv) < 0):  # the records' order in the file; the decoder sorts stamps
            o = np.argsort(recv, kind="stable")
            ch, start, length, recv = ch[o], start[o], length[o], recv[o]
        for cid, topic in ids.items():
            sel = ch == cid
            if sel.all():
                decs[topic].feed(buf, start, length, recv)
            elif sel.any():
                decs[topic].feed(buf, start[sel], length[sel], recv[sel])

    def _sqlite(self, st: Any, decs: Mapping[str, _Decoder]) -> None:
        ids = {c.id: c.topic for c in st.connections if c.topic in decs}
        if not ids:
            return
        # one scan of the table for every topic (topic_id has no index; the decoder sorts by stamp); the
        # filter in SQL only when the other topics hold most of the messages (images...), it costs ~1 us a row
        wanted = sum(int(c.msgcount) for c in st.connections if c.id in ids)
        if wanted >= 0.5 * sum(int(c.msgcount) for c in st.connections):
            query, args = "SELECT topic_id, timestamp, data FROM messages", ()
        else:
            query = f"SELECT topic_id, timestamp, data FROM messages WHERE topic_id IN ({','.join('?' * len(ids))})"
            args = tuple(ids)
        cur = iter(st.dbconn.execute(query, args))
        while True:
            rows = list(itertools.islice(cur, SQLITE_BATCH))
            if not rows:
                break
            tid, recv, datas = zip(*rows)
            del rows
            tid_a, recv_a = np.array(tid, dtype=np.int64), np.array(recv, dtype=np.int64)
            lens = np.fromiter(map(len, datas), dtype=np.int64, count=len(datas))
            starts = np.zeros(len(datas), dtype=np.int64)
            np.cumsum(lens[:-1], out=starts[1:])
            buf = np.frombuffer(b"".join(datas), np.uint8)
            del datas
            for cid, topic in ids.items():
                sel = tid_a == cid
                if sel.all():
                    decs[topic].feed(buf, starts, lens, recv_a)
                elif sel.any():
                    decs[topic].feed(buf, starts[sel], lens[sel], recv_a[sel])


# -- planning: which topic fills which columns ----------------------------------------------------


def _tokens(name: str) -> list[str]:
    return [t for t in re.split(r"[^0-9a-z]+", name.lower()) if t]


def _has_word(topic: str, word: str) -> bool:
    """Whether ``word``'s tokens appear in a row among ``topic``'s (``left`` in ``/left_foot/wrench``)."""
    t, w = _tokens(topic), _tokens(word)
    return bool(w) and any(t[i : i + len(w)] == w for i in range(len(t) - len(w) + 1))


def _listing(topics: Mapping[str, str], msgtype: str | None = None) -> str:
    items = [f"{t} ({m})" for t, m in sorted(topics.items()) if msgtype is None or m == msgtype]
    return ", ".join(items) if items else "(none)"


def _given(topics: Mapping[str, str], topic: str, msgtype: str, key: str) -> str:
    """A topic named by the mapping: it must exist with the right type."""
    if topic not in topics:
        close = difflib.get_close_matches(topic, list(topics), n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise LogError(
            f"[log] {key} = {topic!r}: no such topic in the bag{hint}; {msgtype} topics: {_listing(topics, msgtype)}",
            column=key,
        )
    if topics[topic] != msgtype:
        raise LogError(f"[log] {key} = {topic!r} is a {topics[topic]} topic, expected {msgtype}", column=key)
    return topic


@dataclass(frozen=True)
class _Plan:
    link: str
    motor: str | None
    imu: str | None
    pose: str | None
    wrench: Mapping[str, str]
    contact: Mapping[str, str]
    notes: tuple[str, ...]


def _plan(topics: Mapping[str, str], model: RobotModel, m: BagMapping) -> _Plan:
    notes: list[str] = []
    js = sorted(t for t, ty in topics.items() if ty == JOINT_STATE)
    if m.joint_states:
        link = _given(topics, m.joint_states, JOINT_STATE, "joint_states")
    elif LINK_TOPIC in js:
        link = LINK_TOPIC
    else:
        cands = [t for t in js if not _has_word(t, "motor")]
        if len(cands) != 1:
            why = "no" if not cands else "several"
            raise LogError(
                f"{why} {JOINT_STATE} topic for the link encoders (the master clock); set [log] joint_states = "
                f"\"<topic>\" in the model file or the mapping; {JOINT_STATE} topics: {_listing(topics, JOINT_STATE)}; "
                f"all topics: {_listing(topics)}",
                column="joint_states",
            )
        link = cands[0]
    if m.motor_states == "":
        motor = None
    elif m.motor_states is not None:
        motor = _given(topics, m.motor_states, JOINT_STATE, "motor_states")
        if motor == link:
            motor = None  # the motor names are on the link topic
    else:
        cands = [t for t in js if t != link and _has_word(t, "motor")]
        if len(cands) > 1:
            raise LogError(
                f"several motor JointState topics ({', '.join(cands)}); set [log] motor_states = \"<topic>\"",
                column="motor_states",
            )
        motor = cands[0] if cands else None
    for t in js:
        if t not in (link, motor):
            notes.append(f"{JOINT_STATE} topic {t!r} is not read (neither the link nor the motor topic)")
    imus = sorted(t for t, ty in topics.items() if ty == IMU)
    if m.imu == "":
        imu = None
    elif m.imu is not None:
        imu = _given(topics, m.imu, IMU, "imu")
    elif len(imus) > 1:
        raise LogError(f"several {IMU} topics ({', '.join(imus)}); set [log] imu = \"<topic>\"", column="imu")
    else:
        imu = imus[0] if imus else None
    pose = _given(topics, m.base_pose, POSE, "base_pose") if m.base_pose else None
    chosen: dict[str, dict[str, str]] = {}
    for key, msgtype, given in (("wrench", WRENCH, m.wrench), ("contact", BOOL, m.contact)):
        of_type = sorted(t for t, ty in topics.items() if ty == msgtype)
        out: dict[str, str] = {}
        for c in model.contact_names:
            if c in given:
                if given[c]:
                    out[c] = _given(topics, given[c], msgtype, f"{key}.{c}")
                continue
            cands = [t for t in of_type if _has_word(t, c)]
            if len(cands) > 1:
                raise LogError(
                    f"several {msgtype} topics name contact {c!r} ({', '.join(cands)}); "
                    f"set [log.{key}] {c} = \"<topic>\"",
                    column=f"{key}.{c}",
                )
            if cands:
                out[c] = cands[0]
        for t in of_type:
            if t not in out.values():
                notes.append(f"{msgtype} topic {t!r} is not read: it names no contact of the model "
                              f"({', '.join(model.contact_names)}); map it in [log.{key}]")  # fmt: skip
        chosen[key] = out
    return _Plan(link, motor, imu, pose, chosen["wrench"], chosen["contact"], tuple(notes))


def _joint_columns(
    topic: _Topic, model: RobotModel, m: BagMapping, *, link: bool
) -> tuple[dict[str, str], list[str]]:
    """``{JointState name: log column}`` of one JointState topic and the names left unmapped."""
    joints = set(model.joint_names)
    motor_joints = {e.joint for e in model.elements if e.encoder}
    names = [f[len("position.") :] for f in topic.fields if f.startswith("position.")]
    out: dict[str, str] = {}
    unmapped = []
    for n in names:
        col = None
        if n in m.motors:
            col = f"motor.{m.motors[n]}"
        elif link and n in m.joints:
            col = f"q.{m.joints[n]}"
        elif link and n in joints and n not in m.joints.values():
            col = f"q.{n}"
        elif not link and n in motor_joints:
            col = f"motor.{n}"
        else:
            for j in motor_joints:
                if n in (f"motor_{j}", f"{j}_motor", f"{j}/motor", f"motor/{j}"):
                    col = f"motor.{j}"
        if col is None:
            unmapped.append(n)
        else:
            out[n] = col
    return out, unmapped


def _close(name: str, names: Sequence[str]) -> str:
    c = difflib.get_close_matches(name, list(names), n=1, cutoff=0.5)
    return f" (close: {c[0]!r})" if c else ""


# -- orientation ----------------------------------------------------------------------------------


def _qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton products ``a b`` of quaternions ``(x, y, z, w)``, ``(S, 4)`` or ``(4,)`` each."""
    ax, ay, az, aw = np.moveaxis(np.asarray(a, dtype=float), -1, 0)
    bx, by, bz, bw = np.moveaxis(np.asarray(b, dtype=float), -1, 0)
    x = aw * bx + ax * bw + ay * bz - az * by
    y = aw * by - ax * bz + ay * bw + az * bx
    z = aw * bz + ax * by - ay * bx + az * bw
    return np.stack([x, y, z, aw * bw - ax * bx - ay * by - az * bz], axis=-1)


def _unit(q: np.ndarray) -> np.ndarray:
    """Quaternions normalized, ``w >= 0`` (NaN rows stay NaN)."""
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 3] < 0] *= -1.0
    return q


def _pitch_roll(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pitch and roll of ``R(q) = Rz(yaw) Ry(pitch) Rx(roll)`` (REP-103) from unit quaternions: from the
    rotation's last row ``(2(xz - yw), 2(yz + xw), 1 - 2(x^2 + y^2))``; the pitch does not depend on the yaw."""
    x, y, z, w = q.T
    r20, r21, r22 = 2.0 * (x * z - y * w), 2.0 * (y * z + x * w), 1.0 - 2.0 * (x * x + y * y)
    return np.arctan2(-r20, np.hypot(r21, r22)), np.arctan2(r21, r22)


def _continuous(q: np.ndarray) -> np.ndarray:
    """Quaternions with the sign flips removed (``q`` and ``-q`` are one rotation), for interpolation."""
    q = q.copy()
    ok = np.all(np.isfinite(q), axis=1)
    rows = np.flatnonzero(ok)
    if rows.size > 1:
        d = np.einsum("ij,ij->i", q[rows[1:]], q[rows[:-1]])
        flips = np.concatenate([[0], np.cumsum(d < 0) % 2])
        q[rows[flips == 1]] *= -1
    return q


def _base_quaternion(q_wi: np.ndarray, model: RobotModel, joint_q: Mapping[str, np.ndarray]) -> np.ndarray:
    """The base's orientation ``q_wb = q_wi q_bi^-1`` from the IMU's ``q_wi`` and the ``[imu]`` mount
    (on another body than the base ``q_bi`` depends on the joints ``joint_q``: Pinocchio, per sample)."""
    import pinocchio as pin

    from castigliano.imu import imu_mount

    mount = imu_mount(model)
    if mount.on_base:
        c = pin.Quaternion(mount.rotation).coeffs()  # (x, y, z, w)
        return _qmul(q_wi, np.array([-c[0], -c[1], -c[2], c[3]]))
    Q = np.tile(model.neutral(), (q_wi.shape[0], 1))
    for j, v in joint_q.items():
        Q[:, model.pin.idx_qs[model.pin.getJointId(j)]] = np.nan_to_num(v)
    d = model.pin.createData()
    inv = np.empty_like(q_wi)
    for s in range(q_wi.shape[0]):  # R_bi(q) = R_b^T R_j(q) R_ji, the base at identity
        pin.forwardKinematics(model.pin, d, Q[s])
        c = pin.Quaternion(d.oMi[1].rotation.T @ d.oMi[mount.joint_id].rotation @ mount.rotation).coeffs()
        inv[s] = (-c[0], -c[1], -c[2], c[3])
    return _qmul(q_wi, inv)


# -- read_bag -------------------------------------------------------------------------------------


@contextlib.contextmanager
def _no_gc() -> Iterator[None]:
    """The cyclic garbage collector off while the rows are fetched: a SQLite batch makes 100 000 tuples
    at once, each of which would count towards a collection of the whole heap."""
    enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if enabled:
            gc.enable()


@contextlib.contextmanager
def _small_pages() -> Iterator[None]:
    """numpy's transparent-huge-page advice off while the decoded rows are allocated: their first
    touch then costs a 4 kB page fault instead of a 2 MB compaction (measured: the system time of an
    hour's read 3-4x lower on this project's machine). Restored afterwards."""
    try:
        from numpy._core import multiarray as ma
    except ImportError:  # pragma: no cover - numpy < 2
        from numpy.core import multiarray as ma  # type: ignore[no-redef]
    setter = getattr(ma, "_set_madvise_hugepage", None)
    if setter is None:  # pragma: no cover - not every numpy build has it
        yield
        return
    before = setter(False)
    try:
        yield
    finally:
        setter(before)


def read_bag(
    path: str | Path,
    model: RobotModel | str,
    mapping: BagMapping | Mapping[str, Any] | str | Path | None = None,
) -> pd.DataFrame:
    """Read a ROS 2 bag into a log table in castigliano's schema (``docs/log-format.md``).

    ``path``: a rosbag2 directory (``metadata.yaml``), a ``.mcap`` or a ``.db3`` file. ``model``:
    a :class:`RobotModel` or a model name/path (its joint and contact names name the columns).
    ``mapping``: a :class:`BagMapping`, a table, or a TOML mapping file; default the model file's
    ``[log]`` table or the name-matching defaults.

    Returns the table (``time`` [s] from the first link stamp; ``stamp_ns``: the link header stamps
    [ns]); ``df.attrs["notes"]`` lists what was not read or read by a fallback rule (each also a
    :class:`BagWarning`).

    Raises:
        LogError: not a bag, a required topic or joint missing or ambiguous (named, with the
            bag's topics or names), a topic of the wrong message type, a wrench in another frame.
        InputError: a bad mapping (unknown key, joint or contact).
        MissingExtraError: ``rosbags`` is not installed.
    """
    if isinstance(model, str):
        from castigliano.modelfile import load_model

        model = load_model(model)
    p = Path(path)
    if not p.exists():
        raise LogError("no such bag", path=str(p))
    if not is_bag(p):
        raise LogError("not a ROS 2 bag: expected a directory with metadata.yaml, a .mcap or a .db3 file", path=str(p))
    m = _as_mapping(mapping, model)
    check_mapping(m, model)
    with _Bag(p) as bag, _small_pages(), _no_gc():
        try:
            plan = _plan(bag.topics, model, m)
        except LogError as exc:
            raise LogError(exc.detail, column=exc.column, path=str(p)) from None
        wanted = [plan.link, plan.motor, plan.imu, plan.pose, *plan.wrench.values(), *plan.contact.values()]
        motor_only = [plan.motor] if plan.motor else []
        data = bag.decode(list(dict.fromkeys(t for t in wanted if t)), positions_only=motor_only)
    try:
        df, notes = _assemble(data, plan, model, m)
    except LogError as exc:
        raise LogError(exc.detail, column=exc.column, row=exc.row, path=str(p)) from None
    notes = [*plan.notes, *notes]
    for n in notes:
        warnings.warn(n, BagWarning, stacklevel=2)
    df.attrs["notes"] = notes
    return df


def _assemble(
    data: dict[str, _Topic], plan: _Plan, model: RobotModel, m: BagMapping
) -> tuple[pd.DataFrame, list[str]]:
    """The log table from the decoded topics (each large one dropped from ``data`` once used)."""
    from castigliano.io import LogSchema

    schema = LogSchema.for_model(model)
    notes = [n for t in data.values() for n in t.notes]
    lat = {k: v.latency_ns for k, v in data.items() if v.latency_ns is not None}
    listing = _listing({k: v.msgtype for k, v in data.items()})
    link = data[plan.link]
    if link.stamp_ns.size == 0:
        raise LogError(f"the link topic {plan.link!r} has no messages", column=plan.link)
    t = link.stamp_ns
    cols: dict[str, np.ndarray] = {"time": (t - t[0]).astype(np.float64) * 1e-9}
    sources: dict[str, str] = {}

    def put(col: str, values: np.ndarray, topic: str) -> None:
        if col in sources:
            raise LogError(f"column {col!r} comes from two sources ({sources[col]}, {topic}): map one of them "
                           "explicitly in [log.joints] / [log.motors]", column=col)  # fmt: skip
        sources[col] = topic
        cols[col] = values

    # link encoders (the master clock: no resampling)
    names, unmapped = _joint_columns(link, model, m, link=True)
    for n in m.joints:
        if n not in names:
            raise LogError(f"[log.joints] maps {n!r}, which the link topic {plan.link!r} does not carry"
                           f"{_close(n, [f[9:] for f in link.fields if f.startswith('position.')])}",
                           column=f"log.joints.{n}")  # fmt: skip
    have = {c for c in names.values()}
    missing = [j for j in schema.encoder_joints if f"q.{j}" not in have]
    if missing:
        bag_names = [f[len("position.") :] for f in link.fields if f.startswith("position.")]
        raise LogError(
            f"the link topic {plan.link!r} has no position for joint(s) "
            + ", ".join(f"{j!r}{_close(j, bag_names)}" for j in missing)
            + f"; its names: {', '.join(bag_names)}; map them in [log.joints] (JointState name = model joint)",
            column="q." + missing[0],
        )
    qd: dict[str, np.ndarray] = {}
    for n, col in names.items():
        put(col, link.column(f"position.{n}"), plan.link)
        if col.startswith("q.") and link.velocities and f"velocity.{n}" in link.fields:
            qd["qd." + col[2:]] = link.column(f"velocity.{n}")
    if qd and link.velocities:
        for col in sorted(qd, key=lambda c: model.joint_names.index(c[3:])):
            cols[col] = qd[col]
    if unmapped:
        notes.append(f"topic {plan.link!r}: JointState names not mapped to a model joint, not read: "
                     + ", ".join(unmapped))  # fmt: skip
    # motor encoders
    if plan.motor is not None:
        mt = data.pop(plan.motor)
        mnames, munmapped = _joint_columns(mt, model, m, link=False)
        if mnames:
            idx = [mt.fields.index(f"position.{n}") for n in mnames]
            same = idx == list(range(idx[0], idx[0] + len(idx)))  # a slice: a view of the decoded rows
            vals = resample(mt.stamp_ns, mt.values[:, idx[0] : idx[0] + len(idx)] if same else mt.values[:, idx], t,
                            copy=False)  # fmt: skip
            for k, col in enumerate(mnames.values()):
                put(col, vals[:, k], plan.motor)
        if munmapped:
            notes.append(f"topic {plan.motor!r}: JointState names not mapped to a model joint, not read: "
                         + ", ".join(munmapped))  # fmt: skip
    for n in m.motors:
        if not any(c == f"motor.{m.motors[n]}" for c in sources):
            raise LogError(f"[log.motors] maps {n!r}, which no JointState topic read carries", column=f"log.motors.{n}")
    motor_cols = [c for c in schema.optional["motor_encoders"] if c in cols]
    if motor_cols and len(motor_cols) < len(schema.optional["motor_encoders"]):
        lacking = [c for c in schema.optional["motor_encoders"] if c not in cols]
        notes.append(f"motor encoders found for {len(motor_cols)} of the model's SEAs; missing: {', '.join(lacking)}")
    joint_q = {c[2:]: cols[c] for c in cols if c.startswith("q.")}
    # base pose, IMU, orientation
    base = model.base
    base_cols = [c for c in schema.required if c.startswith("base.")]
    if plan.pose is not None:
        ps = data.pop(plan.pose)
        xyz = resample(ps.stamp_ns, ps.values[:, [ps.fields.index(f"position.{a}") for a in "xyz"]], t)
        quat = _continuous(ps.values[:, [ps.fields.index(f"orientation.{a}") for a in "xyzw"]])
        q_t = _unit(resample(ps.stamp_ns, quat, t))  # normalized linear interpolation
        del ps
        if base == "planar":
            cols["base.x"], cols["base.z"] = xyz[:, 0], xyz[:, 2]
            cols["base.pitch"] = _pitch_roll(q_t)[0]
        else:
            for k, a in enumerate("xyz"):
                cols[f"base.{a}"] = xyz[:, k]
            for k, a in enumerate("xyzw"):
                cols[f"base.q{a}"] = q_t[:, k]
    if plan.imu is not None:
        im = data.pop(plan.imu)
        im_stamp = im.stamp_ns

        def avail(cov: str) -> np.ndarray:
            return im.column(cov) != -1.0  # sensor_msgs/Imu: covariance[0] = -1: not provided

        acc_ok, gyro_ok, ori_ok = avail("linear_acceleration_covariance0"), avail(
            "angular_velocity_covariance0"), avail("orientation_covariance0")  # fmt: skip
        axes_acc, axes_gyro = ("xz", "y") if base == "planar" else ("xyz", "xyz")
        for ok, what, prefix, axes in ((acc_ok, "linear_acceleration", "imu.acc_", axes_acc),
                                       (gyro_ok, "angular_velocity", "imu.gyro_", axes_gyro)):  # fmt: skip
            if not ok.any():
                notes.append(f"IMU topic {plan.imu!r}: {what} not provided (covariance[0] = -1): no {prefix}* columns")
                continue
            v = im.values[:, [im.fields.index(f"{what}.{a}") for a in axes]]
            v[~ok] = np.nan
            vals = resample(im.stamp_ns, v, t)
            for k, a in enumerate(axes):
                cols[f"{prefix}{a}"] = vals[:, k]
        if plan.pose is None:
            if not ori_ok.any():
                raise LogError(
                    f"the IMU topic {plan.imu!r} provides no orientation (orientation_covariance[0] = -1) and the "
                    f"{base} model needs the base orientation ({', '.join(base_cols)}): "
                    "map a geometry_msgs/msg/PoseStamped topic as [log] base_pose",
                    column=base_cols[-1],
                )
            quat = im.values[:, [im.fields.index(f"orientation.{a}") for a in "xyzw"]]
            quat[~ori_ok] = np.nan
            quat = _continuous(quat)
            del im
            q_wb = _base_quaternion(_unit(resample(im_stamp, quat, t)), model, joint_q)
            if base == "planar":
                pitch, roll = _pitch_roll(q_wb)
                cols["base.pitch"] = pitch
                big = float(np.nanmax(np.abs(roll))) if np.isfinite(roll).any() else 0.0
                if big > 0.2:
                    notes.append(f"IMU topic {plan.imu!r}: the base's roll reaches {big:.2f} rad; the planar model "
                                 "ignores it (is the [imu] mount right?)")  # fmt: skip
            else:
                q_wb = _unit(q_wb)
                for k, a in enumerate("xyzw"):
                    cols[f"base.q{a}"] = q_wb[:, k]
        else:
            notes.append(f"the base orientation comes from the pose topic {plan.pose!r}, not the IMU's")
    missing_base = [c for c in schema.required if c.startswith("base.") and c not in cols]
    if missing_base:
        raise LogError(
            f"the {base} model needs {', '.join(missing_base)}: "
            + (
                "map a geometry_msgs/msg/PoseStamped topic as [log] base_pose"
                if base == "spatial" or plan.imu
                else f"the bag has no {IMU} topic (for the base pitch) and no [log] base_pose"
            )
            + f"; topics read: {listing}",
            column=missing_base[0],
        )
    # contact flags, measured wrenches
    for c, topic in plan.contact.items():
        ct = data[topic]
        cols[f"contact.{c}"] = resample(ct.stamp_ns, ct.column("data"), t, hold=True)
    comps = model.wrench_components
    src = {"Fx": "force.x", "Fy": "force.y", "Fz": "force.z", "Mx": "torque.x", "My": "torque.y", "Mz": "torque.z"}
    for c, topic in plan.wrench.items():
        wt = data[topic]
        bad = sorted(wt.frames - set(m.wrench_frames))
        if bad:
            raise LogError(
                f"the wrench topic {topic!r} is in frame {bad[0]!r}: meas.{c}.* are the ground's wrench at the contact "
                f"point in world axes; transform it first, or, if {bad[0]!r} is world-aligned at the contact point, "
                f"list it in [log] wrench_frames (now {list(m.wrench_frames)})",
                column=f"meas.{c}",
            )
        vals = resample(wt.stamp_ns, wt.values[:, [wt.fields.index(src[k]) for k in comps]], t)
        for k, comp in enumerate(comps):
            cols[f"meas.{c}.{comp}"] = vals[:, k]
    # clocks
    if plan.contact and lat.get(plan.link) is not None and abs(lat[plan.link]) > 1e9:
        notes.append(
            f"the link topic's header stamps and the bag's receive times differ by {lat[plan.link] * 1e-9:.3g} s "
            "(another clock?): the Bool contact topics, stamped on receipt, will not line up"
        )
    known = [c for c in schema.known_columns if c in cols]
    order = ["time"] + [c for g in ("q.", "qd.", "motor.", "base.", "imu.", "contact.", "meas.") for c in known
                        if c.startswith(g)]  # fmt: skip
    order += [c for c in cols if c not in order]
    df = pd.DataFrame({c: cols[c] for c in order}, copy=False)
    df["stamp_ns"] = t
    return df, notes


def topics(path: str | Path) -> dict[str, tuple[str, int]]:
    """``{topic: (message type, message count)}`` of a bag (what a mapping can name)."""
    with _Bag(Path(path), exact_counts=True) as bag:
        return {t: (bag.topics[t], bag.counts.get(t, 0)) for t in sorted(bag.topics)}


__all__ = [
    "BOOL",
    "GAP_PERIODS",
    "IMU",
    "JOINT_STATE",
    "POSE",
    "WORLD_FRAMES",
    "WRENCH",
    "BagMapping",
    "BagWarning",
    "check_mapping",
    "is_bag",
    "load_mapping",
    "model_mapping",
    "read_bag",
    "resample",
    "topics",
]

