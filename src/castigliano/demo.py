"""The main job (``make demo`` / ``castigliano demo``): the seeds' validation, in simulation.

For each bench scenario: simulate the exoskeleton on force plates (MuJoCo), write the log,
estimate it with the pseudo-inverse and the energy method, validate both against the plates and
the SEA torques measured from the encoders, then write one HTML report with the figures, the
bench's sanity checks and a sensitivity study (a deliberately wrong model).

Outputs in ``out/``: ``<scenario>-log.parquet``, ``<scenario>-estimates.parquet``,
``metrics.csv``, ``<scenario>-phases.csv`` (runs with contact changes) and ``report/`` with
``index.html``, its PNG figures, ``sensitivity.csv`` and ``sensitivity.png``.
"""

from __future__ import annotations

import dataclasses
import html
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from rich.console import Console
from rich.table import Table

from castigliano.model import RobotModel
from castigliano.modelfile import load_model
from castigliano.signals import SignalOptions

NOISE_FIELDS = (
    "link_noise",
    "motor_noise",
    "imu_noise",
    "accel_noise",
    "accel_bias_std",
    "gyro_noise",
    "gyro_bias_std",
    "base_position_noise",
    "plate_force_noise",
    "plate_moment_noise",
)


def sensor_model(noise: float = 1.0) -> Any:
    """The bench's default sensor model with every noise level scaled by ``noise`` (0: ideal)."""
    from castigliano.bench import SensorModel

    base = SensorModel()
    changes = {f: getattr(base, f) * noise for f in NOISE_FIELDS if hasattr(base, f)}
    return dataclasses.replace(base, **changes)


def simulate_scenario(
    model: RobotModel,
    scenario: str,
    *,
    duration: float | None = None,
    rate: float = 1000.0,
    noise: float = 1.0,
    seed: int = 0,
) -> Any:
    """One bench run with a progress bar; returns the bench's ``BenchRun``."""
    from castigliano._progress import progress_bar
    from castigliano.bench import simulate

    with progress_bar(f"simulating {scenario}", 1.0) as update:  # simulate() reports the fraction done
        return simulate(
            model, scenario, duration=duration, rate=rate, sensors=sensor_model(noise), seed=seed, progress=update
        )


METHODS = ("energy", "energy_linear", "fused", "pinv")


def imu_statement(options: SignalOptions | None = None) -> str:
    """Which base accelerations the figures use (``SignalOptions.use_imu``, docs/signals.md § IMU)."""
    opts = options or SignalOptions()
    if opts.use_imu:
        removal = "biases estimated from the log and removed" if opts.imu_bias else "readings as calibrated"
        return f"signals: base rate and accelerations from the IMU (use_imu=True, {removal})"
    return (
        "signals: base rate and accelerations differentiated from the base pose (link encoders, IMU pitch below "
        "1 Hz), not from the IMU's gyro and accelerometer (use_imu=False, the default: worse in walking's double "
        "stance and around contact changes, docs/signals.md § IMU)"
    )


def _scenario_job(args: tuple[dict[str, Any], str | None, str, float | None, int, tuple[str, ...]]) -> Any:
    """One scenario in a worker process: simulate, then estimate with ``methods`` (none: only
    simulate). The model is rebuilt there from its (possibly edited) model-file spec, so the
    worker uses exactly the caller's model. Returns ``(BenchRun, EstimateRun | None)``."""
    from castigliano.bench import simulate
    from castigliano.modelfile import model_from_spec
    from castigliano.pipeline import estimate_log

    spec, source, scenario, duration, seed, methods = args
    src = Path(source) if source else None
    model = model_from_spec(spec, base_dir=src.parent if src else None, source=src)
    run = simulate(model, scenario, duration=duration, sensors=sensor_model(1.0), seed=seed)
    return run, (estimate_log(run.log, model, methods) if methods else None)


