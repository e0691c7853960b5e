"""HTML validation report: metrics tables and time-series figures like the seeds' slides.

:func:`write_report` writes ``index.html`` (inline CSS, no JavaScript), one PNG per figure next
to it and ``metrics.csv``. Figures are drawn with matplotlib's object-oriented API on the Agg
canvas (no pyplot, no global backend change; works headless); matplotlib is the ``plot`` extra.
How to read the report: docs/validation.md.
"""

from __future__ import annotations

import html
import math
import re
from collections.abc import Mapping, Sequence
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from castigliano.errors import LogError, MissingExtraError
from castigliano.validation import Validation, _kind, format_value, table_cells, validate

__all__ = ["plot_sensitivity", "plot_table", "write_report"]

DPI = 110
_LEGEND_SIDE = 0.05  # least margin left and right of a figure legend [in]
_LEGEND_GAP = 0.12  # between the lowest axis label and the figure legend [in]
#: at most this many points per plotted line (metrics always use every row)
MAX_PLOT_POINTS = 1600
_REF_STYLE = dict(color="black", lw=1.3, ls="-", zorder=3)
_METHOD_STYLES: dict[str, dict[str, Any]] = {
    "pinv": dict(color="tab:orange", lw=1.1, ls="--", zorder=4),
    "energy": dict(color="tab:blue", lw=1.1, ls="-", zorder=5),
    "energy_exact": dict(color="tab:blue", lw=1.1, ls="-", zorder=5),
    "energy_linear": dict(color="tab:green", lw=1.0, ls="-", zorder=6),
    "nlp": dict(color="tab:green", lw=1.0, ls=":", zorder=6),
}
_OTHER_COLORS = ("tab:green", "tab:purple", "tab:brown", "tab:pink", "tab:olive", "tab:cyan")
_METHOD_LABELS = {
    "pinv": "pseudo-inverse",
    "energy": "estimated (energy)",
    "energy_exact": "estimated (energy, exact geometry)",
    "energy_linear": "estimated (energy, linearized)",
    "nlp": "estimated (NLP)",
}
_REF_LABELS = {"meas": "measured", "true": "true (simulation)"}
_PHASE_COLORS = ("#e8eef7", "#f7efe3", "#e9f4e6", "#f4e6ef", "#efefef", "#f7f5dc", "#e3f3f4", "#f1e8f8")


def _mpl() -> Any:
    """The matplotlib Figure class (lazy import; raises MissingExtraError without matplotlib)."""
    try:
        import matplotlib
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError as exc:
        raise MissingExtraError("matplotlib", "plot") from exc

    def new_figure(**kw: Any) -> Any:
        fig = Figure(dpi=DPI, **kw)
        FigureCanvasAgg(fig)
        return fig

    new_figure.rc = lambda: matplotlib.rc_context(_RC)  # type: ignore[attr-defined]
    return new_figure


#: style of every figure (set through rcParams at creation: cheaper than restyling the ticks)
_RC = {
    "xtick.labelsize": 8,
    "ytick.labelsize": 8,
    "axes.labelsize": 9,
    "axes.grid": True,
    "grid.alpha": 0.3,
    "grid.linewidth": 0.6,
    "legend.fontsize": 8,
    "path.simplify": True,
    "agg.path.chunksize": 10000,
}


