"""``castigliano validate`` on 1 h of a 1 kHz estimate table (issue 9): ≤ 5 s and ≤ 1 GB.

Run with ``make bench`` or ``.venv/bin/python benchmarks/validate_long.py [--minutes 60] [--table EST]``.

The estimate table is made without running the estimator on an hour (~15 min): a ``config2``
bench run (``castigliano simulate``, 25 s) is estimated once (``--method energy,pinv``) and its
table tiled to the length asked with ``io.TableWriter`` (castigliano's row groups): the first copy
whole (its settle phase included), then its non-settle rows again and again, time renumbered at
the table's rate. ``castigliano validate`` (the defaults: scored rows, reference ``meas``) and
``castigliano validate --reference-cutoff 6 --by-phase`` run in a child process each: wall time
and the child's peak resident memory (``getrusage``).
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

from long_log import run  # a sibling script: benchmarks/ is on sys.path when run as one

TARGET_HOUR_S = 5.0  # validate on 1 h of 1 kHz
TARGET_PEAK_MB = 1024.0  # whatever the table's length


def tile(src: Path, out: Path, seconds: float) -> int:
    """Tile the estimate table ``src`` to ``seconds`` of rows in ``out`` (streamed, row groups of
    :data:`castigliano.io.ROW_GROUP_ROWS`); returns the number of rows."""
    import pandas as pd

    from castigliano.io import ROW_GROUP_ROWS, TableWriter, read_log

    df = read_log(src)
    dt = float(np.median(np.diff(df["time"].to_numpy())))
    need = round(seconds / dt)
    rest = df[df["phase"].astype(str) != "settle"].reset_index(drop=True) if "phase" in df.columns else df
    done, first, pending = 0, True, []
    with TableWriter(out) as w:

        def flush(rows: int) -> None:  # pieces of ROW_GROUP_ROWS rows: one row group each
            nonlocal pending
            piece = pd.concat(pending, ignore_index=True)
            head, tail = piece.iloc[:rows], piece.iloc[rows:]
            head.attrs = dict(df.attrs)
            w.write(head)
            pending = [tail] if len(tail) else []

        while done < need:
            part = (df if first else rest).iloc[: need - done].copy()
            part["time"] = (done + np.arange(len(part))) * dt
            pending.append(part)
            done += len(part)
            first = False
            while sum(len(p) for p in pending) >= ROW_GROUP_ROWS:
                flush(ROW_GROUP_ROWS)
        if pending:
            flush(sum(len(p) for p in pending))
    return need


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--minutes", type=float, default=60.0, help="table length [min]")
    p.add_argument("--table", type=Path, default=None,
                   help="an estimate table to tile (default: simulate and estimate config2)")  # fmt: skip
    p.add_argument("--keep", type=Path, default=None, help="write the tiled table here (and keep it)")
    a = p.parse_args(argv)
    exe = str(Path(sys.executable).with_name("castigliano"))
    print(f"castigliano validate on {a.minutes:g} min of a 1 kHz estimate table (tiled config2, energy + pinv)")
    with tempfile.TemporaryDirectory(prefix="castigliano-bench-") as tmp:
        folder = Path(tmp)
        src = a.table
        if src is None:
            t0 = time.perf_counter()
            log, src = folder / "config2.parquet", folder / "config2-est.parquet"
            subprocess.run([exe, "simulate", "config2", "-o", str(log)], check=True, stdout=subprocess.DEVNULL)
            subprocess.run([exe, "estimate", str(log), "-o", str(src), "--method", "energy,pinv"], check=True,
                           stdout=subprocess.DEVNULL)  # fmt: skip
            print(f"simulated and estimated config2 in {time.perf_counter() - t0:.0f} s")
        table = a.keep or folder / "est-long.parquet"
        n = tile(src, table, 60.0 * a.minutes)
        figures = []
        runs = (("defaults", []), ("--reference-cutoff 6 --by-phase", ["--reference-cutoff", "6", "--by-phase"]))
        for label, extra in runs:
            wall, peak, _ = run([exe, "validate", str(table), *extra])
            figures.append((wall, peak))
            print(f"  {label} ({n:,} rows): {wall:.1f} s, peak RSS {peak:,.0f} MB")
        if a.minutes == 60:
            wall = figures[0][0]  # the figure: castigliano validate with its defaults
            print(f"target: validate on 1 h (defaults) <= {TARGET_HOUR_S:.0f} s: measured {wall:.1f} s — reached: "
                  f"{'yes' if wall <= TARGET_HOUR_S else 'NO'}")  # fmt: skip
        worst = max(pk for _, pk in figures)
        print(f"target: peak memory <= {TARGET_PEAK_MB:.0f} MB whatever the length: measured {worst:,.0f} MB — "
              f"reached: {'yes' if worst <= TARGET_PEAK_MB else 'NO'}")  # fmt: skip
        print(f"load average at the end: {os.getloadavg()[0]:.2f} (other processes disturb the timings)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
