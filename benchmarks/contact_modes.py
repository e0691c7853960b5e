"""Figures of docs/contact-modes.md: contact modes from evidence on the bench logs.

    PYTHONPATH=src python benchmarks/contact_modes.py LOG [more logs] [--fused] [--misses] [--no-check] [--per-sample]

Per log: (1) agreement of the modes detected without any flag (``contacts="detect"``) with the
simulator's truth ``true.contact.*`` and with the plates (``meas.<c>.Fz`` above 5 N and 20 N), in %
of samples, overall (settle phase and filter edge rows excluded, as the scores) and within ±50 ms of
a change of the true contact state; (2) ``--fused``: the Fz RMSE [% BW] of ``fused`` with the
detected contacts vs with the log's flags; (3) the ``check`` policy on corrupted flags: a loaded
foot's flag cleared for 0.3 s, and a foot more than 3 cm in the air flagged in contact (0.3 s):
rows caught (``CONTACT_MISMATCH``) in each window, and the rows flagged outside them (skipped with
``--no-check``); ``--misses``: the table of the disagreeing samples (:func:`miss_table`); ``--per-sample``: the
per-sample evidence (``ModeOptions(wrench_state=False)``) instead of the switching model (E4).

    PYTHONPATH=src python benchmarks/contact_modes.py --timing [WALK_LOG] [--seconds 120] [--quadruped-rows 20000]

``--timing``: the cost of the ``check`` policy in µs per row (CPU time, median of 3 runs), stage by
stage — the per-row terms (:func:`castigliano.modes.mode_terms`), the switching chain and smoother
(:func:`castigliano.modes.modes_from_terms`), the flag check and the ``contact_mode`` labels — on
exo2d (a ``castigliano simulate walk`` log mirror-tiled to ``--seconds`` of 1 kHz, its signal stage
done once beforehand) and on the 16-mode quadruped of ``tests/quadruped.py`` (a synthetic trot: the
SEA deflections of static loads on the stance feet, changing every 0.25 s, with encoder-size noise).
"""

from __future__ import annotations

import sys
import time

import numpy as np
import pandas as pd

import castigliano as cg
from castigliano.pipeline import estimate_log, scored_rows
from castigliano.results import Status


def near_changes(truth: np.ndarray, half: int) -> np.ndarray:
    out = np.zeros(truth.shape[0], dtype=bool)
    for c in range(truth.shape[1]):
        for i in np.flatnonzero(np.diff(truth[:, c].astype(np.int8))):
            out[max(0, i - half + 1) : i + half + 1] = True
    return out


def miss_table(det: np.ndarray, truth: np.ndarray, true_fz: np.ndarray, keep: np.ndarray, rate: float) -> list[str]:
    """The disagreeing (row, contact) samples by the true normal force's band, the distance to the
    nearest change of the true contact state, how often the truth changes within ±50 ms, and the
    direction (``missed``: truth on, detected off; ``false``: the reverse), in % of the scored rows."""
    import collections

    S, k = truth.shape
    w = round(0.05 * rate)
    tab: collections.Counter = collections.Counter()
    idx = np.arange(S)
    for c in range(k):
        tr = truth[:, c]
        ch = np.flatnonzero(np.diff(tr.astype(np.int8))) + 0.5
        dist = np.full(S, np.inf)
        if len(ch):
            pos = np.clip(np.searchsorted(ch, idx), 1, len(ch)) - 1
            dist = np.minimum(np.abs(ch[pos] - idx), np.abs(ch[np.minimum(pos + 1, len(ch) - 1)] - idx))
        dist *= 1000.0 / rate
        cs = np.concatenate([[0], np.cumsum(np.abs(np.diff(tr.astype(int))))])
        flick = cs[np.clip(idx + w, 0, S - 1)] - cs[np.clip(idx - w, 0, S - 1)]
        for i in np.flatnonzero((det[:, c] != tr) & keep):
            f = true_fz[i, c]
            band = next(lab for lo, lab in ((30, ">30 N"), (15, "15-30 N"), (5, "5-15 N"), (0.5, "0.5-5 N"),
                                            (-np.inf, "<0.5 N")) if f >= lo)  # fmt: skip
            near = next(lab for hi, lab in ((10, "0-10 ms"), (50, "10-50 ms"), (200, "50-200 ms"), (np.inf, ">200 ms"))
                        if dist[i] < hi)  # fmt: skip
            fl = "0-1" if flick[i] <= 1 else ("2-5" if flick[i] <= 5 else ">5")
            tab[("missed" if tr[i] else "false", band, near, fl)] += 1
    n = max(int(keep.sum()), 1)
    head = f"{'dir':6s} {'true Fz':8s} {'to change':9s} {'truth changes in ±50 ms':>24s} {'samples':>8s} {'% rows':>7s}"
    lines = ["    " + head]
    for key, v in sorted(tab.items(), key=lambda kv: -kv[1]):
        lines.append(f"    {key[0]:6s} {key[1]:8s} {key[2]:9s} {key[3]:>24s} {v:8d} {100 * v / n:7.3f}")
    for j, name in enumerate(("direction", "true Fz", "distance to a change", "truth changes in ±50 ms")):
        marg: collections.Counter = collections.Counter()
        for key, v in tab.items():
            marg[key[j]] += v
        lines.append(f"    by {name}: " + ", ".join(f"{a} {100 * b / n:.3f} %" for a, b in sorted(marg.items())))
    return lines


