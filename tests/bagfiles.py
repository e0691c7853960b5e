"""ROS 2 bags for the tests, written with ``rosbags`` itself (MCAP or SQLite 3 storage)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

TS = get_typestore(Stores.LATEST)
T0_NS = 1_700_000_000_000_000_000  # a wall-clock epoch stamp: no zero header stamps

JOINT_STATE = "sensor_msgs/msg/JointState"
IMU = "sensor_msgs/msg/Imu"
WRENCH = "geometry_msgs/msg/WrenchStamped"
BOOL = "std_msgs/msg/Bool"
POSE = "geometry_msgs/msg/PoseStamped"

_T = TS.types


def _header(stamp_ns: int, frame_id: str = "") -> Any:
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    return _T["std_msgs/msg/Header"](stamp=_T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec), frame_id=frame_id)


def _vec(v: Sequence[float]) -> Any:
    return _T["geometry_msgs/msg/Vector3"](x=float(v[0]), y=float(v[1]), z=float(v[2]))


def joint_state(stamp_ns: int, names: Sequence[str], position: Sequence[float], velocity: Sequence[float] = (),
                effort: Sequence[float] = (), frame_id: str = "") -> Any:  # fmt: skip
    return _T[JOINT_STATE](header=_header(stamp_ns, frame_id), name=list(names),
                           position=np.array(position, dtype=float), velocity=np.array(velocity, dtype=float),
                           effort=np.array(effort, dtype=float))  # fmt: skip


def imu(stamp_ns: int, quat_xyzw: Sequence[float], gyro: Sequence[float], acc: Sequence[float],
        frame_id: str = "imu_link", covariance0: Sequence[float] = (0.0, 0.0, 0.0)) -> Any:  # fmt: skip
    cov = [np.zeros(9), np.zeros(9), np.zeros(9)]
    for c, v in zip(cov, covariance0):
        c[0] = v
    q = _T["geometry_msgs/msg/Quaternion"](x=float(quat_xyzw[0]), y=float(quat_xyzw[1]), z=float(quat_xyzw[2]),
                                           w=float(quat_xyzw[3]))  # fmt: skip
    return _T[IMU](header=_header(stamp_ns, frame_id), orientation=q, orientation_covariance=cov[0],
                   angular_velocity=_vec(gyro), angular_velocity_covariance=cov[1], linear_acceleration=_vec(acc),
                   linear_acceleration_covariance=cov[2])  # fmt: skip


def wrench(stamp_ns: int, force: Sequence[float], torque: Sequence[float], frame_id: str = "world") -> Any:
    w = _T["geometry_msgs/msg/Wrench"](force=_vec(force), torque=_vec(torque))
    return _T[WRENCH](header=_header(stamp_ns, frame_id), wrench=w)


def boolean(value: bool) -> Any:
    return _T[BOOL](data=bool(value))


def pose(stamp_ns: int, position: Sequence[float], quat_xyzw: Sequence[float], frame_id: str = "world") -> Any:
    p = _T["geometry_msgs/msg/Point"](x=float(position[0]), y=float(position[1]), z=float(position[2]))
    q = _T["geometry_msgs/msg/Quaternion"](x=float(quat_xyzw[0]), y=float(quat_xyzw[1]), z=float(quat_xyzw[2]),
                                           w=float(quat_xyzw[3]))  # fmt: skip
    return _T[POSE](header=_header(stamp_ns, frame_id), pose=_T["geometry_msgs/msg/Pose"](position=p, orientation=q))


def write_bag(path: str | Path, topics: Mapping[str, tuple[str, Sequence[tuple[int, Any]]]],
              storage: str = "mcap", compression: str | None = None) -> Path:  # fmt: skip
    """A rosbag2 directory at ``path``: ``{topic: (msgtype, [(receive time [ns], message), ...])}``,
    the messages written in receive-time order across topics (as a recorder does). ``compression``:
    zstd ``"file"``, ``"message"`` or ``"storage"`` (MCAP chunks)."""
    from rosbags.rosbag2 import CompressionFormat, CompressionMode

    plugin = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}[storage]
    p = Path(path)
    w = Writer(p, version=9, storage_plugin=plugin)
    if compression:
        w.set_compression(CompressionMode[compression.upper()], CompressionFormat.ZSTD)
    with w:
        conns = {t: w.add_connection(t, ty, typestore=TS) for t, (ty, _) in topics.items()}
        items = [(recv, i, t, msg) for t, (ty, msgs) in topics.items() for i, (recv, msg) in enumerate(msgs)]
        items.sort(key=lambda x: (x[0], x[2], x[1]))
        for recv, _, t, msg in items:
            w.write(conns[t], int(recv), TS.serialize_cdr(msg, topics[t][0]))
    return p


def quat_pitch(pitch: float) -> tuple[float, float, float, float]:
    """``(x, y, z, w)`` of a rotation by ``pitch`` about +y."""
    return (0.0, float(np.sin(pitch / 2)), 0.0, float(np.cos(pitch / 2)))


def log_to_bag(df: pd.DataFrame, path: str | Path, model: Any, storage: str = "mcap", t0_ns: int = T0_NS,
               wrench_frame: str = "world") -> Path:  # fmt: skip
    """A castigliano log as a bag: ``/joint_states`` (``q.*``, ``qd.*`` when present),
    ``/motor_states`` (``motor.*``), ``/imu/data`` (``imu.*`` and ``base.pitch`` as the orientation),
    ``/<contact>/wrench`` (``meas.<contact>.*``) and ``/<contact>/contact`` (``contact.<contact>``),
    every message stamped ``t0_ns + time`` and received 0.2 ms later."""
    t = df["time"].to_numpy(dtype=float)
    stamps = t0_ns + np.round((t - t[0]) * 1e9).astype(np.int64)
    recv = stamps + 200_000
    joints = [j for j in model.joint_names if f"q.{j}" in df.columns]
    q = df[[f"q.{j}" for j in joints]].to_numpy(dtype=float)
    vel = all(f"qd.{j}" in df.columns for j in joints)
    qd = df[[f"qd.{j}" for j in joints]].to_numpy(dtype=float) if vel else None
    topics: dict[str, tuple[str, list[tuple[int, Any]]]] = {
        "/joint_states": (JOINT_STATE, [(int(r), joint_state(int(s), joints, q[i], () if qd is None else qd[i]))
                                        for i, (s, r) in enumerate(zip(stamps, recv))]),
    }  # fmt: skip
    motors = [e.joint for e in model.elements if f"motor.{e.joint}" in df.columns]
    if motors:
        m = df[[f"motor.{j}" for j in motors]].to_numpy(dtype=float)
        topics["/motor_states"] = (JOINT_STATE, [(int(r), joint_state(int(s), motors, m[i]))
                                                 for i, (s, r) in enumerate(zip(stamps, recv))])  # fmt: skip
    pitch = df["base.pitch"].to_numpy(dtype=float)
    has_imu = all(c in df.columns for c in ("imu.acc_x", "imu.acc_z", "imu.gyro_y"))
    ax = df["imu.acc_x"].to_numpy(dtype=float) if has_imu else np.zeros(len(df))
    az = df["imu.acc_z"].to_numpy(dtype=float) if has_imu else np.full(len(df), 9.81)
    gy = df["imu.gyro_y"].to_numpy(dtype=float) if has_imu else np.zeros(len(df))
    topics["/imu/data"] = (IMU, [(int(r), imu(int(s), quat_pitch(pitch[i]), (0.0, gy[i], 0.0), (ax[i], 0.0, az[i]),
                                              covariance0=(0.0, 0.0 if has_imu else -1.0, 0.0 if has_imu else -1.0)))
                                 for i, (s, r) in enumerate(zip(stamps, recv))])  # fmt: skip
    for c in model.contact_names:
        if all(f"meas.{c}.{k}" in df.columns for k in model.wrench_components):
            comp = {k: df[f"meas.{c}.{k}"].to_numpy(dtype=float) for k in model.wrench_components}
            z = np.zeros(len(df))
            f = np.stack([comp.get("Fx", z), comp.get("Fy", z), comp.get("Fz", z)], axis=1)
            tq = np.stack([comp.get("Mx", z), comp.get("My", z), comp.get("Mz", z)], axis=1)
            topics[f"/{c}/wrench"] = (WRENCH, [(int(r), wrench(int(s), f[i], tq[i], wrench_frame))
                                               for i, (s, r) in enumerate(zip(stamps, recv))])  # fmt: skip
        if f"contact.{c}" in df.columns:
            flags = df[f"contact.{c}"].to_numpy(dtype=float)
            topics[f"/{c}/contact"] = (BOOL, [(int(s), boolean(flags[i] > 0.5)) for i, s in enumerate(stamps)])
    return write_bag(path, topics, storage)
