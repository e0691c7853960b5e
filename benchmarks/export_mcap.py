"""``castigliano export --mcap`` (and ``--opensim``) on 1 h of a 1 kHz estimate table (issue 10).

Run with ``.venv/bin/python benchmarks/export_mcap.py [--minutes 60] [--table EST]`` (``make bench``
runs 6 min: the hour takes tens of minutes, most of it in the mcap package's writer).

The table is made as in ``validate_long.py``: a ``config2`` bench run (``castigliano simulate``)
estimated once with ``--method energy,fused,pinv`` (every column kind: three methods, the fused
stds, the plates' and the simulator's references) and tiled to the length asked. Each export runs
in a child process: wall time, CPU time (user + system, less disturbed by the other processes on
a shared machine) and peak resident memory (``getrusage``), and the rates per row and per message.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
SUBSET = "/castigliano/fused/*,/castigliano/meas/*,/castigliano/status"  # what a look at one method needs


def run(cmd: list[str]) -> tuple[float, float, float, str]:
    """Wall time [s], CPU time [s], peak RSS [MB] and the output of one child process."""
    t0 = time.perf_counter()
    child = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    out = child.stdout.read() if child.stdout else ""
    _, status, usage = os.wait4(child.pid, 0)
    wall = time.perf_counter() - t0
    if os.waitstatus_to_exitcode(status):
        raise subprocess.CalledProcessError(os.waitstatus_to_exitcode(status), cmd, out)
    return wall, usage.ru_utime + usage.ru_stime, usage.ru_maxrss / 1024.0, out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--minutes", type=float, default=60.0, help="table length [min]")
    p.add_argument("--table", type=Path, default=None,
                   help="an estimate table to tile (default: simulate and estimate config2)")  # fmt: skip
    p.add_argument("--no-opensim", action="store_true", help="do not time the OpenSim export")
    p.add_argument("--no-subset", action="store_true", help=f"do not time the MCAP export of {SUBSET}")
    a = p.parse_args(argv)
    exe = str(Path(sys.executable).with_name("castigliano"))
    print(f"castigliano export on {a.minutes:g} min of a 1 kHz estimate table (tiled config2, energy + fused + pinv)")
    with tempfile.TemporaryDirectory(prefix="castigliano-bench-") as tmp:
        folder = Path(tmp)
        src = a.table
        if src is None:
            t0 = time.perf_counter()
            log, src = folder / "config2.parquet", folder / "config2-est.parquet"
            subprocess.run([exe, "simulate", "config2", "-o", str(log)], check=True, stdout=subprocess.DEVNULL)
            subprocess.run([exe, "estimate", str(log), "-o", str(src), "--method", "energy,fused,pinv"], check=True,
                           stdout=subprocess.DEVNULL)  # fmt: skip
            print(f"simulated and estimated config2 in {time.perf_counter() - t0:.0f} s")
        table = folder / "est-long.parquet"
        # tiled in a child process: the exports' children would inherit this process's peak RSS
        code = f"import sys; sys.path.insert(0, {str(HERE)!r}); from validate_long import tile; " \
               f"print(tile({str(src)!r}, {str(table)!r}, {60.0 * a.minutes!r}))"  # fmt: skip
        n = int(subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True).stdout)
        mb = table.stat().st_size / 1e6
        print(f"  table: {n:,} rows, {mb:,.0f} MB Parquet")
        out = folder / "est.mcap"
        runs = [("--mcap", [])] + ([] if a.no_subset else [(f"--mcap --topics {SUBSET}", ["--topics", SUBSET])])
        for label, extra in runs:
            wall, cpu, peak, text = run([exe, "export", str(table), "--mcap", str(out), *extra])
            # the summary line: "MCAP: <rows> rows as <messages> messages on <topics> topics (...)"
            words = next(ln for ln in text.splitlines() if ln.startswith("MCAP:")).split()
            msgs, topics = int(words[words.index("messages") - 1]), int(words[words.index("topics") - 1])
            print(f"  {label}: {wall:.1f} s wall, {cpu:.1f} s CPU, peak RSS {peak:,.0f} MB; {topics} topics, "
                  f"{msgs:,} messages, {out.stat().st_size / 1e6:,.0f} MB")  # fmt: skip
            print(f"          {n / cpu:,.0f} rows/s, {msgs / cpu:,.0f} messages/s, {1e6 * cpu / max(msgs, 1):.2f} µs "
                  f"per message (CPU)")  # fmt: skip
        if not a.no_opensim:
            mot = folder / "grf.mot"
            wall, cpu, peak, _ = run([exe, "export", str(table), "--opensim", str(mot), "--method", "fused"])
            print(f"  --opensim: {wall:.1f} s wall, {cpu:.1f} s CPU, peak RSS {peak:,.0f} MB; "
                  f"{mot.stat().st_size / 1e6:,.0f} MB .mot, {n / cpu:,.0f} rows/s (CPU)")  # fmt: skip
        print(f"load average at the end: {os.getloadavg()[0]:.2f} (other processes disturb the wall times)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
