"""The derivative-filter comparison of ``docs/signals.md``: ``python -m castigliano.bench.filters LOG [LOG...]``.

For every candidate of :func:`candidates` (the Butterworth low-pass + Savitzky–Golay at cutoffs
4/6/8/10 Hz and windows 0.02/0.04/0.08 s, the cubic smoothing spline and the white-jerk
Rauch–Tung–Striebel smoother at cutoff-equivalent smoothings 4/6/8/10 Hz) and every bench log:

* the RMSE of the joint accelerations (the encoder joints, pooled) and of the base-pitch
  acceleration of :func:`castigliano.signals.prepare` against the truth, ``true.q.<joint>`` and
  ``true.base.pitch`` differentiated by the 3-point central second difference
  ``(x[k+1] - 2 x[k] + x[k-1]) / h^2`` (truncation ``h^2 x''''/12``: 1e-7 of the signal at
  1 kHz for the 10 Hz content). That truth carries the bench's structural vibration (most of
  its RMS is above 20 Hz: the SEA and foot modes, the 1 ms motor command steps), which no
  smoother of the encoders can recover; so the RMSE is also reported against the truth
  band-limited to 20 Hz (the second difference low-passed by :func:`~castigliano.signals.lowpass`,
  zero-lag 2nd-order Butterworth at 20 Hz: the content the candidates aim at, and the 5–20 Hz
  band an over-smoothing candidate loses);
* the resulting per-foot Fz RMSE [% body weight] of the energy estimator against
  ``true.<foot>.Fz``;

both on the rows an honest score uses (:func:`castigliano.pipeline.scored_rows`: phase not
``settle``, not ``EDGE``; every ``stride``-th of them for the estimator, whose cost dominates).
Each log is scored twice: ``base=true``, with ``base.x``/``base.z`` set to ``true.base.x/z`` (the
signal stage then differentiates a measured base: this isolates the derivative filter), and
``base=stance``, the log as recorded (base rebuilt from the stance legs). The estimator runs
through the pipeline (:func:`castigliano.pipeline.estimate_table`, what ``estimate_log`` runs after
``prepare``) on the sub-sampled rows of the full-rate signals.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pandas as pd

from castigliano.io import read_log, validate_log
from castigliano.model import RobotModel
from castigliano.modelfile import load_model
from castigliano.pipeline import estimate_table, scored_rows
from castigliano.signals import SignalOptions, Signals, lowpass, prepare

CUTOFFS = (4.0, 6.0, 8.0, 10.0)
TRUTH_BAND_HZ = 20.0
SG_WINDOWS = (0.02, 0.04, 0.08)


def candidates(quick: bool = False) -> list[tuple[str, SignalOptions]]:
    """``(label, options)`` of the comparison; ``quick``: 6 Hz only (tests)."""
    cut = (6.0,) if quick else CUTOFFS
    wins = (0.04,) if quick else SG_WINDOWS
    out = [(f"savgol {fc:g} Hz, SG {w:g} s", SignalOptions(cutoff_hz=fc, sg_window_s=w)) for fc in cut for w in wins]
    out += [(f"spline {fc:g} Hz", SignalOptions(derivative="spline", cutoff_hz=fc)) for fc in cut]
    out += [(f"kalman {fc:g} Hz", SignalOptions(derivative="kalman", cutoff_hz=fc)) for fc in cut]
    return out


def true_accelerations(model: RobotModel, log: pd.DataFrame, joints: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
    """``(joint accelerations (S, n), pitch acceleration (S,))`` from ``true.q.<joint>`` and
    ``true.base.pitch``: 3-point central second differences at the median step, NaN at both ends."""
    t = log["time"].to_numpy(dtype=float)
    h = float(np.median(np.diff(t)))

    def d2(x: np.ndarray) -> np.ndarray:
        out = np.full(x.shape, np.nan)
        out[1:-1] = (x[2:] - 2.0 * x[1:-1] + x[:-2]) / h**2
        return out

    J = np.stack([log[f"true.q.{j}"].to_numpy(dtype=float) for j in joints], axis=1)
    return d2(J), d2(log["true.base.pitch"].to_numpy(dtype=float))


def with_true_base(log: pd.DataFrame) -> pd.DataFrame:
    """The log with ``base.x``/``base.z`` = ``true.base.x/z`` (a measured base)."""
    out = log.copy()
    out["base.x"] = out["true.base.x"]
    out["base.z"] = out["true.base.z"]
    return out


def _subset(sig: Signals, idx: np.ndarray) -> Signals:
    return replace(
        sig,
        time=sig.time[idx],
        Q=sig.Q[idx],
        QD=sig.QD[idx],
        QDD=sig.QDD[idx],
        contacts=sig.contacts[idx],
        valid=sig.valid[idx],
        flags=sig.flags[idx],
    )


@dataclass
class Score:
    """One candidate on one log."""

    log: str
    base: str
    label: str
    acc_joint: float  #: RMSE of the joint accelerations [rad/s^2], encoder joints pooled
    acc_pitch: float  #: RMSE of the base-pitch acceleration [rad/s^2]
    acc_joint20: float  #: as acc_joint against the truth band-limited to 20 Hz
    acc_pitch20: float  #: as acc_pitch against the truth band-limited to 20 Hz
    fz: dict[str, float]  #: per foot, RMSE(Fz) / weight [%]
    rows: int  #: estimated rows
    seconds: float

    @property
    def fz_worst(self) -> float:
        return max(self.fz.values())


def evaluate(
    model: RobotModel, log: pd.DataFrame, options: SignalOptions, *, name: str = "", base: str = "true", stride: int = 5
) -> Score:
    """Score ``options`` on ``log`` (``base``: ``"true"`` or ``"stance"``, see the module doc)."""
    t0 = time.perf_counter()
    df = with_true_base(log) if base == "true" else log
    info = validate_log(df, model, max_nan_gap=options.max_nan_gap)
    sig = prepare(df, model, options, info=info)
    joints = list(info.schema.encoder_joints)
    ivs = [model.pin.joints[model.pin.getJointId(j)].idx_v for j in joints]
    tj, tp = true_accelerations(model, df, joints)
    flags_table = pd.DataFrame({"signal_flags": sig.flags.astype(np.int64)})
    if "phase" in df.columns:
        flags_table["phase"] = df["phase"].to_numpy()
    keep = scored_rows(flags_table) & sig.valid & np.isfinite(tp)
    inner = np.isfinite(tp)
    tj20, tp20 = np.full_like(tj, np.nan), np.full_like(tp, np.nan)
    tj20[inner] = lowpass(tj[inner], sig.rate, TRUTH_BAND_HZ)
    tp20[inner] = lowpass(tp[inner], sig.rate, TRUTH_BAND_HZ)

    def rmse(a: np.ndarray, b: np.ndarray) -> float:
        return float(np.sqrt(np.mean((a[keep] - b[keep]) ** 2)))

    aj, aj20 = rmse(sig.QDD[:, ivs], tj), rmse(sig.QDD[:, ivs], tj20)
    ap, ap20 = rmse(sig.QDD[:, 2], tp), rmse(sig.QDD[:, 2], tp20)
    idx = np.flatnonzero(keep)[::stride]
    table = estimate_table(model, _subset(sig, idx), ("energy",), source=df.iloc[idx].reset_index(drop=True))
    fz = {}
    for c in model.contact_names:
        err = table[f"energy.{c}.Fz"].to_numpy() - table[f"true.{c}.Fz"].to_numpy()
        err = err[np.isfinite(err)]
        fz[c] = 100.0 * float(np.sqrt(np.mean(err**2))) / model.weight
    return Score(name, base, "", aj, ap, aj20, ap20, fz, int(idx.size), time.perf_counter() - t0)


def compare(
    model: RobotModel,
    logs: dict[str, pd.DataFrame],
    *,
    stride: int = 5,
    bases: Sequence[str] = ("true", "stance"),
    quick: bool = False,
    echo: bool = False,
) -> list[Score]:
    """Every candidate on every log and base variant."""
    out = []
    for name, log in logs.items():
        for base in bases:
            for label, opts in candidates(quick):
                s = evaluate(model, log, opts, name=name, base=base, stride=stride)
                s.label = label
                out.append(s)
                if echo:
                    print(f"  {name} base={base} {label}: {s.fz_worst:.3f} % BW ({s.seconds:.1f} s)", file=sys.stderr)
    return out


def markdown(scores: Sequence[Score], contacts: Sequence[str]) -> str:
    """The table (one row per log, base variant and candidate) and the mean over the logs."""
    head = (
        "| log | base | derivative | joint acc. RMSE [rad/s²] raw / ≤20 Hz | pitch acc. RMSE [rad/s²] raw / ≤20 Hz | "
        + " / ".join(f"Fz {c}" for c in contacts)
        + " [% BW] |"
    )
    lines = [head, "|" + "---|" * 6]
    for s in scores:
        fz = " / ".join(f"{s.fz[c]:.3f}" for c in contacts)
        lines.append(
            f"| {s.log} | {s.base} | {s.label} | {s.acc_joint:.3f} / {s.acc_joint20:.4f} | "
            f"{s.acc_pitch:.3f} / {s.acc_pitch20:.4f} | {fz} |"
        )
    lines += ["", "Mean over the logs:", ""]
    lines += [
        "| base | derivative | joint acc. ≤20 Hz | pitch acc. ≤20 Hz | worst-foot Fz [% BW] | max over logs |",
        "|" + "---|" * 6,
    ]
    keys = list(dict.fromkeys((s.base, s.label) for s in scores))
    for base, label in keys:
        g = [s for s in scores if s.base == base and s.label == label]
        lines.append(
            f"| {base} | {label} | {np.mean([s.acc_joint20 for s in g]):.4f} "
            f"| {np.mean([s.acc_pitch20 for s in g]):.4f}"
            f" | {np.mean([s.fz_worst for s in g]):.3f} | {max(s.fz_worst for s in g):.3f} |"
        )
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m castigliano.bench.filters", description=__doc__.split("\n")[0])
    ap.add_argument("logs", nargs="+", type=Path, help="bench logs (parquet or csv) with true.* columns")
    ap.add_argument("--model", default="exo2d", help="model name or file (default exo2d)")
    ap.add_argument("--stride", type=int, default=5, help="estimate every n-th scored row (default 5)")
    ap.add_argument("--base", choices=("both", "true", "stance"), default="both")
    ap.add_argument("--quick", action="store_true", help="6 Hz candidates only")
    ap.add_argument("-o", "--output", type=Path, help="also write the table (markdown) here")
    a = ap.parse_args(argv)
    if a.stride < 1:
        ap.error("--stride must be >= 1")
    model = load_model(a.model)
    logs = {p.stem: read_log(p) for p in a.logs}
    bases = ("true", "stance") if a.base == "both" else (a.base,)
    t0 = time.perf_counter()
    scores = compare(model, logs, stride=a.stride, bases=bases, quick=a.quick, echo=True)
    text = markdown(scores, model.contact_names)
    print(text)
    print(f"\n({time.perf_counter() - t0:.0f} s; estimator on every {a.stride}th scored row)")
    if a.output:
        a.output.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
