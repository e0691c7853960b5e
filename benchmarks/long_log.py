"""End-to-end figures of a long log (issue 9): ``castigliano estimate`` on 6 min and 1 h of 1 kHz.

Run with ``make bench`` or ``.venv/bin/python benchmarks/long_log.py [--minutes 6,60] [--log LOG]``.

The log is generated on the fly: a ``config2`` bench run (``castigliano simulate``, 25 s, its
settle phase dropped) mirror-tiled to the length asked (forward, backward, forward, ...: the
signals stay continuous; time is renumbered at 1 kHz), written as Parquet as castigliano writes
logs (``castigliano simulate``, ``import-bag``): its row groups, dictionaries for the non-float
columns only. Each figure is one ``castigliano estimate --method energy`` (read, estimate, write;
the odometry fixed point and the contact check included, i.e. the defaults) in a child process:
wall time, CPU time, rows per second and the child's peak resident memory (``getrusage``);
``--lean`` lengths also without the fixed point and the check.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

TARGET_HOUR_S = 30.0  # 1 h of 1 kHz log end to end
TARGET_PEAK_MB = 1024.0  # whatever the log's length


def tile(src: Path, out: Path, seconds: float) -> int:
    """Mirror-tile the non-settle rows of ``src`` to ``seconds`` of log in ``out`` (streamed)."""
    import pandas as pd
    import pyarrow as pa

    from castigliano.io import ROW_GROUP_ROWS, parquet_writer

    df = pd.read_parquet(src)
    if "phase" in df.columns:
        df = df[df["phase"].astype(str) != "settle"].reset_index(drop=True)
    dt = float(np.median(np.diff(df["time"].to_numpy())))
    need = round(seconds / dt)
    fwd, bwd = df, df.iloc[::-1].iloc[1:].reset_index(drop=True)
    writer, done, k = None, 0, 0
    while done < need:
        part = fwd if k % 2 == 0 else bwd
        if k > 1 and k % 2 == 0:
            part = fwd.iloc[1:]
        part = part.iloc[: need - done].copy()
        part["time"] = (done + np.arange(len(part))) * dt
        table = pa.Table.from_pandas(part, preserve_index=False, schema=None if writer is None else writer.schema)
        if writer is None:
            writer = parquet_writer(out, table.schema)
        writer.write_table(table, row_group_size=ROW_GROUP_ROWS)
        done += len(part)
        k += 1
    assert writer is not None
    writer.close()
    return need


def _best_cpu(fn, repeats: int = 3) -> float:  # type: ignore[no-untyped-def]
    """The least CPU time [s] of ``repeats`` calls of ``fn``."""
    best = float("inf")
    for _ in range(repeats):
        t0 = time.process_time()
        fn()
        best = min(best, time.process_time() - t0)
    return best


def io_figures(table_path: Path, folder: Path) -> None:
    """What two of the I/O choices save, on an estimate table ``castigliano estimate`` wrote: Parquet
    with dictionaries for the non-float columns only (``io.parquet_writer``) against pyarrow's default
    (a dictionary tried on every column), written and read back; and the spike detector's sliding
    medians compiled (``castigliano._hampel``) against ``numpy.median`` over ``sliding_window_view``."""
    import pyarrow.parquet as pq

    from castigliano._hampel import hampel_medians
    from castigliano.io import ROW_GROUP_ROWS, SPIKE_HALF_WINDOW, dictionary_columns

    table = pq.read_table(table_path)
    rows, cols = table.num_rows, table.num_columns
    out = {"castigliano": folder / "io-ours.parquet", "pyarrow default": folder / "io-default.parquet"}
    dicts = {"castigliano": dictionary_columns(table.schema), "pyarrow default": True}
    for name, path in out.items():
        d = dicts[name]
        w = _best_cpu(lambda p=path, d=d: pq.write_table(table, p, row_group_size=ROW_GROUP_ROWS, use_dictionary=d))
        r = _best_cpu(lambda p=path: pq.read_table(p, use_threads=False))
        print(f"  Parquet, {name} dictionaries ({rows:,} rows x {cols} columns): write {w:.2f} s CPU, "
              f"read {r:.2f} s CPU, {os.path.getsize(path) / 1e6:,.0f} MB")  # fmt: skip
        os.remove(path)
    h = SPIKE_HALF_WINDOW
    y = np.nan_to_num(table.column("energy.left.Fz").to_numpy(zero_copy_only=False))
    pad = np.concatenate([y[h:0:-1], y, y[-2 : -h - 2 : -1]])
    hampel_medians(pad[: 4 * h + 1], h)  # compiled (or loaded from the cache) before timing

    def numpy_medians() -> None:
        win = np.lib.stride_tricks.sliding_window_view(pad, 2 * h + 1)
        med = np.median(win, axis=1)
        np.median(np.abs(win - med[:, None]), axis=1)
        np.median(np.lib.stride_tricks.sliding_window_view(np.abs(np.diff(pad)), 2 * h), axis=1)

    ours, ref = _best_cpu(lambda: hampel_medians(pad, h)), _best_cpu(numpy_medians)
    print(f"  spike detector's medians on one column: compiled {1e6 * ours / rows:.2f} µs/row, "
          f"numpy {1e6 * ref / rows:.2f} µs/row")  # fmt: skip


def run(cmd: list[str]) -> tuple[float, float, float]:
    """Wall time [s], peak RSS [MB] and CPU time [s] (user + system) of one child process (its own
    ``rusage``, ``os.wait4``)."""
    t0 = time.perf_counter()
    child = subprocess.Popen(cmd, stdout=subprocess.DEVNULL)
    _, status, usage = os.wait4(child.pid, 0)
    wall = time.perf_counter() - t0
    child.returncode = os.waitstatus_to_exitcode(status)
    if child.returncode:
        raise subprocess.CalledProcessError(child.returncode, cmd)
    return wall, usage.ru_maxrss / 1024.0, usage.ru_utime + usage.ru_stime


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--minutes", default="6,60", help="log lengths [min], comma-separated")
    p.add_argument("--log", type=Path, default=None, help="a bench log to tile (default: simulate config2)")
    p.add_argument("--lean", default="6", help="lengths [min] also run --no-odometry --contacts trust, the "
                   "estimate without the fixed point and the check, to show what they cost ('' for none)")  # fmt: skip
    p.add_argument("--io-figures", type=Path, default=None, help=argparse.SUPPRESS)  # the child of io_figures
    a = p.parse_args(argv)
    if a.io_figures is not None:
        io_figures(a.io_figures, a.io_figures.parent)
        return 0
    lean = {float(m) for m in a.lean.split(",") if m}
    exe = str(Path(sys.executable).with_name("castigliano"))
    print("long logs: castigliano estimate --method energy (defaults: odometry, contact check), 1 kHz")
    with tempfile.TemporaryDirectory(prefix="castigliano-bench-") as tmp:
        folder = Path(tmp)
        src = a.log
        if src is None:
            src = folder / "config2.parquet"
            t0 = time.perf_counter()
            subprocess.run([exe, "simulate", "config2", "-o", str(src)], check=True, stdout=subprocess.DEVNULL)
            print(f"simulated config2 in {time.perf_counter() - t0:.0f} s")
        rows_line = []
        for minutes in (float(m) for m in a.minutes.split(",")):
            log = folder / f"log-{minutes:g}min.parquet"
            n = tile(src, log, 60.0 * minutes)
            cmd = [exe, "estimate", str(log), "-o", str(folder / "est.parquet"), "--method", "energy"]
            wall, peak, cpu = run(cmd)
            rows_line.append((minutes, n, wall, peak))
            if len(rows_line) == 1 and n <= 1_000_000:  # the first table, if it fits in memory whole
                # in a child: a forked child's peak resident size starts at its parent's resident size,
                # and the table read here would raise every later child's reported peak to it
                subprocess.run([sys.executable, __file__, "--io-figures", str(folder / "est.parquet")], check=True)
            print(f"  {minutes:g} min ({n:,} rows): {wall:.1f} s ({cpu:.1f} s CPU), {n / wall:,.0f} rows/s, "
                  f"peak RSS {peak:,.0f} MB")  # fmt: skip
            if minutes in lean:
                wall, peak, cpu = run([*cmd, "--no-odometry", "--contacts", "trust"])
                print(f"  {minutes:g} min, --no-odometry --contacts trust: {wall:.1f} s ({cpu:.1f} s CPU), "
                      f"{n / wall:,.0f} rows/s, peak RSS {peak:,.0f} MB")  # fmt: skip
            os.remove(log)
        for minutes, _, wall, _ in rows_line:
            if minutes == 60:
                print(f"target: 1 h end to end <= {TARGET_HOUR_S:.0f} s: measured {wall:.1f} s — reached: "
                      f"{'yes' if wall <= TARGET_HOUR_S else 'NO'}")  # fmt: skip
        worst = max(pk for *_, pk in rows_line)
        print(f"target: peak memory <= {TARGET_PEAK_MB:.0f} MB whatever the length: measured {worst:,.0f} MB — "
              f"reached: {'yes' if worst <= TARGET_PEAK_MB else 'NO'}")  # fmt: skip
        print(f"load average at the end: {os.getloadavg()[0]:.2f} (other processes disturb the timings)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
