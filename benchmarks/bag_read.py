"""Reading a ROS 2 bag (issue 10): an hour of 1 kHz joint states, ``castigliano.rosbag.read_bag``.

Run with ``make bench`` or ``.venv/bin/python benchmarks/bag_read.py [--minutes 60] [--storage mcap,sqlite3]``.

The bag is written to a temporary directory with ``rosbags`` (one template message per topic
serialized by ``rosbags``, its stamp and values patched per message), in receive order, as a
recorder does: ``/joint_states`` (14 names: the exo2d model's 10 joints and 4 unmapped ones;
position, velocity, effort), ``/motor_states`` (14 names, position and velocity) and
``/imu/data``, all at 1 kHz (``--imu-rate`` to change the IMU's). Each read is one child process
(``read_bag`` then nothing else): wall and CPU time, rows per second and the child's peak
resident memory (``getrusage``). A few rows are checked against the values written.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

TARGET_HOUR_S = 20.0  # an hour of 1 kHz joint states read
EXTRA = ("left_shoulder", "left_elbow", "right_shoulder", "right_elbow")  # on the bag, not in the model


def _signals(i: np.ndarray, k: int, scale: float) -> np.ndarray:
    """Smooth, distinct values per joint ``(len(i), k)``: what the reader must reproduce."""
    t = i[:, None] * 1e-3
    return scale * np.sin(0.5 * t + 0.3 * np.arange(k)[None, :]) + 1e-3 * np.arange(k)[None, :]


def _template(ts: object, msgtype: str, msg: object, probes: dict[str, bytes]) -> tuple[bytes, dict[str, int]]:
    """The CDR bytes of ``msg`` and the byte offset of each probe value in them."""
    data = bytes(ts.serialize_cdr(msg, msgtype))  # type: ignore[attr-defined]
    offs = {}
    for name, pat in probes.items():
        at = data.find(pat)
        assert at > 0 and data.find(pat, at + 1) < 0, name
        offs[name] = at
    return data, offs


def write_bag(path: Path, minutes: float, storage: str, imu_rate: float) -> dict[str, int]:
    """Write the bag; returns the message count per topic."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    import castigliano as cg

    ts = get_typestore(Stores.LATEST)
    T = ts.types
    model = cg.load_model("exo2d")
    names = [*model.joint_names, *EXTRA]
    k = len(names)
    motors = [e.joint for e in model.elements if e.encoder] + [f"{n}" for n in model.joint_names if "pelvis" in n]
    motors = (motors + list(EXTRA))[:k]

    def header(sec: int, nsec: int, frame: str) -> object:
        return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec), frame_id=frame)

    f8 = lambda v: np.float64(v).tobytes()  # noqa: E731
    js = T["sensor_msgs/msg/JointState"]
    stamp = {"sec": (1_234_567_890).to_bytes(4, "little"), "nsec": (987_654_321).to_bytes(4, "little")}
    ar = np.arange(k, dtype=float)
    link_msg = js(header=header(1_234_567_890, 987_654_321, ""), name=names, position=1000.0 + ar,
                  velocity=2000.0 + ar, effort=3000.0 + ar)  # fmt: skip
    link, lo = _template(ts, js.__msgtype__, link_msg, {**stamp, "pos": f8(1000.0), "vel": f8(2000.0)})
    motor_msg = js(header=header(1_234_567_890, 987_654_321, ""), name=motors, position=4000.0 + ar,
                   velocity=5000.0 + ar, effort=np.zeros(0))  # fmt: skip
    motor, mo = _template(ts, js.__msgtype__, motor_msg, {**stamp, "pos": f8(4000.0), "vel": f8(5000.0)})
    V3, Qn = T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Quaternion"]
    imu_msg = T["sensor_msgs/msg/Imu"](
        header=header(1_234_567_890, 987_654_321, "imu_link"), orientation=Qn(x=0.0, y=6000.0, z=0.0, w=6001.0),
        orientation_covariance=np.zeros(9), angular_velocity=V3(x=0.0, y=7000.0, z=0.0),
        angular_velocity_covariance=np.zeros(9), linear_acceleration=V3(x=8000.0, y=0.0, z=8001.0),
        linear_acceleration_covariance=np.zeros(9),
    )  # fmt: skip
    imu, io = _template(ts, imu_msg.__msgtype__, imu_msg, {**stamp, "qy": f8(6000.0), "qw": f8(6001.0),
                        "gy": f8(7000.0), "ax": f8(8000.0), "az": f8(8001.0)})  # fmt: skip
    n = round(minutes * 60_000)
    imu_every = max(1, round(1000.0 / imu_rate))
    t0 = 1_700_000_000 * 10**9
    plugin = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}[storage]
    block = 10_000
    counts = {"/joint_states": 0, "/motor_states": 0, "/imu/data": 0}
    with Writer(path, version=9, storage_plugin=plugin) as w:
        cl = w.add_connection("/joint_states", js.__msgtype__, typestore=ts)
        cm = w.add_connection("/motor_states", js.__msgtype__, typestore=ts)
        ci = w.add_connection("/imu/data", imu_msg.__msgtype__, typestore=ts)
        for b0 in range(0, n, block):
            i = np.arange(b0, min(n, b0 + block))
            stamp = t0 + i * 1_000_000
            sec, nsec = (stamp // 10**9).astype("<i4"), (stamp % 10**9).astype("<u4")
            rows = {}
            for key, tmpl, off, vals in (
                ("l", link, lo, {"pos": _signals(i, k, 0.5), "vel": _signals(i, k, 0.25)}),
                ("m", motor, mo, {"pos": _signals(i, k, 0.5) + 0.01, "vel": _signals(i, k, 0.25)}),
            ):
                r = np.tile(np.frombuffer(tmpl, np.uint8), (i.size, 1))
                r[:, off["sec"] : off["sec"] + 4] = sec.view(np.uint8).reshape(-1, 4)
                r[:, off["nsec"] : off["nsec"] + 4] = nsec.view(np.uint8).reshape(-1, 4)
                for f, v in vals.items():
                    r[:, off[f] : off[f] + 8 * k] = np.ascontiguousarray(v).view(np.uint8).reshape(i.size, -1)
                rows[key] = r
            p = 0.05 * np.sin(i * 1e-3)
            ri = np.tile(np.frombuffer(imu, np.uint8), (i.size, 1))
            ri[:, io["sec"] : io["sec"] + 4] = sec.view(np.uint8).reshape(-1, 4)
            ri[:, io["nsec"] : io["nsec"] + 4] = nsec.view(np.uint8).reshape(-1, 4)
            for f, v in (("qy", np.sin(p / 2)), ("qw", np.cos(p / 2)), ("gy", 0.05 * np.cos(i * 1e-3)),
                         ("ax", -9.81 * np.sin(p)), ("az", 9.81 * np.cos(p))):  # fmt: skip
                ri[:, io[f] : io[f] + 8] = np.ascontiguousarray(v).view(np.uint8).reshape(-1, 8)
            recv = stamp + 300_000
            for j in range(i.size):
                w.write(cl, int(recv[j]), rows["l"][j].tobytes())
                w.write(cm, int(recv[j]) + 1000, rows["m"][j].tobytes())
                if i[j] % imu_every == 0:
                    w.write(ci, int(recv[j]) + 2000, ri[j].tobytes())
                    counts["/imu/data"] += 1
            counts["/joint_states"] += i.size
            counts["/motor_states"] += i.size
    return counts


def _child(bag: str) -> None:
    """In the child process: read the bag, print the figures as JSON."""
    import warnings

    import castigliano as cg
    from castigliano.rosbag import read_bag

    model = cg.load_model("exo2d")
    t0, c0 = time.perf_counter(), time.process_time()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        df = read_bag(bag, model)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    import resource

    ru = resource.getrusage(resource.RUSAGE_SELF)
    i = np.array([0, 1, len(df) // 2, len(df) - 1])
    want = _signals(i, len(model.joint_names) + len(EXTRA), 0.5)[:, : len(model.joint_names)]
    got = df[[f"q.{j}" for j in model.joint_names]].to_numpy()[i]
    ok = bool(np.array_equal(got, want))
    print(json.dumps({"wall": wall, "cpu": cpu, "rows": len(df), "columns": len(df.columns), "values_ok": ok,
                      "user": ru.ru_utime, "sys": ru.ru_stime}))  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--minutes", type=float, default=60.0, help="bag length [min]")
    p.add_argument("--storage", default="mcap,sqlite3", help="storages to measure: mcap, sqlite3")
    p.add_argument("--imu-rate", type=float, default=1000.0, help="IMU rate [Hz]")
    p.add_argument("--repeat", type=int, default=1, help="reads per bag (the median is printed)")
    p.add_argument("--dir", type=Path, default=None, help="keep the bags in this folder and reuse them (default: a "
                   "temporary folder, deleted)")  # fmt: skip
    p.add_argument("--child", default=None, help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.child:
        _child(a.child)
        return 0
    print(f"ROS 2 bag read: {a.minutes:g} min of 1 kHz /joint_states + /motor_states (14 names each), "
          f"/imu/data at {a.imu_rate:g} Hz")  # fmt: skip
    with tempfile.TemporaryDirectory(prefix="castigliano-bag-") as tmp:
        for storage in a.storage.split(","):
            bag = (a.dir or Path(tmp)) / f"bag-{a.minutes:g}min-{a.imu_rate:g}Hz-{storage}"
            t0 = time.perf_counter()
            if not bag.exists():
                counts = write_bag(bag, a.minutes, storage, a.imu_rate)
                (bag / "counts.json").write_text(json.dumps(counts))
                print(f"  {storage}: wrote the bag in {time.perf_counter() - t0:.0f} s")
            counts = json.loads((bag / "counts.json").read_text())
            size = sum(f.stat().st_size for f in bag.iterdir()) / 1e9
            total = sum(counts.values())
            print(f"  {storage}: {bag.name}: {total:,} messages, {size:.2f} GB")
            runs = []
            for _ in range(a.repeat):
                t1 = time.perf_counter()
                child = subprocess.Popen([sys.executable, __file__, "--child", str(bag)], stdout=subprocess.PIPE)
                assert child.stdout is not None
                out = child.stdout.read()
                _, status, usage = os.wait4(child.pid, 0)
                child.returncode = os.waitstatus_to_exitcode(status)
                if child.returncode:
                    raise SystemExit(f"the read failed ({child.returncode})")
                r = json.loads(out.decode().strip().splitlines()[-1])
                r["process"] = time.perf_counter() - t1
                r["peak"] = usage.ru_maxrss / 1024.0
                runs.append(r)
            r = sorted(runs, key=lambda x: x["wall"])[len(runs) // 2]
            print(f"  {storage}: read_bag {r['wall']:.1f} s wall, {r['cpu']:.1f} s CPU ({r['rows']:,} rows x "
                  f"{r['columns']} columns, {r['rows'] / r['wall']:,.0f} rows/s, process user {r['user']:.1f} s + "
                  f"system {r['sys']:.1f} s, "
                  f"{total / r['wall']:,.0f} messages/s), child process {r['process']:.1f} s incl. imports, "
                  f"peak RSS {r['peak']:,.0f} MB, values {'exact' if r['values_ok'] else 'WRONG'}")  # fmt: skip
            if a.minutes == 60:
                print(f"  target: an hour read in <= {TARGET_HOUR_S:.0f} s: measured {r['wall']:.1f} s wall — "
                      f"reached: {'yes' if r['wall'] <= TARGET_HOUR_S else 'NO'}")  # fmt: skip
            if a.dir is None:
                for f in bag.iterdir():
                    f.unlink()
                bag.rmdir()
    print(f"load average at the end: {os.getloadavg()[0]:.2f} (other processes disturb the wall timings)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
