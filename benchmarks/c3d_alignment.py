"""C3D force plates on a bench run (issue 10 part 2): the clock offset recovered, and the scores.

Run with ``.venv/bin/python benchmarks/c3d_alignment.py [--scenario config2] [--duration 3]``.

A bench run (``castigliano simulate``) is estimated (``energy``); its true plate wrenches
(``true.<contact>.*``, at the true contact points, which the true kinematics give) are written as
a C3D (tests/c3dfiles.py: one TYPE 2 and one TYPE 4 plate, 2 kHz, linear interpolation of the
1 kHz truth, white noise on every channel, the lab turned a quarter turn about z from the world and
shifted) on a clock offset from the robot's by a known amount. ``castigliano plates`` then aligns
it (signal ``total`` and ``contacts``) and ``castigliano validate`` scores the estimate against the
C3D plates and against the bench's own plates (``meas.*``). Prints the offset error [samples], the
reported 1σ and peak correlation, and the Fz RMSE [% BW] both ways.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))


def true_contact_points(log, model):  # type: ignore[no-untyped-def]
    """(S, k, 3) [m] the contact points of the true configuration (``true.q.*``, ``true.base.*``)."""
    import castigliano as cg

    Q = np.array([model.configuration(base=[log[f"true.base.{a}"].iloc[i] for a in ("x", "z", "pitch")],
                                      joints={j: log[f"true.q.{j}"].iloc[i] for j in model.joint_names})
                  for i in range(len(log))])  # fmt: skip
    zeros = np.zeros((len(log), model.nv))
    contacts = np.ones((len(log), len(model.contacts)), dtype=bool)
    return cg.PinvEstimator(model).estimate_batch(Q, zeros, zeros, contacts=contacts).contact_point


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="config2")
    ap.add_argument("--duration", type=float, default=3.0)
    ap.add_argument("--rate", type=float, default=1000.0, help="the robot's log rate [Hz]")
    ap.add_argument("--offset", type=float, default=1.23456, help="t_robot = t_c3d + offset [s]")
    ap.add_argument("--noise", type=float, default=2.0, help="plate channel noise [N; N m / 10]")
    ap.add_argument("--method", default="energy", help="the estimate's method, also the alignment's reference")
    ap.add_argument("--keep", type=Path, default=None, help="keep the files in this folder")
    args = ap.parse_args()

    import castigliano as cg
    from c3dfiles import Plate, channels_for, rectangle, write_c3d
    from castigliano.c3d import attach_plates, read_plate_setup, read_plates
    from castigliano.demo import simulate_scenario
    from castigliano.errors import AlignmentError
    from castigliano.pipeline import estimate_log, scored_rows
    from castigliano.validation import validate

    model = cg.load_model("exo2d")
    t0 = time.perf_counter()
    log = simulate_scenario(model, args.scenario, duration=args.duration, rate=args.rate).log
    m = args.method
    est = estimate_log(log, model, (m,)).table
    print(f"bench {args.scenario} {args.duration:g} s at {args.rate:g} Hz: simulated and estimated in "
          f"{time.perf_counter() - t0:.0f} s")  # fmt: skip
    tr = log["time"].to_numpy()
    points = true_contact_points(log, model)
    # the estimate's world is the log's: rebuilt from the stance feet, its origin at the first anchor
    # foot's contact point (docs/signals.md, Odometry), not the simulator's; the lab is declared in it
    shift = np.nanmedian(est[f"point.{model.contact_names[0]}.x"].to_numpy() - points[:, 0, 0])
    points[:, :, 0] += shift
    print(f"the estimate's world is the simulator's shifted by {shift:+.4f} m in x")
    # the estimator's own phase against the true plates, on one clock (what an alignment on it absorbs)
    from castigliano.c3d import align

    moving = (log["phase"] != "settle").to_numpy() if "phase" in log.columns else np.ones(len(log), bool)
    for signal in ("total", "contacts"):
        r = np.column_stack([est[f"{m}.{c}.Fz"] for c in model.contact_names])
        q = np.column_stack([log[f"true.{c}.Fz"] for c in model.contact_names])
        if signal == "total":
            r, q = r.sum(axis=1), q.sum(axis=1)
        a = align(tr[moving], r[moving], tr[moving], q[moving], signal=signal, min_correlation=0.0, min_ratio=1.0)
        print(f"{signal:8s}: the {m} estimate vs the true plates on one clock: {a.offset * 1e3:+.2f} ms "
              f"± {a.uncertainty * 1e3:.2f} (peak correlation {a.correlation:.4f}; moving rows)")

    # the lab: x_world = R x_lab + t, a quarter turn about z; plates 0.5 x 0.4 m under each foot
    R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    t = np.array([0.15, -1.0, 0.0])
    rng = np.random.default_rng(0)
    cal = np.diag([500, 500, 1000, 300, 300, 150.0]) + rng.normal(0, 3, (6, 6))
    plates, chans = [], []
    # the plates' samples in robot time: from args.offset (the file's clock 0) to 0.2 s before the log's end
    n = int((tr[-1] - 0.2 - args.offset) * 2000.0) // 10 * 10
    tc = args.offset + np.arange(n) / 2000.0
    for k, c in enumerate(model.contact_names):
        centre_w = np.array([np.median(points[:, k, 0]), 0.25 * (1 - 2 * k), 0.0])  # left at y = +0.25
        centre_lab = R.T @ (centre_w - t) * 1e3  # [mm]
        plate = Plate(rectangle(centre_lab[0] - 250, centre_lab[1] - 200, 500, 400), np.array([0.0, 0.0, -40.0]),
                      type=2 if k == 0 else 4, cal=None if k == 0 else cal)  # fmt: skip
        F = np.column_stack([np.interp(tc, tr, log[f"true.{c}.Fx"]), 0 * tc, np.interp(tc, tr, log[f"true.{c}.Fz"])])
        M = np.column_stack([0 * tc, np.interp(tc, tr, log[f"true.{c}.My"]), 0 * tc])
        p = np.column_stack([np.interp(tc, tr, points[:, k, a]) for a in range(3)])
        p[:, 1] = centre_w[1]
        ch = channels_for(plate, F @ R, M @ R, (p - t) @ R, 1e-3, 1e-3)
        ch += rng.normal(0, 1, ch.shape) * np.array([args.noise] * 3 + [args.noise * 100] * 3)[:, None] / (
            np.diag(cal)[:, None] if k else 1.0)  # fmt: skip
        plates.append(plate)
        chans.append(ch)
    with tempfile.TemporaryDirectory() as tmp:
        folder = args.keep or Path(tmp)
        folder.mkdir(parents=True, exist_ok=True)
        path = write_c3d(folder / "trial.c3d", plates, np.vstack(chans),
                         analog_units=["N"] * 3 + ["Nmm"] * 3 + ["V"] * 6)  # fmt: skip
        true_offset = args.offset
        setup = read_plate_setup({"lab_to_world": {"rotation": R.tolist(), "translation": t.tolist()},
                                  "plate": [{"index": k + 1, "contact": c} for k, c in enumerate(model.contact_names)]})
        c3d = read_plates(path)
        for signal in ("total", "contacts"):
            try:
                t1 = time.perf_counter()
                run = attach_plates(est, c3d, setup, signal=signal)
                took = time.perf_counter() - t1
            except AlignmentError as exc:
                print(f"{signal:8s}: refused: {exc}")
                continue
            a = run.alignment
            err = (a.offset - true_offset) * args.rate
            rows = scored_rows(run.table) & np.isfinite(run.table["meas.left.Fz"].to_numpy())
            v_c3d = validate(run.table, reference="meas", weight=model.weight, rows=rows)
            v_bench = validate(est, reference="meas", weight=model.weight, rows=rows)
            fz_c3d = max(v_c3d.metric(f"{c}.Fz", m, "rmse_pct_bw") for c in model.contact_names)
            fz_bench = max(v_bench.metric(f"{c}.Fz", m, "rmse_pct_bw") for c in model.contact_names)
            my_c3d = max(v_c3d.metric(f"{c}.My", m, "rmse") for c in model.contact_names)
            my_bench = max(v_bench.metric(f"{c}.My", m, "rmse") for c in model.contact_names)
            print(f"{signal:8s}: offset error {err:+.3f} samples (reported 1σ {a.uncertainty * args.rate:.3f}), "
                  f"peak correlation {a.correlation:.4f}, next {a.second_correlation:.3f}; {took:.2f} s")
            print(f"          {m} Fz RMSE worst foot [% BW]: vs C3D plates {fz_c3d:.3f}, vs bench plates "
                  f"{fz_bench:.3f}; My RMSE [N m]: {my_c3d:.3f} / {my_bench:.3f}")  # fmt: skip
        # a user who declares the lab in the simulator's world (not the odometry's): --register
        wrong = read_plate_setup({"lab_to_world": {"rotation": R.tolist(), "translation": (t - [shift, 0, 0]).tolist()},
                                  "plate": [{"index": k + 1, "contact": c} for k, c in enumerate(model.contact_names)]})
        for register in (False, True):
            try:
                run = attach_plates(est, c3d, wrong, signal="total", register=register, max_offset=0.1,
                                    offset_guess=args.offset)  # fmt: skip
            except AlignmentError as exc:
                print(f"register={register}: refused: {exc}")
                break
            rows = scored_rows(run.table) & np.isfinite(run.table["meas.left.Fz"].to_numpy())
            v = validate(run.table, reference="meas", weight=model.weight, rows=rows)
            my = max(v.metric(f"{c}.My", m, "rmse") for c in model.contact_names)
            print(f"lab declared {shift:+.3f} m off in x, register={register}: My RMSE {my:.3f} N m, plates moved by "
                  f"{np.round(run.registration, 4).tolist()} m")  # fmt: skip


if __name__ == "__main__":
    main()
