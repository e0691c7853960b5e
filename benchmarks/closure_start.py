"""Figures of docs/design.md (G3) and §6: how many closure iterations the exact geometry needs per row.

    .venv/bin/python benchmarks/closure_start.py LOG [more logs] [--repeats 5]

Per log (a ``castigliano simulate`` bench log; its signal stage done once, without the odometry
fixed point): the energy estimator with exact geometry on every row, in the log's one-second chains
as the pipeline solves them (:func:`castigliano.pipeline.chain_starts`); prints the histogram of
the closure iterations per row (``EnergyEstimator.sample_geometry_iterations``; a constrained row
counts its free and its constrained closure), their mean, the share of constrained rows, and the
solve's CPU time per row (best of ``--repeats``, dynamics terms included). The figures of the code
before a change come from the same script run on that code (its ``src`` on ``PYTHONPATH``, with its
own ``NUMBA_CACHE_DIR``), interleaved with this one's: this machine's timings move by ±20 %.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import castigliano as cg
from castigliano.io import read_log
from castigliano.pipeline import chain_starts
from castigliano.results import Status
from castigliano.signals import prepare


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("logs", nargs="+", help="bench logs (Parquet or CSV)")
    p.add_argument("--model", default="exo2d", help="model name or file (default exo2d)")
    p.add_argument("--repeats", type=int, default=5, help="timed solves per log (best taken)")
    a = p.parse_args(argv)
    model = cg.load_model(a.model)
    print(f"closure iterations per row, exact geometry ({cg.__file__})")
    for path in a.logs:
        sig = prepare(read_log(path), model)
        chains = chain_starts(np.arange(sig.n_samples), sig.rate, 0)
        est = cg.EnergyEstimator(model)
        best = float("inf")
        for _ in range(max(1, a.repeats)):
            t0 = time.process_time()
            r = est.estimate_batch(sig.Q, sig.QD, sig.QDD, contacts=sig.contacts, chains=chains)
            best = min(best, time.process_time() - t0)
        it = est.sample_geometry_iterations
        closed = it > 0  # rows with a null space to close (not determinate)
        constrained = (np.asarray(r.status) & int(Status.CONSTRAINED)) != 0
        hist = np.bincount(it)
        print(f"  {path}: {sig.n_samples:,} rows at {sig.rate:g} Hz; iterations per row: mean {it.mean():.2f}, "
              f"one on {100 * np.mean(it[closed] == 1):.0f} % of the closed rows; constrained rows "
              f"{100 * constrained.mean():.1f} %; solve {1e6 * best / sig.n_samples:.2f} µs of CPU a row")
        print(f"    histogram (0, 1, 2, ... iterations): {hist.tolist()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
