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
        title="headline figures (energy vs pinv, reference: force plates and SEA encoders)", title_justify="left"
    )
    for c in (
        "scenario",
        "Fz RMSE energy [% BW]",
        "Fz RMSE pinv [% BW]",
        "pinv / energy RMSE (split)",
        "torque RMSE energy [% peak]",
        "rows ok",
    ):
        tab.add_column(c, justify="right" if c != "scenario" else "left")
    for r in rows:
        tab.add_row(
            r["scenario"],
            f"{r['fz_energy']:.2f}",
            f"{r['fz_pinv']:.2f}",
            f"{r['ratio']:.1f}x",
            f"{r['tau_energy']:.2f}",
            r["ok"],
        )
    return tab


def headline(table: pd.DataFrame) -> dict[str, float]:
    """Worst-contact Fz RMSE [% BW] per method, the median pinv/energy RMSE ratio over the
    per-contact wrench components (the ones the split decides), worst SEA torque RMSE [% peak]."""
    t = table
    if "phase" in t.columns:
        t = t[t["phase"].isna() | (t["phase"] == "all")] if "phase" in t.columns else t

    def worst(method: str, prefix_end: str, col: str, start: bool = False) -> float:
        sel = t[
            (t["method"] == method)
            & (t["quantity"].str.startswith(prefix_end) if start else t["quantity"].str.endswith(prefix_end))
        ]
        return float(sel[col].max()) if len(sel) else float("nan")

    wrench = t[t["quantity"].str.match(r"^[^.]+\.(F|M)[xyz]$") & ~t["quantity"].str.startswith("total")]
    e = wrench[wrench["method"] == "energy"].set_index("quantity")["rmse"]
    p = wrench[wrench["method"] == "pinv"].set_index("quantity")["rmse"]
    common = e.index.intersection(p.index)
    ratio = float(np.median(p[common] / e[common])) if len(common) else float("nan")
    return {
        "fz_energy": worst("energy", ".Fz", "rmse_pct_bw"),
        "fz_pinv": worst("pinv", ".Fz", "rmse_pct_bw"),
        "ratio": ratio,
        "tau_energy": worst("energy", "tau.", "rmse_pct_peak", start=True),
    }


def sensitivity_outputs(res: Any, out: Path) -> str:
    """Write the sensitivity table (CSV) and its plot; return the headline as text."""
    from castigliano.report import plot_sensitivity

    out.mkdir(parents=True, exist_ok=True)
    res.table.to_csv(out / "sensitivity.csv", index=False)
    plot_sensitivity(res.table, out / "sensitivity.png")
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
        ok = est.table["energy.ok"].to_numpy()
        rows.append({"scenario": sc, **h, "ok": f"{int(ok.sum())}/{ok.size}"})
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
