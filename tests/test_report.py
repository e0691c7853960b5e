"""castigliano.report: the HTML report, its figures, several runs, the lazy matplotlib import."""

from __future__ import annotations

import html
import math
import re
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest

from castigliano.errors import LogError, MissingExtraError
from castigliano.report import MAX_PLOT_POINTS, _envelope, plot_sensitivity, write_report
from castigliano.validation import format_value, validate

JOINTS = ("left_hip", "left_knee", "left_ankle", "right_hip", "right_knee", "right_ankle")
PNG = b"\x89PNG\r\n\x1a\n"


def synthetic(n: int = 1500, seed: int = 0, rate: float = 500.0, weight: float = 490.0) -> pd.DataFrame:
    """Estimate table: 2 contacts (Fx, Fz, My, cop_x), 6 SEA torques, phases, meas and true,
    pinv (equal split of Fz in double stance) and energy (truth + small noise)."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / rate
    quarter = np.minimum((4 * np.arange(n)) // n, 3)
    phase = np.array(["double", "left stance", "double", "right stance"])[quarter]
    share = np.where(phase == "left stance", 1.0, np.where(phase == "right stance", 0.0, 0.5 + 0.3 * np.sin(5 * t)))
    truth = {}
    for c, s in (("left", share), ("right", 1 - share)):
        truth[f"{c}.Fx"] = 25 * s * np.sin(2 * np.pi * 1.1 * t)
        truth[f"{c}.Fz"] = weight * s
        truth[f"{c}.My"] = 6 * s * np.cos(2 * np.pi * 0.6 * t)
    for j, name in enumerate(JOINTS):
        truth[f"tau.{name}"] = (8 + 2 * j) * np.sin(2 * np.pi * (0.4 + 0.1 * j) * t + j)
    d: dict[str, object] = {"time": t}
    for q, v in truth.items():
        d[f"meas.{q}"] = v + rng.normal(0, 1.5, n)
        d[f"true.{q}"] = v
    d["phase"] = phase
    for m, noise in (("energy", 0.8), ("pinv", 2.0)):
        for q, v in truth.items():
            d[f"{m}.{q}"] = v + rng.normal(0, noise, n)
        if m == "pinv":
            total = truth["left.Fz"] + truth["right.Fz"]
            for c in ("left", "right"):
                d[f"pinv.{c}.Fz"] = np.where(phase == "double", total / 2, d[f"pinv.{c}.Fz"])
        for c in ("left", "right"):
            fz = np.asarray(d[f"{m}.{c}.Fz"])
            d[f"{m}.{c}.cop_x"] = np.where(fz > 5, -np.asarray(d[f"{m}.{c}.My"]) / np.maximum(fz, 5), np.nan)
        ok = np.ones(n, bool)
        ok[rng.choice(n, n // 50, replace=False)] = False
        d[f"{m}.ok"] = ok
        d[f"{m}.status"] = np.where(ok, 1, 32)
    d["energy.energy"] = np.abs(rng.normal(0, 1, n))
    return pd.DataFrame(d)


def images(index: Path) -> list[str]:
    return re.findall(r'<img src="([^"]+)"', index.read_text(encoding="utf-8"))


# ---- one run -------------------------------------------------------------------------------
def test_report_writes_html_metrics_and_figures(tmp_path: Path) -> None:
    df = synthetic()
    index = write_report(df, tmp_path / "rep", model_description="exo2d <planar>", title="Config 1")
    assert index == tmp_path / "rep" / "index.html" and index.exists()
    text = index.read_text(encoding="utf-8")
    assert text.startswith("<!DOCTYPE html>") and "<script" not in text
    assert "<title>Config 1</title>" in text and "exo2d &lt;planar&gt;" in text
    names = images(index)
    expected = {
        "run_wrench_left.png",
        "run_wrench_right.png",
        "run_torques.png",
        "run_error_wrench.png",
        "run_cop.png",
    }
    assert set(names) == expected
    for name in names:
        data = (index.parent / name).read_bytes()
        assert data[:8] == PNG and len(data) > 10_000
    assert (index.parent / "metrics.csv").exists()


def test_html_contains_the_metrics_values(tmp_path: Path) -> None:
    df = synthetic()
    v = validate(df, reference="meas")
    index = write_report(df, tmp_path, validation=v, figures=False)
    text = index.read_text(encoding="utf-8")
    for _, r in v.table.iterrows():
        for col in ("rmse", "rmse_pct_peak", "max_abs_error", "bias"):
            assert f'<td class="num">{html.escape(format_value(r[col]))}</td>' in text
    s = v.summary()
    assert format_value(s["worst_Fz_rmse_pct_bw"]) in text and format_value(s["median_rmse_ratio"]) in text
    assert "metrics per phase" in text and "left stance" in text
    back = pd.read_csv(index.parent / "metrics.csv")
    pd.testing.assert_frame_equal(back, v.table, check_dtype=False)
    assert not list(tmp_path.glob("*.png"))


def test_reference_defaults_to_meas_then_true(tmp_path: Path) -> None:
    df = synthetic(400)
    assert "measured" in write_report(df, tmp_path / "a", figures=False).read_text()
    df_true = df.drop(columns=[c for c in df.columns if c.startswith("meas.")])
    text = write_report(df_true, tmp_path / "b", figures=False).read_text()
    assert "true (simulation)" in text
    text = write_report(df, tmp_path / "c", figures=False, reference="true").read_text()
    assert "<code>true.*</code>" in text


def test_all_figures_add_torque_errors_and_extra_sections(tmp_path: Path) -> None:
    index = write_report(
        synthetic(600),
        tmp_path,
        figures="all",
        extra_sections=[("Sensitivity", '<p id="extra-snippet">k <b>+10 %</b></p>')],
    )
    assert "run_error_torques.png" in images(index)
    text = index.read_text()
    assert '<p id="extra-snippet">k <b>+10 %</b></p>' in text and ">Sensitivity</h2>" in text
    with pytest.raises(ValueError, match="figures"):
        write_report(synthetic(100), tmp_path, figures="some")


def test_without_phase_or_cop_columns(tmp_path: Path) -> None:
    df = synthetic(500)
    df = df.drop(columns=["phase", *[c for c in df.columns if c.endswith("cop_x")]])
    names = images(write_report(df, tmp_path))
    assert "run_cop.png" not in names and "run_torques.png" in names


def test_figures_need_time(tmp_path: Path) -> None:
    with pytest.raises(LogError) as info:
        write_report(synthetic(200).drop(columns="time"), tmp_path)
    assert info.value.column == "time"


# ---- several runs --------------------------------------------------------------------------
def test_several_runs_get_one_section_each_and_a_combined_table(tmp_path: Path) -> None:
    runs = {"config 2": synthetic(400, seed=2), "dynamic": synthetic(500, seed=3)}
    vals = {"dynamic": validate(runs["dynamic"], reference="true")}
    index = write_report(runs, tmp_path, validation=vals)
    text = index.read_text()
    for name in runs:
        assert f">Run: {name}</h2>" in text
    names = images(index)
    for slug in ("config_2", "dynamic"):
        assert f"{slug}_wrench_left.png" in names and f"{slug}_torques.png" in names
    for name in names:
        assert (tmp_path / name).read_bytes()[:8] == PNG
    combined = pd.read_csv(tmp_path / "metrics.csv")
    assert list(combined.columns[:2]) == ["run", "method"]
    assert set(combined["run"]) == set(runs)
    dyn = combined[combined["run"] == "dynamic"].drop(columns="run").reset_index(drop=True)
    pd.testing.assert_frame_equal(dyn, vals["dynamic"].table, check_dtype=False)
    assert "<code>true.*</code>" in text and "<code>meas.*</code>" in text
    with pytest.raises(ValueError, match="several runs"):
        write_report(runs, tmp_path, validation=vals["dynamic"], figures=False)


# ---- optional dependency, headless ---------------------------------------------------------
def test_missing_matplotlib_raises_missing_extra(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "matplotlib", None)
    with pytest.raises(MissingExtraError) as info:
        write_report(synthetic(100), tmp_path / "x")
    assert info.value.package == "matplotlib" and info.value.extra == "plot"
    assert "pip install 'castigliano[plot]'" in str(info.value)
    assert not (tmp_path / "x").exists()  # nothing written before the check
    with pytest.raises(MissingExtraError):
        plot_sensitivity(pd.DataFrame({"perturbation": ["a"], "method": ["energy"], "quantity": ["left.Fz"]}), "x.png")
    # the tables need no matplotlib
    assert write_report(synthetic(100), tmp_path / "y", figures=False).exists()


def test_runs_headless_without_pyplot(tmp_path: Path) -> None:
    code = (
        "import sys, numpy as np, pandas as pd\n"
        "from castigliano.report import write_report\n"
        "t = np.arange(300) / 100.0\n"
        "df = pd.DataFrame({'time': t, 'meas.left.Fz': 100 + np.sin(t), 'energy.left.Fz': 100 + np.sin(t) + 0.1,\n"
        "                   'energy.ok': True, 'meas.tau.left_knee': np.cos(t), 'energy.tau.left_knee': np.cos(t)})\n"
        f"write_report(df, {str(tmp_path)!r})\n"
        "assert 'matplotlib.pyplot' not in sys.modules\n"
        "import matplotlib; print(matplotlib.get_backend())\n"
    )
    env = {"PATH": "/usr/bin:/bin", "MPLBACKEND": "", "HOME": str(tmp_path)}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert (tmp_path / "run_wrench_left.png").exists() and (tmp_path / "run_torques.png").exists()


# ---- speed and decimation ------------------------------------------------------------------
def test_envelope_keeps_extremes_and_order() -> None:
    rng = np.random.default_rng(0)
    n = 20_000
    t = np.arange(n) / 1000.0
    y = rng.normal(size=n)
    y[12_345] = 50.0
    y[777] = -40.0
    y[5000:5100] = np.nan
    td, yd = _envelope(t, y)
    assert len(yd) <= MAX_PLOT_POINTS + 2 * n // (MAX_PLOT_POINTS // 2)
    assert np.all(np.diff(td) >= 0)
    assert np.nanmax(yd) == 50.0 and np.nanmin(yd) == -40.0
    assert np.isnan(yd).any()  # a gap stays a gap
    short_t, short_y = _envelope(t[:100], y[:100])
    assert short_y is y[:100] or np.array_equal(short_y, y[:100])


def test_report_of_20000_rows_is_fast(tmp_path: Path) -> None:
    df = synthetic(20_000, rate=1000.0)
    write_report(df.iloc[:50], tmp_path / "warm")  # imports and font cache
    t0 = time.process_time()
    write_report(df, tmp_path / "big")
    elapsed = time.process_time() - t0
    assert elapsed < 10.0, elapsed  # ~2 s of CPU on a 2-core CI box; generous against load
    # metrics use every row, not the decimated plot data
    assert validate(df).table["n"].max() + validate(df).table["n_excluded"].max() == 20_000


# ---- legends inside the figure -------------------------------------------------------------
@pytest.fixture
def saved_figures(monkeypatch: pytest.MonkeyPatch) -> list[Any]:
    """Every matplotlib Figure saved while the test runs, as drawn (after its savefig)."""
    from matplotlib.figure import Figure

    saved: list[Any] = []
    original = Figure.savefig

    def savefig(self: Any, *args: Any, **kwargs: Any) -> None:
        original(self, *args, **kwargs)
        saved.append(self)

    monkeypatch.setattr(Figure, "savefig", savefig)
    return saved


def assert_legends_inside(figures: Sequence[Any]) -> None:
    """Each legend's drawn extent lies within the figure and overlaps no axes' decorations
    (tick labels, axis labels, titles)."""
    assert figures
    for fig in figures:
        renderer = fig.canvas.get_renderer()
        legends = [*fig.legends, *(ax.get_legend() for ax in fig.axes if ax.get_legend() is not None)]
        assert legends, fig.get_suptitle()
        for legend in legends:
            box = legend.get_window_extent(renderer)
            fb = fig.bbox
            inside = box.x0 >= fb.x0 - 0.5 and box.x1 <= fb.x1 + 0.5 and box.y0 >= fb.y0 - 0.5 and box.y1 <= fb.y1 + 0.5
            assert inside, f"{fig.get_suptitle()!r}: legend {box.bounds} outside the figure {fb.bounds}"
            if legend in fig.legends:
                for ax in fig.axes:
                    if ax.get_visible():
                        tight = ax.get_tightbbox(renderer)
                        assert not box.overlaps(tight), f"{fig.get_suptitle()!r}: legend over an axes' labels"


def crowded(n: int = 1500) -> pd.DataFrame:
    """The synthetic table with a third method and the step scenario's five phases: 9 legend entries."""
    df = synthetic(n)
    for c in [c for c in df.columns if c.startswith("energy.")]:
        df["energy_exact." + c[len("energy.") :]] = df[c]
    names = np.array(["settle", "double", "unloading_left", "single_right", "loading_left"])
    df["phase"] = names[np.minimum((5 * np.arange(n)) // n, 4)]
    return df


@pytest.mark.parametrize("contacts", [("left", "right"), ("left",)], ids=["two contacts", "one contact"])
def test_report_legends_lie_inside_their_figures(tmp_path: Path, saved_figures: list[Any], contacts) -> None:
    df = crowded()
    drop = [c for c in df.columns if any(f".{o}." in c for o in ("left", "right") if o not in contacts)]
    write_report(df.drop(columns=drop), tmp_path, figures="all")
    assert len(saved_figures) == len(contacts) + 4  # wrench per contact, loads, load errors, wrench errors, CoP
    assert_legends_inside(saved_figures)


def test_sensitivity_legends_lie_inside_their_figures(tmp_path: Path, saved_figures: list[Any]) -> None:
    t = sensitivity_table()
    plot_sensitivity(t, tmp_path / "numeric.png")
    plot_sensitivity(t[t["perturbation"] == "mass"], tmp_path / "one-panel.png")
    labels = t[t["size"] == 0.1].drop(columns="size")
    plot_sensitivity(labels.assign(perturbation=labels["perturbation"] + " +10 %"), tmp_path / "labels.png")
    assert_legends_inside(saved_figures)


# ---- sensitivity plot ----------------------------------------------------------------------
def sensitivity_table() -> pd.DataFrame:
    rec = []
    for pert in ("stiffness", "mass"):
        for size in (-0.2, -0.1, 0.0, 0.1, 0.2):
            for m in ("pinv", "energy"):
                for q in ("left.Fz", "right.Fx", "left.My", "tau.left_knee"):
                    e = (0.5 if m == "energy" else 3.0) + 10 * abs(size) * (m == "energy")
                    rec.append(
                        dict(
                            perturbation=pert,
                            size=size,
                            method=m,
                            quantity=q,
                            rmse=e,
                            rmse_pct_bw=e if q[-2] == "F" else np.nan,
                            rmse_pct_peak=2 * e,
                        )
                    )
    return pd.DataFrame(rec)


def test_plot_sensitivity_numeric_sizes(tmp_path: Path) -> None:
    path = plot_sensitivity(sensitivity_table(), tmp_path / "sens.png")
    assert path.read_bytes()[:8] == PNG
    # five perturbations wrap onto two panel rows; CoP rows are left out
    t = sensitivity_table()
    many = pd.concat([t.assign(perturbation=t["perturbation"] + s) for s in ("", " A", " B")], ignore_index=True)
    many = many[many["perturbation"] != "mass B"]
    many = pd.concat([many, many.iloc[:4].assign(quantity="left.cop_x")], ignore_index=True)
    assert plot_sensitivity(many, tmp_path / "many.png").read_bytes()[:8] == PNG


def test_plot_sensitivity_labels_and_errors(tmp_path: Path) -> None:
    t = sensitivity_table()
    t = t[t["size"] == 0.1].copy()
    t["perturbation"] = t["perturbation"] + " +10 %"
    t = t.drop(columns="size")
    path = plot_sensitivity(t, tmp_path / "labels.png", aggregate="median")
    assert path.read_bytes()[:8] == PNG
    with pytest.raises(LogError) as info:
        plot_sensitivity(t.drop(columns="quantity"), tmp_path / "bad.png")
    assert info.value.column == "quantity"
    with pytest.raises(ValueError, match="aggregate"):
        plot_sensitivity(t, tmp_path / "bad.png", aggregate="sum")


# ---- long tables: the plotted rows of a file, read in blocks ------------------------------------
def test_plot_table_keeps_every_point_the_figures_draw(tmp_path) -> None:
    """Per plotted series and error, the rows of the full table's min/max envelope (the figures'
    decimation) are among the rows plot_table keeps, whatever the blocks; the phase changes, the
    first and last rows are kept; only the plotted columns are read."""
    from castigliano.io import write_table
    from castigliano.report import plot_table
    from castigliano.validation import validate_file

    n = 40_000
    df = synthetic(n, rate=1000.0)
    path = write_table(df, tmp_path / "est.parquet")
    v = validate_file(path)
    for block_rows in (1000, 65_536):
        small = plot_table(path, v, block_rows=block_rows)
        assert small.attrs["rows"] == n
        rows = np.searchsorted(df["time"].to_numpy(), small["time"].to_numpy())
        assert np.array_equal(df["time"].to_numpy()[rows], small["time"].to_numpy())
        assert not any(c.startswith("true.") for c in small.columns) and "energy.energy" not in small.columns
        kept = set(rows.tolist())
        t = np.arange(n, dtype=float)  # the envelope's rows, as times
        b = math.ceil(n / (MAX_PLOT_POINTS // 2))
        m = (n // b) * b
        series = {c: df[c].to_numpy(float) for c in small.columns if c not in ("time", "phase")}
        series.update({f"{c}-err": df[c].to_numpy(float) - df["meas." + c.split(".", 1)[1]].to_numpy(float)
                       for c in small.columns if c.startswith(("energy.", "pinv.")) and "cop" not in c})  # fmt: skip
        buckets, blocks = math.ceil(n / b), math.ceil(n / (b * max(1, block_rows // b)))
        assert len(small) <= 2 * buckets * len(series) + 2 * 3 + 3 * blocks  # two rows per bucket and series
        for name, y in series.items():
            env_rows = _envelope(t, y)[0].astype(int)
            assert set(env_rows[env_rows < m].tolist()) <= kept, name
        labels = df["phase"].to_numpy()
        change = np.flatnonzero(labels[1:] != labels[:-1]) + 1
        assert set(change.tolist()) | set((change - 1).tolist()) | {0, n - 1} <= kept


def test_report_of_a_streamed_file_has_the_metrics_of_the_whole_table(tmp_path) -> None:
    from castigliano.io import read_log, write_table
    from castigliano.report import plot_table
    from castigliano.validation import validate_file
    from tolerances import EXACT, rel_err

    n = 30_000
    path = write_table(synthetic(n, rate=1000.0), tmp_path / "est.parquet")
    whole = read_log(path)
    write_report(whole, tmp_path / "whole", figures=False)
    v = validate_file(path)
    vp = validate_file(path, by_phase=True, weight=v.weight)
    write_report({"run": plot_table(path, v)}, tmp_path / "streamed", validation={"run": v},
                 phase_validation={"run": vp}, figures=False)  # fmt: skip
    a = pd.read_csv(tmp_path / "whole" / "metrics.csv")
    b = pd.read_csv(tmp_path / "streamed" / "metrics.csv")
    assert a[["method", "quantity", "n", "n_excluded"]].equals(b[["method", "quantity", "n", "n_excluded"]])
    for c in ("rmse", "rmse_pct_peak", "max_abs_error", "bias", "correlation"):
        assert rel_err(b[c], a[c]) <= EXACT, c
    page = (tmp_path / "streamed" / "index.html").read_text()
    assert f"{n} rows" in page and "metrics per phase" in page


def test_cli_report_streams_the_file(tmp_path) -> None:
    pytest.importorskip("matplotlib")
    from typer.testing import CliRunner

    from castigliano.cli import app
    from castigliano.io import write_table

    path = write_table(synthetic(6000, rate=1000.0), tmp_path / "est.parquet")
    res = CliRunner().invoke(app, ["report", str(path), "-o", str(tmp_path / "rep"), "--all-rows"])
    assert res.exit_code == 0, res.output
    page = (tmp_path / "rep" / "index.html").read_text()
    assert "6000 rows" in page and "metrics per phase" in page
    assert (tmp_path / "rep" / "est_wrench_left.png").read_bytes().startswith(PNG)