def run_scenarios(
    model: RobotModel,
    scenarios: Sequence[str],
    methods: Sequence[str] = (),
    *,
    duration: float | None = None,
    seed: int = 0,
    workers: int | None = None,
) -> dict[str, tuple[Any, Any]]:
    """``{scenario: (BenchRun, EstimateRun | None)}``: bench runs of several scenarios, estimated
    with ``methods``, in parallel worker processes when there are cores (default: up to 2)."""
    import os

    from castigliano.pipeline import estimate_log

    n = workers if workers is not None else min(2, os.cpu_count() or 1, len(scenarios))
    meths = tuple(methods)
    if n <= 1 or not model.spec:
        out = {}
        for sc in scenarios:
            run = simulate_scenario(model, sc, duration=duration, seed=seed)
            out[sc] = (run, estimate_log(run.log, model, meths) if meths else None)
        return out
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    from castigliano._progress import progress_bar

    source = str(model.source) if model.source is not None else None
    done: dict[str, tuple[Any, Any]] = {}
    what = "simulating and estimating" if meths else "simulating"
    with (
        ProcessPoolExecutor(max_workers=n, mp_context=mp.get_context("spawn")) as pool,
        progress_bar(f"{what} {', '.join(scenarios)} ({n} processes)", len(scenarios)) as update,
    ):
        spec = dict(model.spec)
        from castigliano.bench import get_scenario

        longest_first = sorted(scenarios, key=lambda sc: -get_scenario(sc).duration)
        futures = {sc: pool.submit(_scenario_job, (spec, source, sc, duration, seed, meths)) for sc in longest_first}
        for sc, fut in futures.items():
            done[sc] = fut.result()
            update(len(done))
    return {sc: done[sc] for sc in scenarios}


def simulate_all(
    model: RobotModel,
    scenarios: Sequence[str],
    *,
    duration: float | None = None,
    seed: int = 0,
    workers: int | None = None,
) -> dict[str, Any]:
    """``{scenario: BenchRun}`` (see :func:`run_scenarios`)."""
    runs = run_scenarios(model, scenarios, (), duration=duration, seed=seed, workers=workers)
    return {sc: run for sc, (run, _) in runs.items()}


def _headline_table(rows: list[dict[str, Any]]) -> Table:
    tab = Table(
        title="headline figures, all scored rows (reference: force plates and SEA torques from the encoders, raw; "
        "energy = exact geometry, the default; linear = linearized compatibility)",
        title_justify="left",
    )
    heads = (
        "scenario",
        "Fz RMSE [% BW]\nenergy / linear / fused / pinv",
        "pinv / energy RMSE\n(double-stance rows)",
        "knee+ankle RMSE [% peak]\nenergy / linear / fused",
        "hip RMSE [% peak]\nenergy / linear",
        "energy rows\nok [%]",
    )
    for c in heads:
        tab.add_column(c, justify="left" if c == "scenario" else "right")
    for r in rows:
        e, x, f, p = r["energy"], r.get("energy_linear", {}), r.get("fused", {}), r["pinv"]
        tab.add_row(
            r["scenario"],
            f"{e['fz']:.2f} / {x.get('fz', float('nan')):.2f} / {f.get('fz', float('nan')):.2f} / {p['fz']:.2f}",
            f"{r['ratio']:.1f}x",
            f"{e['tau_knee_ankle']:.2f} / {x.get('tau_knee_ankle', float('nan')):.2f} / "
            f"{f.get('tau_knee_ankle', float('nan')):.2f}",
            f"{e['tau_hip']:.2f} / {x.get('tau_hip', float('nan')):.2f}",
            f"{r['ok']:.2f}",
        )
    return tab


def double_stance_figures(
    estimates: pd.DataFrame, log: pd.DataFrame, model: RobotModel, cutoff_hz: float | None
) -> dict[str, Any] | None:
    """The issue-6 figures on the settled double-stance rows (``bench.phase_groups``): per method the
    worst per-foot Fz RMSE [% BW] and the worst knee/ankle torque RMSE [% peak], against the raw
    reference and against it low-passed at the kinematics' cutoff ``cutoff_hz`` (in band); and
    the median pinv/energy RMSE ratio of the per-foot wrench components in band. ``None``: no
    such rows."""
    from castigliano.bench import phase_groups
    from castigliano.pipeline import scored_rows
    from castigliano.validation import validate

    rows = phase_groups(log, model.contact_names)["double (settled)"] & scored_rows(estimates)
    if rows.sum() < 10:
        return None
    out: dict[str, Any] = {"samples": int(rows.sum())}
    for band, key in ((None, "raw"), (cutoff_hz, "in band")):
        v = validate(estimates, reference="meas", weight=model.weight, rows=rows, reference_cutoff_hz=band)
        out[key] = {meth: method_headline(v.table, meth) for meth in METHODS}
        out[key]["ratio"] = split_ratio(v.table)
    return out


