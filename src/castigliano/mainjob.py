"""The main job (``make demo`` / ``castigliano demo``): the seeds' validation, in simulation.

For each bench scenario: simulate the exoskeleton on force plates (MuJoCo), write the log,
estimate it with the pseudo-inverse and the energy method, validate both against the plates and
the SEA torques measured from the encoders, then write one HTML report with the figures, the
bench's sanity checks and a sensitivity study (a deliberately wrong model).

Outputs in ``out/``: ``<scenario>-log.parquet``, ``<scenario>-estimates.parquet``,
``metrics.csv``, ``sensitivity.csv`` and ``report/index.html`` with its PNG figures.
"""

from __future__ import annotations

import dataclasses
import html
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

NOISE_FIELDS = (
    "link_noise",
    "motor_noise",
    "imu_noise",
    "base_position_noise",
    "plate_force_noise",
    "plate_moment_noise",
)


def sensor_model(noise: float = 1.0, seed: int = 0) -> Any:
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
    console: Console | None = None,
) -> Any:
    """One bench run with a progress bar; returns the bench's ``BenchRun``."""
    from castigliano.bench import SCENARIOS, simulate
    from castigliano.cli import _progress

    total = duration if duration is not None else getattr(SCENARIOS.get(scenario), "duration", None)
    with _progress(f"simulating {scenario}", total) as update:
        return simulate(
            model, scenario, duration=duration, rate=rate, sensors=sensor_model(noise), seed=seed, progress=update
        )


def _headline_table(rows: list[dict[str, Any]]) -> Table:
    tab = Table(
        title="headline figures (energy vs pinv; reference: force plates and SEA torques from the encoders)",
        title_justify="left",
    )
    heads = (
        "scenario",
        "Fz RMSE energy\n[% BW]",
        "Fz RMSE pinv\n[% BW]",
        "pinv/energy\nRMSE (split)",
        "knee+ankle torque\nRMSE [% peak]",
        "hip torque\nRMSE [% peak]",
        "rows ok\n[%]",
    )
    for c in heads:
        tab.add_column(c, justify="left" if c == "scenario" else "right")
    for r in rows:
        tab.add_row(
            r["scenario"],
            f"{r['fz_energy']:.2f}",
            f"{r['fz_pinv']:.2f}",
            f"{r['ratio']:.1f}x",
            f"{r['tau_knee_ankle']:.2f}",
            f"{r['tau_hip']:.2f}",
            f"{r['ok']:.2f}",
        )
    return tab


