"""``python -m castigliano.bench.odometry LOG [LOG ...] [--model M] [--methods energy,energy_linear]``:
how the base reconstruction moves the estimate (the table of ``docs/signals.md`` §4).

For each bench log (``castigliano simulate``), the estimates of the pipeline with the base

* ``true base``: ``base.x``/``base.z`` copied from ``true.base.*`` (a perfect motion capture; the
  pitch is still the IMU's, the unencoded joints at zero),
* ``IMU pitch``: rebuilt from the stance feet with the IMU pitch and the unencoded joints at zero
  (the reconstruction before the odometry of ``castigliano.odometry``),
* ``fused pitch``: rebuilt with the IMU/stance-kinematics pitch fusion (O3), joints at zero,
* ``fused + deflections``: the default: fusion and the deflection fixed point (O4),

scored on the settled double-stance rows (``bench.phase_groups``, no filter edges) against the
plates: worst per-foot Fz RMSE [% BW], raw and in band (plates low-passed at the kinematics'
cutoff), and the worst knee/ankle SEA torque RMSE [% of its peak]; with the fixed point's passes.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Sequence

import numpy as np
import pandas as pd

from castigliano.model import RobotModel

VARIANTS = ("true base", "IMU pitch", "fused pitch", "fused + deflections")


def _score(table: pd.DataFrame, log: pd.DataFrame, model: RobotModel, method: str, cutoff: float) -> dict[str, float]:
    from castigliano.bench import phase_groups
    from castigliano.pipeline import scored_rows
    from castigliano.signals import lowpass

    rows = phase_groups(log, model.contact_names)["double (settled)"] & scored_rows(table)
    rate = 1.0 / float(np.median(np.diff(log["time"].to_numpy())))
    out: dict[str, float] = {}
    for band in ("raw", "in band"):
        worst = 0.0
        for c in model.contact_names:
            ref = log[f"meas.{c}.Fz"].to_numpy(dtype=float)
            if band == "in band":
                ref = lowpass(ref, rate, cutoff)
            e = table[f"{method}.{c}.Fz"].to_numpy()[rows] - ref[rows]
            worst = max(worst, float(np.sqrt(np.nanmean(e**2))) / model.weight * 100.0)
        out[f"Fz {band}"] = worst
    tau = []
    for e in model.elements:
        if e.encoder and e.joint.endswith(("knee", "ankle")) and f"meas.tau.{e.joint}" in log:
            ref = log[f"meas.tau.{e.joint}"].to_numpy()[rows]
            err = table[f"{method}.tau.{e.joint}"].to_numpy()[rows] - ref
            tau.append(float(np.sqrt(np.nanmean(err**2)) / np.nanmax(np.abs(ref)) * 100.0))
    out["knee+ankle"] = max(tau) if tau else float("nan")
    out["samples"] = float(rows.sum())
    return out


def plate_band(log: pd.DataFrame, model: RobotModel) -> str:
    """RMS of each plate's Fz above the kinematics' cutoff on the settled double-stance rows,
    ``Fz - lowpass(Fz)`` [N and % BW]: the floor of the raw Fz figures."""
    from castigliano.bench import phase_groups
    from castigliano.signals import SignalOptions, lowpass

    rows = phase_groups(log, model.contact_names)["double (settled)"]
    rate = 1.0 / float(np.median(np.diff(log["time"].to_numpy())))
    fc = float(SignalOptions().cutoff_hz or 6.0)
    parts = []
    for c in model.contact_names:
        f = log[f"meas.{c}.Fz"].to_numpy(dtype=float)
        r = float(np.sqrt(np.mean((f - lowpass(f, rate, fc))[rows] ** 2)))
        parts.append(f"{c} {r:.2f} N ({100 * r / model.weight:.3f} % BW)")
    return ", ".join(parts) + f" rms above {fc:g} Hz"


def compare(log: pd.DataFrame, model: RobotModel, methods: Sequence[str] = ("energy",)) -> pd.DataFrame:
    """One row per (variant, method): the figures of the module docstring."""
    from castigliano.pipeline import estimate_log
    from castigliano.signals import SignalOptions

    opts = SignalOptions()
    records = []
    for variant in VARIANTS:
        df = log
        if variant == "true base":
            df = log.copy()
            df["base.x"], df["base.z"] = log["true.base.x"], log["true.base.z"]
        fused = variant.startswith("fused")
        t0 = time.perf_counter()
        run = estimate_log(
            df,
            model,
            list(methods),
            options=opts if fused else SignalOptions(pitch_crossover_hz=None),
            odometry=variant == "fused + deflections",
        )
        seconds = time.perf_counter() - t0
        rep = run.odometry
        for m in methods:
            records.append(
                {
                    "variant": variant,
                    "method": m,
                    **_score(run.table, log, model, m, float(opts.cutoff_hz or 6.0)),
                    "passes": rep.passes if rep is not None and variant == "fused + deflections" else 0,
                    "last change [m]": rep.change[-1] if rep is not None and rep.change else float("nan"),
                    "seconds": seconds,
                }
            )
    return pd.DataFrame(records)


def main(argv: Sequence[str] | None = None) -> int:
    from castigliano.io import read_log
    from castigliano.modelfile import load_model

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    p.add_argument("logs", nargs="+", help="bench logs (castigliano simulate)")
    p.add_argument("--model", default="exo2d", help="built-in model name or model file (default exo2d)")
    p.add_argument("--methods", default="energy", help="comma-separated methods (default energy)")
    a = p.parse_args(argv)
    model = load_model(a.model)
    methods = [m.strip() for m in a.methods.split(",") if m.strip()]
    pd.set_option("display.width", 200)
    for path in a.logs:
        t = compare(read_log(path), model, methods)
        print(f"=== {path} (settled double stance, {int(t['samples'].iloc[0])} rows; Fz [% BW], torque [% peak])")
        cols = ["variant", "method", "Fz raw", "Fz in band", "knee+ankle", "passes", "last change [m]"]
        print(t[cols].to_string(index=False, float_format=lambda x: f"{x:.3f}" if abs(x) >= 1e-3 else f"{x:.1e}"))
        floor = plate_band(read_log(path), model)
        print(f"   plates above the kinematics' cutoff (no estimate from them can follow it): {floor}")
        print()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