def fz_rmse(table: pd.DataFrame, model: cg.RobotModel, m: str, rows: np.ndarray) -> float:
    err = np.concatenate(
        [(table[f"{m}.{c}.Fz"] - table[f"meas.{c}.Fz"]).to_numpy()[rows] for c in model.contact_names]
    )
    err = err[np.isfinite(err)]
    return float(100 * np.sqrt(np.mean(err**2)) / model.weight)


def main(paths: list[str], fused: bool, misses: bool = False, check: bool = True, per_sample: bool = False) -> None:
    from castigliano.modes import ModeOptions

    model = cg.load_model("exo2d")
    mode_options = ModeOptions(wrench_state=not per_sample)
    names = model.contact_names
    for path in paths:
        df = pd.read_parquet(path)
        truth = np.stack([df[f"true.contact.{c}"].to_numpy() > 0.5 for c in names], axis=1)
        t0 = time.perf_counter()
        run = estimate_log(df, model, "fused" if fused else "energy", contacts="detect", mode_options=mode_options)
        print(f"== {path}: {len(df)} rows, detect in {time.perf_counter() - t0:.1f} s")
        det = run.signals.contacts
        keep = scored_rows(run.table)
        near = near_changes(truth, round(0.05 * run.signals.rate))
        refs = {"truth": truth}
        for thr in (5.0, 20.0):
            refs[f"plates Fz>{thr:g} N"] = np.stack([df[f"meas.{c}.Fz"].to_numpy() > thr for c in names], axis=1)
        for lab, ref in refs.items():
            agree = (det == ref).all(axis=1)
            nn = near & keep
            print(
                f"  detected vs {lab:16s}: {100 * agree[keep].mean():7.3f} % of {keep.sum()} scored rows; "
                f"within ±50 ms of a change {100 * agree[nn].mean() if nn.any() else float('nan'):6.2f} % "
                f"of {nn.sum()}; all rows {100 * agree.mean():7.3f} %"
            )
        flags = np.stack([df[f"contact.{c}"].to_numpy() > 0.5 for c in names], axis=1)
        print(f"  (the log's own flags vs truth: {100 * (flags == truth).all(axis=1)[keep].mean():.3f} %)")
        if misses:
            true_fz = np.stack([df[f"true.{c}.Fz"].to_numpy() for c in names], axis=1)
            print("  the disagreeing samples (contact x row) vs truth:")
            print("\n".join(miss_table(det, truth, true_fz, keep, run.signals.rate)))
        if not check:
            continue
        if fused:
            trust = estimate_log(df, model, "fused", contacts="trust")
            rows = keep & scored_rows(trust.table)
            print(
                f"  fused Fz RMSE [% BW]: detected contacts {fz_rmse(run.table, model, 'fused', rows):.3f}, "
                f"log flags {fz_rmse(trust.table, model, 'fused', rows):.3f}"
            )
        # the check policy on corrupted flags
        rate = run.signals.rate
        w = round(0.3 * rate)
        bad = df.copy()
        windows = []
        fz = {c: df[f"meas.{c}.Fz"].to_numpy() for c in names}
        both = flags.all(axis=1) & keep
        for c in names:  # a loaded foot flagged off for 0.3 s (in double stance: the other foot holds the base)
            loaded = np.convolve((both & (fz[c] > 100)).astype(float), np.ones(w), "valid") == w
            if loaded.any():
                i0 = int(np.flatnonzero(loaded)[len(np.flatnonzero(loaded)) // 2])
                bad.loc[i0 : i0 + w - 1, f"contact.{c}"] = 0.0
                windows.append((f"{c} loaded, flagged off", i0, i0 + w))
                break
        h = run.modes.ground_height
        from castigliano.dynamics import Dynamics

        pos = Dynamics(model).batch(run.signals.Q, run.signals.QD, run.signals.QDD).contact_position[:, :, 2] - h
        for k, c in enumerate(names):  # a foot 3 cm in the air flagged in contact for 0.3 s
            air = np.convolve(((pos[:, k] > 0.03) & ~truth[:, k] & keep).astype(float), np.ones(w), "valid") == w
            if air.any():
                i0 = int(np.flatnonzero(air)[0])
                bad.loc[i0 : i0 + w - 1, f"contact.{c}"] = 1.0
                windows.append((f"{c} >3 cm in the air, flagged on", i0, i0 + w))
                break
        chk = estimate_log(bad, model, "energy", contacts="check")
        mis = (chk.table["energy.status"].to_numpy() & int(Status.CONTACT_MISMATCH)) != 0
        inside = np.zeros(len(df), dtype=bool)
        for lab, a, b in windows:
            inside[a:b] = True
            print(f"  check, {lab} (rows {a}-{b - 1}): {int(mis[a:b].sum())} of {b - a} rows caught")
        clean = estimate_log(df, model, "energy", contacts="check")
        mis0 = (clean.table["energy.status"].to_numpy() & int(Status.CONTACT_MISMATCH)) != 0
        print(
            f"  check, rows flagged outside the windows: {int(mis[~inside].sum())}; "
            f"on the clean log: {int(mis0.sum())} of {len(df)} (scored rows: {int(mis0[keep].sum())})"
        )


def _cpu_median(fn, repeats: int = 3) -> tuple[float, object]:  # type: ignore[no-untyped-def]
    """Median CPU time [s] of ``fn()`` over ``repeats`` runs (after one warm-up run: numba's compilation)
    and its last result."""
    out = fn()
    times = []
    for _ in range(repeats):
        t0 = time.process_time()
        out = fn()
        times.append(time.process_time() - t0)
    return float(np.median(times)), out


def _check_stages(model: cg.RobotModel, Q, QD, QDD, defl, flags, rate: float) -> dict[str, float]:  # type: ignore[no-untyped-def]
    """CPU seconds (medians) of each stage of the ``check`` policy on given signals."""
    from castigliano import modes as MD

    o = MD.ModeOptions()
    rates = None if defl is None else MD.deflection_rates(model, defl, rate)
    t_terms, mt = _cpu_median(lambda: MD.mode_terms(model, Q, QD, QDD, defl, o, measured_deflection_rate=rates))
    t_chain, cm = _cpu_median(lambda: MD.modes_from_terms(model, mt, rate, o))
    t_flags, _ = _cpu_median(lambda: MD.contact_flag_check(cm, flags, o.mismatch_threshold))
    t_labels, _ = _cpu_median(lambda: MD.mode_labels(model, flags))
    return {"terms": t_terms, "chain": t_chain, "flag check": t_flags, "labels": t_labels}


def quadruped_trot(S: int, seed: int = 0):  # type: ignore[no-untyped-def]
    """The quadruped of ``tests/quadruped.py`` standing still while its load moves between the feet
    in a trot pattern (all four, one diagonal pair, all four, the other pair; 0.25 s each at 1 kHz):
    ``(model, Q, QD, QDD, deflections, flags)``, the deflections those of the static loads plus
    noise of 1e-4 rad."""
    import tempfile
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from quadruped import standing_configuration, write_quadruped

    model = cg.load_model(write_quadruped(Path(tempfile.mkdtemp(prefix="castigliano-quadruped-")), kind="point"))
    q = standing_configuration(model)
    z = np.zeros(model.nv)
    names = list(model.contact_names)
    phases = [names, [names[0], names[3]], names, [names[1], names[2]]]
    est = cg.EnergyEstimator(model)
    defl_of = []
    for on in phases:
        load = est.estimate(q, z, z, contacts=on).spring_load
        defl_of.append([e.law.deflection(load[i]) for i, e in enumerate(model.elements)])
    phase = (np.arange(S) // 250) % len(phases)
    rng = np.random.default_rng(seed)
    defl = np.asarray(defl_of, dtype=float)[phase] + 1e-4 * rng.standard_normal((S, len(model.elements)))
    flags = np.array([[n in phases[p] for n in names] for p in range(len(phases))])[phase]
    return model, np.tile(q, (S, 1)), np.zeros((S, model.nv)), np.zeros((S, model.nv)), defl, flags


def timing(log: str, seconds: float, quadruped_rows: int) -> None:
    """The ``--timing`` figures: µs per row of each stage of the ``check`` policy."""
    import os
    import tempfile
    from pathlib import Path

    from castigliano import modes as MD
    from castigliano.signals import prepare

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from long_log import tile

    print(f"load average {os.getloadavg()[0]:.2f} {os.getloadavg()[1]:.2f} {os.getloadavg()[2]:.2f}; "
          "CPU time, medians of 3 runs after a warm-up")  # fmt: skip
    model = cg.load_model("exo2d")
    with tempfile.TemporaryDirectory(prefix="castigliano-modes-") as tmp:
        path = Path(tmp) / "tiled.parquet"
        S = tile(Path(log), path, seconds)
        df = pd.read_parquet(path)
    sig = prepare(df, model)
    defl = MD.log_deflections(df, model, sig.rate, MD.ModeOptions().deflection_cutoff_hz)
    cases = [(f"exo2d, {log} tiled to {S} rows", model, sig.Q, sig.QD, sig.QDD, defl, sig.contacts, sig.rate)]
    qm, Q, QD, QDD, qdefl, qflags = quadruped_trot(quadruped_rows)
    cases.append((f"quadruped (16 modes), synthetic trot of {quadruped_rows} rows", qm, Q, QD, QDD, qdefl, qflags,
                  1000.0))  # fmt: skip
    for name, m, *arrays, rate in cases:
        n = arrays[0].shape[0]
        t = _check_stages(m, *arrays, rate)
        per = ", ".join(f"{k} {1e6 * v / n:.2f}" for k, v in t.items())
        print(f"  {name}: check {1e6 * sum(t.values()) / n:.1f} µs/row ({per})")


if __name__ == "__main__":
    args = [a for a in sys.argv[1:] if not a.startswith("--")]
    flags = set(sys.argv[1:])
    if "--timing" in flags:
        import argparse

        ap = argparse.ArgumentParser()
        ap.add_argument("--timing", action="store_true")
        ap.add_argument("log", nargs="?", default="/work/logs/walk.parquet")
        ap.add_argument("--seconds", type=float, default=120.0)
        ap.add_argument("--quadruped-rows", type=int, default=20000)
        a = ap.parse_args()
        timing(a.log, a.seconds, a.quadruped_rows)
        sys.exit(0)
    main(args or ["/work/logs/step.parquet"], "--fused" in flags, "--misses" in flags, "--no-check" not in flags,
         "--per-sample" in flags)