def _double_stance_table(rows: list[dict[str, Any]], cutoff_hz: float | None) -> Table:
    tab = Table(
        title="settled double stance (reference: plates and SEA encoders, raw and low-passed at the "
        f"kinematics' {cutoff_hz:g} Hz cutoff: in band)",
        title_justify="left",
    )
    for c in (
        "scenario",
        "samples",
        "Fz RMSE [% BW] raw\nenergy / linear / fused / pinv",
        "Fz RMSE [% BW] in band\nenergy / linear / fused / pinv",
        "pinv / energy RMSE\nin band",
        "knee+ankle [% peak]\nraw / in band",
    ):
        tab.add_column(c, justify="left" if c == "scenario" else "right")
    for r in rows:
        raw, band = r["raw"], r["in band"]
        tab.add_row(
            r["scenario"],
            str(r["samples"]),
            " / ".join(f"{raw[m]['fz']:.3f}" for m in METHODS),
            " / ".join(f"{band[m]['fz']:.3f}" for m in METHODS),
            f"{band['ratio']:.0f}x",
            f"{raw['energy']['tau_knee_ankle']:.2f} / {band['energy']['tau_knee_ankle']:.2f}",
        )
    return tab


def method_headline(table: pd.DataFrame, method: str) -> dict[str, float]:
    """Worst-contact Fz RMSE [% BW] and the worst SEA torque RMSE [% of that joint's peak] of the
    knees and ankles and of the hips (the hips carry only a few N m in stance, so a fixed error
    is a large share of their peak) for one method of a validation table."""
    t = table[table["phase"] == "all"] if "phase" in table.columns else table
    t = t[t["method"] == method]
    q = t["quantity"]

    def worst(mask: pd.Series, col: str) -> float:
        return float(t.loc[mask, col].max()) if mask.any() else float("nan")

    return {
        "fz": worst(q.str.endswith(".Fz") & ~q.str.startswith("total."), "rmse_pct_bw"),
        "tau_knee_ankle": worst(q.str.match(r"^tau\..*(knee|ankle)$"), "rmse_pct_peak"),
        "tau_hip": worst(q.str.match(r"^tau\..*hip$"), "rmse_pct_peak"),
    }


def split_ratio(table: pd.DataFrame, a: str = "pinv", b: str = "energy") -> float:
    """Median RMSE ratio ``a / b`` over the per-contact wrench components (all decided by the
    split in double stance)."""
    t = table[table["phase"] == "all"] if "phase" in table.columns else table
    q = t["quantity"]
    wrench = q.str.match(r"^[^.]+\.[FM][xyz]$") & ~q.str.startswith("total.")
    ea = t[wrench & (t["method"] == a)].set_index("quantity")["rmse"]
    eb = t[wrench & (t["method"] == b)].set_index("quantity")["rmse"]
    common = ea.index.intersection(eb.index)
    return float(np.median(ea[common] / eb[common])) if len(common) else float("nan")


def phase_group_table(estimates: pd.DataFrame, log: pd.DataFrame, model: RobotModel) -> pd.DataFrame | None:
    """Errors per phase group of a run with contact changes (``step``): settled double stance,
    unloading/loading, single stance, ±50 ms around contact changes; ``None`` for a run that
    stays in double stance. Reference: the plates and the encoder-measured SEA torques."""
    from castigliano.bench import phase_groups
    from castigliano.validation import validate

    groups = phase_groups(log, model.contact_names)
    if not (groups["single stance"].any() or groups["contact change +/-50 ms"].any()):
        return None
    label = np.full(len(log), "", dtype=object)
    for g, mask in groups.items():
        label[mask] = g
    t = estimates.assign(phase=label)
    v = validate(t, reference="meas", weight=model.weight, by_phase=True, rows=label != "")
    tab = v.table
    rows = []
    for g in groups:
        for meth in dict.fromkeys(tab["method"]):
            sub = tab[(tab["phase"] == g) & (tab["method"] == meth)]
            if sub.empty:
                continue
            q = sub["quantity"]
            per_foot = ~q.str.startswith("total.")
            rows.append(
                {
                    "group": g,
                    "method": meth,
                    "samples": int(groups[g].sum()),
                    "Fz RMSE worst [% BW]": float(sub.loc[q.str.endswith(".Fz") & per_foot, "rmse_pct_bw"].max()),
                    "Fx RMSE worst [N]": float(sub.loc[q.str.endswith(".Fx") & per_foot, "rmse"].max()),
                    "torque RMSE worst [N m]": float(sub.loc[q.str.startswith("tau."), "rmse"].max()),
                }
            )
    return pd.DataFrame(rows)