# ---- public API --------------------------------------------------------------------------
def write_report(
    estimates: pd.DataFrame | Mapping[str, pd.DataFrame],
    out_dir: str | Path,
    *,
    validation: Validation | Mapping[str, Validation] | None = None,
    reference: str | None = None,
    methods: Sequence[str] | None = None,
    weight: float | None = None,
    title: str = "castigliano validation report",
    model_description: str = "",
    extra_sections: Sequence[tuple[str, str]] = (),
    figures: bool | str = True,
    phase_validation: Validation | Mapping[str, Validation] | None = None,
) -> Path:
    """Write an HTML validation report; returns the path of ``index.html``.

    Args:
        estimates: one estimate table, or ``{run name: table}`` (e.g. config1, config2, dynamic):
            one section per run and a combined metrics table.
        out_dir: directory to write ``index.html``, ``metrics.csv`` and the PNGs to (created).
        validation: precomputed :func:`~castigliano.validation.validate` result (one, or one per
            run); default: computed with ``reference``, ``methods``, ``weight``.
        reference: ``"meas"`` or ``"true"``; default: the validation's, else ``meas`` when the
            table has ``meas.*`` columns, else ``true``.
        title: page title.
        model_description: free text shown verbatim (escaped) under "Model".
        extra_sections: ``(heading, html snippet)`` pairs appended as they are (not escaped).
        figures: draw the figures (needs matplotlib): per contact its wrench components, the
            spring loads, the wrench errors and the centres of pressure; ``"all"`` adds the
            spring-load errors (about 30 % more drawing time).
        phase_validation: precomputed per-phase metrics (``validate(..., by_phase=True)`` of all
            rows; one, or one per run), e.g. from :func:`~castigliano.validation.validate_file`
            when the run's table is the decimated :func:`plot_table` of a long file.

    Raises:
        MissingExtraError: ``figures=True`` without matplotlib.
        LogError: see :func:`~castigliano.validation.validate`; no ``time`` column for figures.
    """
    if figures not in (True, False, "all"):
        raise ValueError(f"figures must be True, False or 'all', got {figures!r}")
    new_figure = _mpl() if figures else None
    runs = _runs(estimates)
    vals = _validations(runs, validation, reference, methods, weight)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)

    combined = pd.concat(
        [v.table.assign(run=name)[["run", *v.table.columns]] for name, v in vals.items()], ignore_index=True
    )
    if len(runs) == 1:
        combined = combined.drop(columns="run")
    combined.to_csv(out / "metrics.csv", index=False)

    slugs = _slugs(list(runs))
    sections: list[tuple[str, str, str]] = []  # (anchor, heading, body)
    for name, df in runs.items():
        v = vals[name]
        body = [_run_header(df, v)]
        if len(runs) > 1:
            body.append(_html_table(v.table))
        vp = phase_validation.get(name) if isinstance(phase_validation, Mapping) else phase_validation
        if vp is None and "phase" in df.columns and "rows" not in df.attrs:
            try:
                vp = validate(df, reference=v.reference, methods=v.methods, weight=v.weight, by_phase=True)
            except LogError:
                pass
        if vp is not None:
            body.append("<details><summary>metrics per phase</summary>" + _html_table(vp.table) + "</details>")
        if new_figure is not None:
            with new_figure.rc():
                label = name if len(runs) > 1 else ""
                made = _run_figures(new_figure, df, v, out, slugs[name], label, torque_errors=figures == "all")
            for fname, caption in made:
                body.append(
                    f'<figure><img src="{html.escape(fname)}" alt="{html.escape(caption)}">'
                    f"<figcaption>{html.escape(caption)}</figcaption></figure>"
                )
        sections.append((f"run-{slugs[name]}", f"Run: {name}" if len(runs) > 1 else "Figures", "\n".join(body)))

    page = _page(title, model_description, vals, combined, sections, extra_sections)
    index = out / "index.html"
    index.write_text(page, encoding="utf-8")
    return index