def headline(table: pd.DataFrame) -> dict[str, float]:
    """Headline figures of a validation table (all rows, energy vs pinv).

    Worst-contact Fz RMSE [% BW] per method; the median pinv/energy RMSE ratio over the
    per-contact wrench components (all of which the split decides in double stance); the worst
    SEA torque RMSE [% of that joint's peak] of the knees and ankles and of the hips (the hips
    carry only a few N m in stance, so a fixed error is a large share of their peak).
    """
    t = table[table["phase"] == "all"] if "phase" in table.columns else table
    q = t["quantity"]

    def worst(method: str, mask: pd.Series, col: str) -> float:
        sel = t[(t["method"] == method) & mask]
        return float(sel[col].max()) if len(sel) else float("nan")

    wrench = q.str.match(r"^[^.]+\.[FM][xyz]$") & ~q.str.startswith("total.")
    e = t[wrench & (t["method"] == "energy")].set_index("quantity")["rmse"]
    p = t[wrench & (t["method"] == "pinv")].set_index("quantity")["rmse"]
    common = e.index.intersection(p.index)
    ratio = float(np.median(p[common] / e[common])) if len(common) else float("nan")
    fz = q.str.endswith(".Fz") & ~q.str.startswith("total.")
    return {
        "fz_energy": worst("energy", fz, "rmse_pct_bw"),
        "fz_pinv": worst("pinv", fz, "rmse_pct_bw"),
        "ratio": ratio,
        "tau_knee_ankle": worst("energy", q.str.match(r"^tau\..*(knee|ankle)$"), "rmse_pct_peak"),
        "tau_hip": worst("energy", q.str.match(r"^tau\..*hip$"), "rmse_pct_peak"),
    }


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
    scenarios: Sequence[str] = ("config1", "config2", "dynamic"),
    *,
    model: str | RobotModel = "exo2d",
    duration: float | None = None,
    seed: int = 0,
    sensitivity: bool = True,
    console: Console | None = None,
) -> dict[str, Any]:
    """Simulate, estimate, validate and report; prints the metrics; returns the figures."""
    from castigliano.io import write_table
    from castigliano.pipeline import estimate_log
    from castigliano.report import write_report
    from castigliano.sensitivity import default_perturbations, run_sensitivity
    from castigliano.validation import validate

    con = console or Console()
    m = load_model(model) if isinstance(model, str) else model
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    con.print(f"[bold]castigliano main job[/bold] — {m.describe().splitlines()[0]}")
    estimates: dict[str, pd.DataFrame] = {}
    validations: dict[str, Any] = {}
    sections: list[tuple[str, str]] = []
    rows: list[dict[str, Any]] = []
    metrics = []
    logs: dict[str, pd.DataFrame] = {}
    for sc in scenarios:
        run = simulate_scenario(m, sc, duration=duration, seed=seed, console=con)
        logs[sc] = run.log
        write_table(run.log, out / f"{sc}-log.parquet")
        con.print(f"\n[bold]{sc}[/bold]: {len(run.log)} rows simulated")
        con.print(str(run.sanity))
        sections.append((f"bench sanity: {sc}", f"<pre>{html.escape(str(run.sanity))}</pre>"))
        est = estimate_log(run.log, m, ("energy", "pinv"))
        write_table(est.table, out / f"{sc}-estimates.parquet")
        scored = _scored_rows(est.table)
        v = validate(est.table, reference="meas", weight=m.weight, rows=scored)
        estimates[sc], validations[sc] = est.table, v
        t = v.table.copy()
        t.insert(0, "scenario", sc)
        metrics.append(t)
        h = headline(v.table)
        ok = est.table["energy.ok"].to_numpy()[scored]
        rows.append({"scenario": sc, **h, "ok": 100.0 * float(ok.mean())})
        con.print(str(v))
    pd.concat(metrics, ignore_index=True).to_csv(out / "metrics.csv", index=False)
    if sensitivity and "config2" in logs:
        con.print("\n[bold]sensitivity[/bold] (config2, a deliberately wrong model)")
        perts = default_perturbations(m)
        res = run_sensitivity(
            logs["config2"], m, perts, reference="meas", rows=_scored_rows(estimates["config2"]), seed=seed
        )
        text = sensitivity_outputs(res, out / "report")
        res.table.to_csv(out / "sensitivity.csv", index=False)
        con.print(text)
        sections.append(
            (
                "sensitivity study (config2)",
                '<img src="sensitivity.png" alt="sensitivity" style="max-width:100%">'
                f"<pre>{html.escape(res.headline().to_string(index=False))}</pre>",
            )
        )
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
    con.print()
    con.print(_headline_table(rows))
    con.print(f"report: {index}  (total {time.perf_counter() - t0:.0f} s)")
    return {"rows": rows, "report": index}


def _scored_rows(table: pd.DataFrame) -> np.ndarray:
    """Rows scored by the validation: after the bench's settling period, and away from the log's
    ends (``EDGE``: the zero-lag filters' edge effects on the accelerations)."""
    from castigliano.signals import RowFlag

    keep = np.ones(len(table), dtype=bool)
    if "phase" in table.columns:
        keep &= (table["phase"].astype(str) != "settle").to_numpy()
    if "signal_flags" in table.columns:
        keep &= (table["signal_flags"].to_numpy().astype(np.int64) & int(RowFlag.EDGE)) == 0
    return keep