#: a reference sample that departs from its 5-sample running median by more than this x the weight
#: is a one-sample contact spike (MuJoCo contact chatter while a foot rolls or lands; docs/bench.md)
SPIKE_REL = 0.04


def despike(x: np.ndarray, threshold: float) -> np.ndarray:
    """``x`` with the samples farther than ``threshold`` from their centred 5-sample running median
    replaced by that median (isolated spikes; everything else unchanged)."""
    med = pd.Series(x).rolling(5, center=True, min_periods=1).median().to_numpy()
    return np.where(np.abs(x - med) > threshold, med, x)


def walking_figures(
    estimates: pd.DataFrame, log: pd.DataFrame, model: RobotModel, *, despiked: bool = False
) -> pd.DataFrame | None:
    """The issue-7 figures of a run with contact changes, per method: the worst foot's Fz RMSE
    [% BW] against the plates over the whole run, within ±50 ms of a contact change and in single
    stance; the worst joint's torque RMSE [% of its peak] against the springs' true loads
    (``true.tau``; hips included); and, for methods with a std (fused), the share of the true
    errors inside the 2σ band, of the contact forces (``true.<c>.Fz``, in contact) and of the SEA
    torques. ``despiked``: the plates' and true contact forces without their one-sample spikes
    (:func:`despike`, ``SPIKE_REL``). ``None`` for a run that stays in double stance."""
    from castigliano.bench import phase_groups
    from castigliano.pipeline import scored_rows

    groups = phase_groups(log, model.contact_names)
    near, single = groups["contact change +/-50 ms"], groups["single stance"]
    if not (single.any() or near.any()):
        return None
    rows = scored_rows(estimates)
    if despiked:
        estimates = estimates.copy()
        for c in model.contact_names:
            for ref in (f"meas.{c}.Fz", f"true.{c}.Fz"):
                if ref in estimates.columns:
                    estimates[ref] = despike(estimates[ref].to_numpy(dtype=float), SPIKE_REL * model.weight)
    seas = [e.joint for e in model.elements if e.encoder]
    methods = [m for m in METHODS if f"{m}.ok" in estimates.columns]

    def rmse(est: np.ndarray, ref: np.ndarray, sel: np.ndarray) -> float:
        ok = sel & np.isfinite(est) & np.isfinite(ref)
        return float(np.sqrt(np.mean((est[ok] - ref[ok]) ** 2))) if ok.any() else float("nan")

    def col(name: str) -> np.ndarray:
        return estimates[name].to_numpy(dtype=float) if name in estimates.columns else np.full(len(estimates), np.nan)

    out = []
    for m in methods:
        r: dict[str, Any] = {"method": m}
        for label, sel in (("all", rows), ("±50ms", rows & near), ("single", rows & single)):
            r[f"Fz {label}"] = max(
                100.0 * rmse(col(f"{m}.{c}.Fz"), col(f"meas.{c}.Fz"), sel) / model.weight for c in model.contact_names
            )
        worst, joint = -1.0, ""
        for j in seas:
            true = col(f"true.tau.{j}")
            peak = float(np.nanmax(np.abs(true[rows]))) if rows.any() else float("nan")
            e = 100.0 * rmse(col(f"{m}.tau.{j}"), true, rows) / peak
            if e > worst:
                worst, joint = e, j
        r["τ worst"], r["joint"] = worst, joint
        inside, total = 0, 0
        for c in model.contact_names:
            err = col(f"{m}.{c}.Fz") - col(f"true.{c}.Fz")
            std = col(f"{m}.{c}.Fz_std")
            ok = rows & np.isfinite(err) & np.isfinite(std) & (col(f"true.contact.{c}") > 0)
            inside, total = inside + int(np.sum(np.abs(err[ok]) <= 2 * std[ok])), total + int(ok.sum())
        r["Fz in 2σ"] = 100.0 * inside / total if total else float("nan")
        inside, total = 0, 0
        for j in seas:
            err, std = col(f"{m}.tau.{j}") - col(f"true.tau.{j}"), col(f"{m}.tau_std.{j}")
            ok = rows & np.isfinite(err) & np.isfinite(std)
            inside, total = inside + int(np.sum(np.abs(err[ok]) <= 2 * std[ok])), total + int(ok.sum())
        r["τ in 2σ"] = 100.0 * inside / total if total else float("nan")
        out.append(r)
    return pd.DataFrame(out)