def plot_sensitivity(
    table: pd.DataFrame,
    path: str | Path,
    *,
    aggregate: str = "max",
    title: str = "error growth under model perturbation",
) -> Path:
    """Plot estimation error against model perturbation; returns ``path`` (PNG).

    ``table`` has columns ``perturbation``, ``method``, ``quantity`` and ``rmse_pct_bw`` /
    ``rmse_pct_peak`` (``size`` optional). One panel per perturbation with ``size`` on the x axis
    (numeric sizes), or, without numeric sizes, one panel with the perturbation labels on the x axis.
    Top row: forces (RMSE % of body weight); bottom row: moments and spring loads (RMSE % of
    peak). One line per quantity group (``forces``, ``moments``, ``torques``, ...) and method,
    aggregated over the group's quantities by ``aggregate`` (``max``, ``median`` or ``mean``).
    """
    new_figure = _mpl()
    for c in ("perturbation", "method", "quantity"):
        if c not in table.columns:
            raise LogError("sensitivity table needs this column", column=c)
    if aggregate not in ("max", "median", "mean"):
        raise ValueError(f"aggregate must be max, median or mean, got {aggregate!r}")
    t = table.copy()
    t["group"] = t["quantity"].map(_group)
    t = t[t["group"] != "cop"]  # % of peak of a position means nothing
    numeric = "size" in t.columns and pd.api.types.is_numeric_dtype(t["size"]) and t["size"].notna().all()
    panels = list(dict.fromkeys(t["perturbation"])) if numeric else [None]
    rows = []
    if "rmse_pct_bw" in t.columns and t.loc[t["group"] == "forces", "rmse_pct_bw"].notna().any():
        rows.append(("rmse_pct_bw", ["forces"], "RMSE [% body weight]"))
    others = [g for g in dict.fromkeys(t["group"]) if g != "forces"]
    if "rmse_pct_peak" in t.columns and others:
        rows.append(("rmse_pct_peak", others, "RMSE [% of peak]"))
    if not rows:
        raise LogError("sensitivity table has no rmse_pct_bw (forces) or rmse_pct_peak values", column="rmse_pct_peak")
    groups = list(dict.fromkeys(t["group"]))
    gcolor = {g: f"C{i % 10}" for i, g in enumerate(groups)}
    methods = list(dict.fromkeys(t["method"]))
    markers = {"pinv": "s", "energy": "o"}
    ncols = min(len(panels), 3)
    blocks = math.ceil(len(panels) / ncols)  # panel rows of at most three perturbations
    with new_figure.rc():
        fig, axes = _axes_grid(
            new_figure,
            blocks * len(rows),
            ncols,
            4.2,
            2.7,
            sharex="col" if blocks == 1 else False,
            bottom=1.0,  # set by _bottom_legend
            hgap=0.5 if blocks == 1 else 0.8,
        )
        for k in range(len(panels), blocks * ncols):
            for r in range(len(rows)):
                axes[(k // ncols) * len(rows) + r, k % ncols].set_visible(False)
        labels = list(dict.fromkeys(t["perturbation"]))
        handles: dict[str, Any] = {}
        for r, (metric, gs, ylabel) in enumerate(rows):
            for k, pert in enumerate(panels):
                c = k % ncols
                ax = axes[(k // ncols) * len(rows) + r, c]
                sub = t if pert is None else t[t["perturbation"] == pert]
                for g in gs:
                    for m in methods:
                        s = sub[(sub["group"] == g) & (sub["method"] == m)]
                        if s.empty or not s[metric].notna().any():
                            continue
                        xkey = "size" if numeric else "perturbation"
                        agg = s.groupby(xkey, sort=numeric)[metric].agg(aggregate)
                        if numeric:
                            x = agg.index.to_numpy(dtype=float)
                        else:
                            agg = agg.reindex([p for p in labels if p in agg.index])
                            x = np.array([labels.index(p) for p in agg.index], dtype=float)
                        label = f"{g}, {_METHOD_LABELS.get(m, m)}"
                        (line,) = ax.plot(
                            x,
                            agg.to_numpy(dtype=float),
                            marker=markers.get(m, "^"),
                            ms=4,
                            color=gcolor[g],
                            ls=_METHOD_STYLES.get(m, {}).get("ls", "-.") if numeric else "none",
                            lw=1.3,
                            label=label,
                        )
                        handles.setdefault(label, line)
                if not numeric:
                    ax.set_xticks(range(len(labels)))
                    ax.set_xticklabels(labels, rotation=30, ha="right", fontsize=8)
                    ax.set_xlim(-0.5, len(labels) - 0.5)
                elif r == len(rows) - 1:
                    ax.set_xlabel(f"size of the {pert} perturbation")
                if r == 0 and pert is not None:
                    ax.set_title(str(pert), fontsize=10, y=1.0)
                if c == 0:
                    ax.set_ylabel(ylabel)
                ax.set_ylim(bottom=0)
        _suptitle(fig, title)
        if handles:
            _bottom_legend(fig, list(handles.values()), list(handles), max_cols=4)
        path = Path(path)
        fig.savefig(path, dpi=DPI)
    return path


def plot_table(
    path: str | Path,
    validation: Validation,
    *,
    max_points: int | None = None,
    block_rows: int = 65_536,
) -> pd.DataFrame:
    """The rows of an estimate table file that :func:`write_report`'s figures draw, read in blocks
    (bounded memory whatever the table's length).

    Only the columns plotted are read (``time``, ``phase``, the reference and method columns of
    ``validation``'s quantities and the methods' centres of pressure), and only the rows the
    figures' min/max decimation can show: the table is cut into ``max_points // 2`` buckets of rows
    (the figures' own buckets) and of each bucket the rows that hold the smallest and the largest
    value of every plotted series and of every wrench and spring-load error are kept, with the
    first and last rows and the rows on both sides of a phase change (exact phase shading). Peaks
    survive as in the figures of the whole table. ``attrs["rows"]`` holds the table's row count
    (the report's header); pass the metrics from
    :func:`~castigliano.validation.validate_file` as ``validation`` and ``phase_validation``.
    """
    import tempfile

    import pyarrow as pa
    import pyarrow.parquet as pq

    from castigliano.io import _format, coerce_numeric, csv_to_parquet
    from castigliano.validation import _column_windows, _file_attrs

    p = Path(path)
    if not p.is_file():
        raise LogError("no such file" if not p.exists() else "not a file", path=str(p))
    if _format(p) != "parquet":
        with tempfile.TemporaryDirectory(prefix="castigliano-report-") as tmp:
            staged = Path(tmp) / (p.name.split(".")[0] + ".parquet")
            csv_to_parquet(p, staged)
            return plot_table(staged, validation, max_points=max_points, block_rows=block_rows)
    pf = pq.ParquetFile(p, pre_buffer=False, buffer_size=1 << 20)
    names = list(pf.schema_arrow.names)
    n = int(pf.metadata.num_rows)
    ref, methods = validation.reference, list(validation.methods)
    quantities = [q for q in validation.quantities if _kind(q) != "total"]
    cops = [c for c in names if _is_cop_col(c, methods)]
    cops += [f"{ref}.{c.split('.', 1)[1]}" for c in cops]
    plotted = [f"{x}.{q}" for q in quantities for x in (ref, *methods)]
    plotted = list(dict.fromkeys(c for c in [*plotted, *cops] if c in names))
    errors = [(f"{m}.{q}", f"{ref}.{q}") for q in quantities if _kind(q) in ("wrench", "torque") for m in methods
              if f"{m}.{q}" in names and f"{ref}.{q}" in names]  # fmt: skip
    columns = [c for c in ("time", "phase") if c in names] + plotted
    max_points = MAX_PLOT_POINTS if max_points is None else max_points
    bucket = math.ceil(n / max(max_points // 2, 1))
    block = bucket * max(1, block_rows // bucket)
    reader = _column_windows(pf, columns, block)
    pieces = []
    last_label: Any = None
    for a in range(0, n, block):
        b = min(a + block, n)
        tb = reader.read(a, b)
        k = b - a
        keep = [np.array([0, k - 1])]
        if bucket > 2:
            values = {c: np.asarray(tb.column(c).to_numpy(zero_copy_only=False), dtype=float) for c in plotted}
            for y in values.values():
                keep += _bucket_extremes(y, bucket)
            for m_col, r_col in errors:
                keep += _bucket_extremes(values[m_col] - values[r_col], bucket)
        else:
            keep.append(np.arange(k))
        if "phase" in columns:
            ph = tb.column("phase").to_pandas()
            lab = ph.astype(object).where(ph.notna(), "").astype(str).to_numpy()
            change = np.flatnonzero(lab[1:] != lab[:-1]) + 1
            keep += [change, change - 1]
            if last_label is not None and lab[0] != last_label:
                keep.append(np.array([0]))
            last_label = lab[-1]
        idx = np.unique(np.concatenate(keep))
        pieces.append(tb.take(pa.array(idx[(idx >= 0) & (idx < k)])))
    del reader
    df = coerce_numeric(pa.concat_tables(pieces).to_pandas(), path=str(p))
    df.attrs = {**_file_attrs(pf.schema_arrow), "rows": n}
    return df


def _bucket_extremes(y: np.ndarray, bucket: int) -> list[np.ndarray]:
    """Rows of the smallest and the largest value of ``y`` in each bucket of ``bucket`` rows (as
    :func:`_envelope`: NaN never chosen unless the bucket holds nothing else)."""
    nb = math.ceil(len(y) / bucket)
    Y = np.full(nb * bucket, np.nan)
    Y[: len(y)] = y
    Y = Y.reshape(nb, bucket)
    nan = np.isnan(Y)
    base = np.arange(nb) * bucket
    return [base + np.where(nan, np.inf, Y).argmin(axis=1), base + np.where(nan, -np.inf, Y).argmax(axis=1)]


# ---- runs and validations ----------------------------------------------------------------
def _runs(estimates: pd.DataFrame | Mapping[str, pd.DataFrame]) -> dict[str, pd.DataFrame]:
    if isinstance(estimates, pd.DataFrame):
        return {"run": estimates}
    if isinstance(estimates, Mapping):
        if not estimates:
            raise ValueError("no runs given")
        runs = {str(k): v for k, v in estimates.items()}
        for k, v in runs.items():
            if not isinstance(v, pd.DataFrame):
                raise TypeError(f"run {k!r}: expected a DataFrame, got {type(v).__name__}")
        return runs
    raise TypeError(f"estimates must be a DataFrame or a mapping of DataFrames, got {type(estimates).__name__}")


def _auto_reference(df: pd.DataFrame) -> str:
    if any(isinstance(c, str) and c.startswith("meas.") for c in df.columns):
        return "meas"
    return "true"


def _validations(
    runs: Mapping[str, pd.DataFrame],
    validation: Validation | Mapping[str, Validation] | None,
    reference: str | None,
    methods: Sequence[str] | None,
    weight: float | None,
) -> dict[str, Validation]:
    out: dict[str, Validation] = {}
    for name, df in runs.items():
        v: Validation | None
        if isinstance(validation, Validation):
            if len(runs) > 1:
                raise ValueError("several runs: pass validation as {run name: Validation}")
            v = validation
        elif isinstance(validation, Mapping):
            v = validation.get(name)
        else:
            v = None
        if v is None:
            v = validate(df, reference=reference or _auto_reference(df), methods=methods, weight=weight)
        out[name] = v
    return out


def _slugs(names: Sequence[str]) -> dict[str, str]:
    out: dict[str, str] = {}
    used: set[str] = set()
    for n in names:
        base = re.sub(r"[^A-Za-z0-9_-]+", "_", n).strip("_") or "run"
        s, i = base, 2
        while s in used:
            s, i = f"{base}_{i}", i + 1
        used.add(s)
        out[n] = s
    return out


# ---- figures -----------------------------------------------------------------------------
def _envelope(t: np.ndarray, y: np.ndarray, max_points: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Min/max decimation for plotting: per bucket of samples keep the smallest and the largest
    value, in time order, so that peaks survive (at most ``max_points`` points)."""
    max_points = MAX_PLOT_POINTS if max_points is None else max_points
    n = len(y)
    b = math.ceil(n / max(max_points // 2, 1))
    if b <= 2:
        return t, y
    m = (n // b) * b
    Y = y[:m].reshape(-1, b)
    nan = np.isnan(Y)
    imin = np.where(nan, np.inf, Y).argmin(axis=1)
    imax = np.where(nan, -np.inf, Y).argmax(axis=1)
    base = np.arange(Y.shape[0]) * b
    idx = np.column_stack([base + np.minimum(imin, imax), base + np.maximum(imin, imax)]).ravel()
    idx = np.r_[idx, np.arange(m, n)]
    return t[idx], y[idx]


def _plot(ax: Any, t: np.ndarray, y: np.ndarray, **style: Any) -> None:
    ax.plot(*_envelope(t, y), **style)


def _style(m: str, i: int) -> dict[str, Any]:
    return dict(_METHOD_STYLES.get(m, dict(color=_OTHER_COLORS[i % len(_OTHER_COLORS)], lw=1.0, ls="-.", zorder=6)))


def _phase_spans(df: pd.DataFrame, t: np.ndarray) -> list[tuple[float, float, str]]:
    if "phase" not in df.columns or len(t) == 0:
        return []
    labels = df["phase"].astype(object).where(df["phase"].notna(), "").astype(str).to_numpy()
    change = np.flatnonzero(labels[1:] != labels[:-1]) + 1
    starts = np.r_[0, change]
    ends = np.r_[change, len(labels)]
    if len(starts) > 400:  # too many to shade legibly
        return []
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 0.0
    out = []
    for s, e in zip(starts, ends):
        if labels[s]:
            out.append((float(t[s]), float(t[e - 1]) + dt if e == len(t) else float(t[e]), labels[s]))
    return out


def _shade(ax: Any, spans: list[tuple[float, float, str]], colors: dict[str, str]) -> None:
    for a, b, lab in spans:
        ax.axvspan(a, b, color=colors[lab], lw=0, zorder=0)


def _phase_handles(colors: dict[str, str]) -> list[Any]:
    from matplotlib.patches import Patch

    return [Patch(facecolor=c, edgecolor="0.6", lw=0.5, label=f"phase: {p}") for p, c in colors.items()]


def _grid(n: int, names: Sequence[str]) -> tuple[int, int, list[tuple[int, int]]]:
    """Layout of per-joint panels: left_*/right_* pairs side by side when they match, else 2 columns."""
    left = [s[5:] for s in names if s.startswith("left_")]
    right = [s[6:] for s in names if s.startswith("right_")]
    if left and sorted(left) == sorted(right) and len(left) + len(right) == n:
        order = list(dict.fromkeys(left))
        pos = [(order.index(s[5:]), 0) if s.startswith("left_") else (order.index(s[6:]), 1) for s in names]
        return len(order), 2, pos
    ncols = 1 if n == 1 else 2
    nrows = math.ceil(n / ncols)
    return nrows, ncols, [(i // ncols, i % ncols) for i in range(n)]


def _run_figures(
    new_figure: Any, df: pd.DataFrame, v: Validation, out: Path, slug: str, run_label: str, *, torque_errors: bool
) -> list[tuple[str, str]]:
    if "time" not in df.columns:
        raise LogError("figures need a 'time' column", column="time")
    t = pd.to_numeric(df["time"]).to_numpy(dtype=float)
    td = t
    spans = _phase_spans(df, t)
    pcolors = {p: _PHASE_COLORS[i % len(_PHASE_COLORS)] for i, p in enumerate(dict.fromkeys(s[2] for s in spans))}
    ref = v.reference
    ref_label = _REF_LABELS.get(ref, ref)
    methods = list(v.methods)
    suffix = f" — {run_label}" if run_label else ""

    def series(name: str) -> np.ndarray | None:
        if name not in df.columns:
            return None
        return pd.to_numeric(df[name], errors="coerce").to_numpy(dtype=float)

    def finish(fig: Any, axes: Sequence[Any], handles_ax: Any, fname: str, caption: str) -> tuple[str, str]:
        for ax in axes:
            _shade(ax, spans, pcolors)
        h, lab = handles_ax.get_legend_handles_labels()
        h = h + _phase_handles(pcolors)
        lab = lab + [f"phase: {p}" for p in pcolors]
        if h:
            _bottom_legend(fig, h, lab)
        fig.savefig(out / fname, dpi=DPI, pil_kwargs={"compress_level": 1})
        return fname, caption

    made: list[tuple[str, str]] = []
    quantities = v.quantities
    contacts = list(dict.fromkeys(q.partition(".")[0] for q in quantities if _kind(q) == "wrench"))
    comps_all = list(dict.fromkeys(q.partition(".")[2] for q in quantities if _kind(q) == "wrench"))
    units = dict(zip(v.table["quantity"], v.table["unit"]))

    # 1. one figure per contact: each wrench component vs time
    for c in contacts:
        comps = [k for k in comps_all if f"{c}.{k}" in quantities]
        fig, axes2 = _axes_grid(new_figure, len(comps), 1, 8.2, 1.75)
        axes = axes2[:, 0]
        for ax, k in zip(axes, comps):
            q = f"{c}.{k}"
            _lines(ax, td, series, ref, ref_label, methods, q)
            ax.set_ylabel(f"{k} [{units.get(q, '')}]")
            ax.set_title(f"{_comp_title(k)} at the {c} contact ({k})", fontsize=9, y=1.0, loc="left")
        axes[-1].set_xlabel("time [s]")
        _suptitle(fig, f"Contact wrench, {c}{suffix}")
        made.append(finish(fig, axes, axes[0], f"{slug}_wrench_{_file(c)}.png", f"{c} contact wrench{suffix}"))

    # 2. spring loads
    taus = [q for q in quantities if _kind(q) == "torque"]
    if taus:
        made.append(
            _panel_figure(
                new_figure,
                taus,
                td,
                series,
                ref,
                ref_label,
                methods,
                units,
                finish,
                f"{slug}_torques.png",
                f"Spring loads (joint torques){suffix}",
                error=False,
            )
        )

    # 3. errors vs time: wrench components (rows) x contacts (columns), then spring loads
    if contacts:
        fig, axes = _axes_grid(new_figure, len(comps_all), len(contacts), 4.2, 1.75)
        for j, c in enumerate(contacts):
            for i, k in enumerate(comps_all):
                ax = axes[i, j]
                q = f"{c}.{k}"
                if q not in quantities:
                    ax.set_visible(False)
                    continue
                _error_lines(ax, td, series, ref, methods, q)
                if j == 0:
                    ax.set_ylabel(f"Δ{k} [{units.get(q, '')}]")
                if i == 0:
                    ax.set_title(f"{c} contact", fontsize=9, y=1.0)
            axes[-1, j].set_xlabel("time [s]")
        _suptitle(fig, f"Wrench error (estimate − {ref_label}){suffix}")
        made.append(
            finish(fig, list(axes.ravel()), axes[0, 0], f"{slug}_error_wrench.png", f"wrench errors vs time{suffix}")
        )
    if taus and torque_errors:
        made.append(
            _panel_figure(
                new_figure,
                taus,
                td,
                series,
                ref,
                ref_label,
                methods,
                units,
                finish,
                f"{slug}_error_torques.png",
                f"Spring load error (estimate − {ref_label}){suffix}",
                error=True,
            )
        )

    # 4. centres of pressure
    cops = [
        (c, k)
        for c in dict.fromkeys([*contacts, *(str(x).split(".")[1] for x in df.columns if _is_cop_col(x, methods))])
        for k in ("cop_x", "cop_y")
        if any(f"{m}.{c}.{k}" in df.columns for m in methods)
    ]
    if cops:
        cs = list(dict.fromkeys(c for c, _ in cops))
        ks = list(dict.fromkeys(k for _, k in cops))
        fig, axes = _axes_grid(new_figure, len(ks), len(cs), 4.2, 2.0)
        for j, c in enumerate(cs):
            for i, k in enumerate(ks):
                ax = axes[i, j]
                _lines(ax, td, series, ref, ref_label, methods, f"{c}.{k}")
                ax.set_ylabel(f"{k} [m]")
                ax.set_title(f"{c} contact", fontsize=9, y=1.0)
            axes[-1, j].set_xlabel("time [s]")
        _suptitle(fig, f"Centre of pressure (world frame){suffix}")
        made.append(finish(fig, list(axes.ravel()), axes[0, 0], f"{slug}_cop.png", f"centres of pressure{suffix}"))
    return made


def _axes_grid(
    new_figure: Any,
    nrows: int,
    ncols: int,
    panel_w: float,
    panel_h: float,
    *,
    sharex: bool | str = True,
    bottom: float = 0.9,
    hgap: float = 0.5,
) -> tuple[Any, np.ndarray]:
    """A figure of ``nrows x ncols`` panels of a fixed size [in] with fixed margins (a layout
    engine would cost a second draw per figure)."""
    left, right, top, wgap = 0.85, 0.25, 0.65, 0.9
    w = left + ncols * panel_w + (ncols - 1) * wgap + right
    h = top + nrows * panel_h + (nrows - 1) * hgap + bottom
    fig = new_figure(figsize=(w, h))
    axes = fig.subplots(nrows, ncols, sharex=sharex, squeeze=False)
    fig.subplots_adjust(
        left=left / w,
        right=1 - right / w,
        bottom=bottom / h,
        top=1 - top / h,
        wspace=wgap / panel_w,
        hspace=hgap / panel_h,
    )
    return fig, axes


def _suptitle(fig: Any, text: str) -> None:
    fig.suptitle(text, fontsize=11, y=1 - 0.12 / fig.get_figheight(), va="top")


def _bottom_legend(fig: Any, handles: Sequence[Any], labels: Sequence[str], *, max_cols: int = 6) -> Any:
    """One legend under the panels, inside the figure: as many columns (at most ``max_cols``) as
    the figure's width holds, and a bottom margin just deep enough for the lowest tick and axis
    labels plus the legend. The figure grows or shrinks in height; the panels keep their size in
    inches and the title its place. Measured with the canvas renderer (text extents only, no draw)."""
    renderer = fig.canvas.get_renderer()
    dpi = fig.dpi
    width, height = fig.get_size_inches()
    ncols = min(len(handles), max_cols)
    while True:
        legend = fig.legend(
            handles, labels, loc="lower center", bbox_to_anchor=(0.5, 0.0), ncols=ncols, fontsize=8, frameon=False
        )
        box = legend.get_window_extent(renderer)
        if box.width <= (width - 2 * _LEGEND_SIDE) * dpi or ncols == 1:
            break
        legend.remove()
        ncols -= 1
    sp = fig.subplotpars
    top_in, bottom_in = (1 - sp.top) * height, sp.bottom * height
    shown = [ax for ax in fig.axes if ax.get_visible()]
    floor = min(ax.get_position().y0 for ax in shown)
    bottom_row = [ax for ax in shown if ax.get_position().y0 < floor + 1e-9]  # the rest sits above it
    lowest = min(ax.xaxis.get_tightbbox(renderer).y0 for ax in bottom_row)  # tick labels and x label
    depth = max(bottom_in - lowest / dpi, 0.0)  # tick and axis labels below the lowest panels [in]
    needed = box.y1 / dpi + _LEGEND_GAP + depth  # the legend's anchor stays at the figure's bottom edge
    new_height = height + needed - bottom_in
    fig.set_size_inches(width, new_height)
    fig.subplots_adjust(bottom=needed / new_height, top=1 - top_in / new_height)
    if fig.get_suptitle():
        _suptitle(fig, fig.get_suptitle())
    return legend


def _is_cop_col(name: Any, methods: Sequence[str]) -> bool:
    parts = str(name).split(".")
    return len(parts) == 3 and parts[0] in methods and parts[2] in ("cop_x", "cop_y")


def _lines(ax: Any, td: np.ndarray, series: Any, ref: str, ref_label: str, methods: Sequence[str], q: str) -> None:
    r = series(f"{ref}.{q}")
    if r is not None:
        _plot(ax, td, r, label=ref_label, **_REF_STYLE)
    for i, m in enumerate(methods):
        y = series(f"{m}.{q}")
        if y is not None:
            _plot(ax, td, y, label=_METHOD_LABELS.get(m, m), **_style(m, i))


def _error_lines(ax: Any, td: np.ndarray, series: Any, ref: str, methods: Sequence[str], q: str) -> None:
    r = series(f"{ref}.{q}")
    ax.axhline(0.0, color="black", lw=0.8, zorder=2)
    if r is None:
        return
    for i, m in enumerate(methods):
        y = series(f"{m}.{q}")
        if y is not None:
            _plot(ax, td, y - r, label=_METHOD_LABELS.get(m, m), **_style(m, i))


def _panel_figure(
    new_figure: Any,
    taus: Sequence[str],
    td: np.ndarray,
    series: Any,
    ref: str,
    ref_label: str,
    methods: Sequence[str],
    units: Mapping[str, str],
    finish: Any,
    fname: str,
    title: str,
    *,
    error: bool,
) -> tuple[str, str]:
    joints = [q.partition(".")[2] for q in taus]
    nrows, ncols, pos = _grid(len(taus), joints)
    fig, axes = _axes_grid(new_figure, nrows, ncols, 4.2, 1.75)
    used = set()
    for q, j, (r, c) in zip(taus, joints, pos):
        ax = axes[r, c]
        used.add((r, c))
        if error:
            _error_lines(ax, td, series, ref, methods, q)
        else:
            _lines(ax, td, series, ref, ref_label, methods, q)
        kind = "force" if units.get(q) == "N" else "torque"
        ax.set_ylabel(f"{'Δ' if error else ''}{kind} [{units.get(q, '')}]", fontsize=9)
        ax.set_title(j.replace("_", " "), fontsize=9, y=1.0, loc="left")
    for r in range(nrows):
        for c in range(ncols):
            if (r, c) not in used:
                axes[r, c].set_visible(False)
    for c in range(ncols):
        axes[-1, c].set_xlabel("time [s]")
    _suptitle(fig, title)
    first = axes[pos[0][0], pos[0][1]]
    return finish(fig, [axes[p] for p in used], first, fname, title)


def _comp_title(k: str) -> str:
    return {
        "Fx": "Horizontal force",
        "Fy": "Lateral force",
        "Fz": "Vertical force",
        "Mx": "Moment about x",
        "My": "Moment about y",
        "Mz": "Moment about z",
    }.get(k, k)


def _file(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_-]+", "_", name)


def _group(q: str) -> str:
    kind = _kind(q)
    if kind in ("wrench", "total"):
        return "forces" if q.rpartition(".")[2].startswith("F") else "moments"
    if kind == "torque":
        return "torques"
    if kind == "deflection":
        return "deflections"
    if kind == "cop":
        return "cop"
    return q.partition(".")[0]


# ---- HTML --------------------------------------------------------------------------------
_CSS = """
body{font-family:system-ui,-apple-system,"Segoe UI",Roboto,sans-serif;margin:2em auto;max-width:1200px;
padding:0 1em;color:#222;line-height:1.45}
h1{font-size:1.6em;margin-bottom:.2em}h2{border-bottom:1px solid #ccc;padding-bottom:.2em;margin-top:2em}
.meta{color:#666;font-size:.9em}
table{border-collapse:collapse;font-size:.85em;margin:.8em 0}
th,td{border:1px solid #ddd;padding:.2em .55em}th{background:#f3f3f3;position:sticky;top:0}
td.num{text-align:right;font-variant-numeric:tabular-nums}tr:nth-child(even) td{background:#fafafa}
figure{margin:1.2em 0}figure img{max-width:100%;height:auto;border:1px solid #eee}
figcaption{color:#555;font-size:.9em}pre{background:#f6f6f6;padding:.8em;overflow-x:auto}
nav ul{columns:2}details{margin:.8em 0}summary{cursor:pointer;color:#1a5fb4}
"""


def _html_table(table: pd.DataFrame) -> str:
    headers, rows, right = table_cells(table)
    head = "".join(f"<th>{html.escape(h)}</th>" for h in headers)
    body = "\n".join(
        "<tr>"
        + "".join(
            f'<td class="num">{html.escape(c)}</td>' if r else f"<td>{html.escape(c)}</td>"
            for c, r in zip(cells, right)
        )
        + "</tr>"
        for cells in rows
    )
    return f'<table class="metrics"><thead><tr>{head}</tr></thead>\n<tbody>\n{body}\n</tbody></table>'


def _run_header(df: pd.DataFrame, v: Validation) -> str:
    t = v.table
    excluded = int(t["n_excluded"].max()) if len(t) else 0
    dur = ""
    if "time" in df.columns and len(df) > 1:
        tt = pd.to_numeric(df["time"], errors="coerce")
        dur = f", {format_value(float(tt.iloc[-1] - tt.iloc[0]))} s"
    rows = int(df.attrs.get("rows", len(df)))  # a plot_table holds the rows it plots, attrs["rows"] the table's
    return (
        f'<p class="meta">{rows} rows{dur}; '
        f"reference <b>{html.escape(_REF_LABELS.get(v.reference, v.reference))}</b>"
        f" (<code>{html.escape(v.reference)}.*</code>); methods {html.escape(', '.join(v.methods))}; "
        f"body weight {format_value(v.weight)} N ({html.escape(v.weight_source)}); up to {excluded} rows excluded "
        "per quantity (NaN or not ok)</p>"
    )


def _summary_table(vals: Mapping[str, Validation]) -> str:
    keys = [
        ("worst_Fz_rmse_pct_bw", "worst energy Fz RMSE [% BW]"),
        ("worst_Fz_quantity", "on"),
        ("median_rmse_ratio", "median RMSE ratio pinv / energy, wrench"),
        ("median_torque_rmse_ratio", "median RMSE ratio pinv / energy, spring loads"),
        ("ratio_rows", "rows used for the ratios"),
        ("worst_torque_rmse_pct_peak", "worst energy spring-load RMSE [% peak]"),
        ("worst_torque_quantity", "on"),
    ]
    head = "<th>run</th>" + "".join(f"<th>{html.escape(label)}</th>" for _, label in keys)
    rows = []
    for name, v in vals.items():
        s = v.summary()
        cells = "".join(f'<td class="num">{html.escape(format_value(s.get(k)))}</td>' for k, _ in keys)
        rows.append(f"<tr><td>{html.escape(name)}</td>{cells}</tr>")
    return f"<table><thead><tr>{head}</tr></thead><tbody>{''.join(rows)}</tbody></table>"


def _page(
    title: str,
    model_description: str,
    vals: Mapping[str, Validation],
    combined: pd.DataFrame,
    sections: Sequence[tuple[str, str, str]],
    extra_sections: Sequence[tuple[str, str]],
) -> str:
    try:
        from castigliano import __version__
    except ImportError:  # pragma: no cover
        __version__ = "?"
    stamp = datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    nav = [("summary", "Summary"), ("metrics", "Metrics")]
    if model_description:
        nav.insert(0, ("model", "Model"))
    nav += [(a, h) for a, h, _ in sections]
    nav += [(f"extra-{i}", h) for i, (h, _) in enumerate(extra_sections)]
    parts = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        '<meta name="viewport" content="width=device-width, initial-scale=1">',
        f"<title>{html.escape(title)}</title><style>{_CSS}</style></head><body>",
        f"<h1>{html.escape(title)}</h1>",
        f'<p class="meta">castigliano {html.escape(str(__version__))}, {stamp}. Metric definitions and how to read '
        'this report: docs/validation.md. Metrics are in <a href="metrics.csv">metrics.csv</a>.</p>',
        "<nav><ul>" + "".join(f'<li><a href="#{a}">{html.escape(h)}</a></li>' for a, h in nav) + "</ul></nav>",
    ]
    if model_description:
        parts.append(f'<h2 id="model">Model</h2><pre>{html.escape(model_description)}</pre>')
    parts.append(f'<h2 id="summary">Summary</h2>{_summary_table(vals)}')
    parts.append(
        '<p class="meta">Ratios &gt; 1: the energy estimate is closer to the reference than the pseudo-inverse. '
        "The ratios use the rows where every contact is loaded (the split is indeterminate there).</p>"
    )
    parts.append(f'<h2 id="metrics">Metrics</h2>{_html_table(combined)}')
    for anchor, heading, body in sections:
        parts.append(f'<h2 id="{html.escape(anchor)}">{html.escape(heading)}</h2>\n{body}')
    for i, (heading, snippet) in enumerate(extra_sections):
        parts.append(f'<h2 id="extra-{i}">{html.escape(heading)}</h2>\n{snippet}')
    parts.append("</body></html>")
    return "\n".join(parts) + "\n"