def sensitivity_outputs(res: Any, out: Path) -> str:
    """Write the sensitivity table (CSV) and its plot (energy method; each perturbation's panel
    starts at the unperturbed baseline, size 0); return the headline as text."""
    from castigliano.report import plot_sensitivity

    out.mkdir(parents=True, exist_ok=True)
    res.table.to_csv(out / "sensitivity.csv", index=False)
    t = res.table[res.table["method"] == "energy"]
    base = res.baseline[res.baseline["method"] == "energy"]
    frames = [base.assign(perturbation=name, value=0.0) for name in dict.fromkeys(t["perturbation"])]
    plot = pd.concat([*frames, t], ignore_index=True).sort_values(["perturbation", "value"], kind="stable")
    plot = plot.assign(size=plot["value"].astype(float))
    plot_sensitivity(plot, out / "sensitivity.png", title="energy method: error growth with a wrong model (0 = true)")
    head = res.headline()
    return head.to_string(index=False) + f"\nwrote {out / 'sensitivity.csv'} and {out / 'sensitivity.png'}"


def run_main_job(
    out: Path,
    scenarios: Sequence[str] = ("config1", "config2", "dynamic", "step", "walk"),
    *,
    model: str | RobotModel = "exo2d",
    duration: float | None = None,
    seed: int = 0,
    sensitivity: bool = True,
    workers: int | None = None,
    console: Console | None = None,
) -> dict[str, Any]:
    """Simulate, estimate, validate and report; prints the metrics; returns the figures.

    ``workers``: processes that simulate the scenarios in parallel (default: up to the CPU
    count, at most 2; 1 simulates in this process with a progress bar)."""
    from castigliano.bench import get_scenario
    from castigliano.io import write_table
    from castigliano.pipeline import scored_rows
    from castigliano.report import write_report
    from castigliano.sensitivity import default_perturbations, run_sensitivity
    from castigliano.validation import validate

    con = console or Console(width=None if sys.stdout.isatty() else 120)
    for sc in scenarios:
        get_scenario(sc)  # unknown names fail before any work
    m = load_model(model) if isinstance(model, str) else model
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    con.print(f"[bold]castigliano main job[/bold] — {m.describe().splitlines()[0]}")
    con.print(imu_statement(), markup=False, highlight=False)
    estimates: dict[str, pd.DataFrame] = {}
    validations: dict[str, Any] = {}
    sections: list[tuple[str, str]] = [("signals", f"<p>{html.escape(imu_statement())}</p>")]
    rows: list[dict[str, Any]] = []
    ds_rows: list[dict[str, Any]] = []
    metrics = []
    logs: dict[str, pd.DataFrame] = {}
    runs = run_scenarios(m, scenarios, METHODS, duration=duration, seed=seed, workers=workers)
    for sc in scenarios:
        run, est = runs[sc]
        logs[sc] = run.log
        write_table(run.log, out / f"{sc}-log.parquet")
        con.print(f"\n[bold]{sc}[/bold]: {len(run.log)} rows simulated")
        con.print(str(run.sanity), markup=False, highlight=False)
        sections.append((f"bench sanity: {sc}", f"<pre>{html.escape(str(run.sanity))}</pre>"))
        write_table(est.table, out / f"{sc}-estimates.parquet")
        scored = scored_rows(est.table)
        v = validate(est.table, reference="meas", weight=m.weight, rows=scored)
        estimates[sc], validations[sc] = est.table, v
        t = v.table.copy()
        t.insert(0, "scenario", sc)
        metrics.append(t)
        ok = est.table["energy.ok"].to_numpy()[scored]
        split = v.split_table if v.split_table is not None and v.split_rows > 0 else v.table
        row: dict[str, Any] = {"scenario": sc, "ratio": split_ratio(split), "ok": 100.0 * float(ok.mean())}
        row.update({meth: method_headline(v.table, meth) for meth in METHODS})
        rows.append(row)
        con.print(str(v), markup=False, highlight=False)
        ds = double_stance_figures(est.table, run.log, m, SignalOptions().cutoff_hz)
        if ds is not None:
            ds_rows.append({"scenario": sc, **ds})
        groups = phase_group_table(est.table, run.log, m)
        if groups is not None:
            text = groups.to_string(index=False, float_format=lambda x: f"{x:.2f}")
            con.print(f"\n[bold]{sc}: errors per phase group[/bold] (reference: plates, SEA encoders)")
            con.print(text, markup=False, highlight=False)
            sections.append((f"{sc}: errors per phase group", f"<pre>{html.escape(text)}</pre>"))
            groups.insert(0, "scenario", sc)
            groups.to_csv(out / f"{sc}-phases.csv", index=False)
        walking = walking_figures(est.table, run.log, m)  # the issue-7 figures
        if walking is not None:
            clean = walking_figures(est.table, run.log, m, despiked=True)
            assert clean is not None
            walking.insert(1, "reference", "raw")
            clean.insert(1, "reference", "despiked")
            walking = pd.concat([walking, clean], ignore_index=True)
            text = walking.to_string(index=False, float_format=lambda x: f"{x:.2f}")
            con.print(
                f"\n[bold]{sc}: walking figures[/bold] (Fz RMSE [% BW] against the plates, raw and despiked; "
                "τ RMSE [% of the joint's peak] against the springs' true loads; in 2σ [%]: the true errors "
                "inside the 2σ band)"
            )
            con.print(text, markup=False, highlight=False)
            sections.append((f"{sc}: walking figures", f"<pre>{html.escape(text)}</pre>"))
            walking.insert(0, "scenario", sc)
            walking.to_csv(out / f"{sc}-walking.csv", index=False)
    pd.concat(metrics, ignore_index=True).to_csv(out / "metrics.csv", index=False)
    if sensitivity and "config2" in logs:
        con.print("\n[bold]sensitivity[/bold] (config2, a deliberately wrong model)")
        perts = default_perturbations(m)
        res = run_sensitivity(logs["config2"], m, perts, reference="meas", seed=seed)
        text = sensitivity_outputs(res, out / "report")
        con.print(text, markup=False, highlight=False)
        sections.append(
            (
                "sensitivity study (config2)",
                '<img src="sensitivity.png" alt="sensitivity" style="max-width:100%">'
                f"<pre>{html.escape(res.headline().to_string(index=False))}</pre>",
            )
        )
    elif sensitivity:
        con.print("\nsensitivity study skipped: it runs on config2, which is not among the scenarios")
    index = write_report(
        estimates,
        out / "report",
        validation=validations,
        reference="meas",
        weight=m.weight,
        title="castigliano — force-plate bench validation (exo2d, MuJoCo)",
        model_description=m.describe(),
        extra_sections=sections,
    )
    if ds_rows:
        flat = [
            {"scenario": r["scenario"], "samples": r["samples"], "reference": band, "method": meth, **r[band][meth]}
            for r in ds_rows
            for band in ("raw", "in band")
            for meth in METHODS
        ]
        pd.DataFrame(flat).to_csv(out / "double-stance.csv", index=False)
    con.print()
    con.print(_headline_table(rows))
    if ds_rows:
        con.print(_double_stance_table(ds_rows, SignalOptions().cutoff_hz))
    con.print(f"report: {index}  (total {time.perf_counter() - t0:.0f} s)")
    return {"rows": rows, "double_stance": ds_rows, "report": index}
