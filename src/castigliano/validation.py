"""Validation metrics: estimates against measured (or simulated true) wrenches and spring loads.

:func:`validate` compares every quantity present both as a reference column
(``meas.<q>`` or ``true.<q>``) and as a method column (``<method>.<q>``) of an estimate table
(docs/log-format.md) and returns a :class:`Validation` holding a tidy metrics table.
Metric definitions: docs/validation.md.

>>> v = validate(estimates, reference="true")
>>> print(v)                      # aligned text table
>>> v.ratio("left.Fz")            # RMSE(pinv) / RMSE(energy)
>>> v.summary()
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from castigliano.errors import InputError, LogError

__all__ = ["METRIC_COLUMNS", "Validation", "format_value", "validate", "validate_file"]

#: the metric columns of :attr:`Validation.table`, in order (after ``phase``, ``method``, ``quantity``, ``unit``)
METRIC_COLUMNS = (
    "n",
    "n_excluded",
    "rmse",
    "rmse_pct_bw",
    "rmse_pct_peak",
    "max_abs_error",
    "bias",
    "correlation",
)

#: columns that are not quantities (per method)
_METHOD_META = frozenset({"status", "ok", "energy"})
#: top-level columns that are neither a reference nor a method prefix
_NOT_METHODS = frozenset(
    {"time", "phase", "meas", "true", "q", "qd", "qdd", "motor", "base", "contact", "state", "point"}
)
_WRENCH = ("Fx", "Fy", "Fz", "Mx", "My", "Mz")
_COP = ("cop_x", "cop_y")
_SLIDE = re.compile(r"_(x|y|z)$")
#: a contact counts as loaded (for the split metrics) above this fraction of the body weight
LOADED_FRACTION = 0.05


def format_value(x: Any, digits: int = 4) -> str:
    """A metric as shown in the text and HTML tables: ``digits`` significant digits, ``-`` for NaN."""
    if x is None:
        return "-"
    if isinstance(x, (bool, np.bool_)):
        return str(bool(x))
    if isinstance(x, (int, np.integer)):
        return str(int(x))
    if isinstance(x, (float, np.floating)):
        if not math.isfinite(float(x)):
            return "-"
        return f"{float(x):.{digits}g}"
    return str(x)


@dataclass
class Validation:
    """Result of :func:`validate`.

    Attributes:
        table: tidy metrics, one row per (``phase``,) ``method``, ``quantity``; columns
            ``[phase,] method, quantity, unit, n, n_excluded, rmse, rmse_pct_bw, rmse_pct_peak,
            max_abs_error, bias, correlation``.
        reference: the reference prefix (``"meas"``, ``"true"``...).
        methods: the methods compared.
        weight: body weight [N] used for ``rmse_pct_bw`` (NaN if unknown).
        weight_source: ``"argument"``, ``"attrs"``, ``"median summed reference Fz"`` or ``"none"``.
        by_phase: whether ``table`` is grouped by the ``phase`` column.
        n_rows: rows selected (after ``rows=``), before per-quantity exclusions.
        split_table: the same metrics (not grouped by phase) for the components the split
            decides — per-contact wrenches and spring loads — on the rows where every contact
            carries more than ``LOADED_FRACTION`` of the weight in the reference; ``None`` with
            fewer than two contacts.
        split_rows: number of such rows.
    """

    table: pd.DataFrame
    reference: str
    methods: tuple[str, ...]
    weight: float
    weight_source: str = "none"
    by_phase: bool = False
    n_rows: int = 0
    split_table: pd.DataFrame | None = field(default=None, repr=False)
    split_rows: int = 0

    # -- access --------------------------------------------------------------------------
    @property
    def quantities(self) -> tuple[str, ...]:
        """The quantities compared, in table order."""
        return tuple(dict.fromkeys(self.table["quantity"]))

    def metric(self, quantity: str, method: str = "energy", metric: str = "rmse", *, phase: str | None = None) -> float:
        """One metric of one quantity and method (of one phase when grouped by phase)."""
        t = self._select(self.table, quantity, method, phase)
        return float(t[metric].iloc[0])

    def ratio(self, quantity: str, a: str = "pinv", b: str = "energy", *, phase: str | None = None) -> float:
        """RMSE of method ``a`` over RMSE of method ``b`` for ``quantity`` (> 1: ``b`` is better).

        NaN when ``b``'s RMSE is zero or either is undefined.
        """
        ra = self.metric(quantity, a, "rmse", phase=phase)
        rb = self.metric(quantity, b, "rmse", phase=phase)
        return ra / rb if (math.isfinite(ra) and math.isfinite(rb) and rb > 0) else float("nan")

    def _select(self, t: pd.DataFrame, quantity: str, method: str, phase: str | None) -> pd.DataFrame:
        if method not in self.methods:
            raise KeyError(f"method {method!r} not validated; methods: {', '.join(self.methods)}")
        sel = t[(t["method"] == method) & (t["quantity"] == quantity)]
        if sel.empty:
            raise KeyError(f"quantity {quantity!r} not validated; quantities: {', '.join(self.quantities)}")
        if self.by_phase:
            phases = list(dict.fromkeys(sel["phase"]))
            if phase is None:
                raise KeyError(f"table is grouped by phase: pass phase= one of {', '.join(map(str, phases))}")
            sel = sel[sel["phase"] == phase]
            if sel.empty:
                raise KeyError(f"phase {phase!r} not in the table; phases: {', '.join(map(str, phases))}")
        elif phase is not None:
            raise KeyError("table is not grouped by phase (validate(..., by_phase=True))")
        return sel

    def summary(self, a: str = "pinv", b: str = "energy") -> dict[str, Any]:
        """Headline figures.

        Keys: ``reference``, ``weight_N``, ``rows``; ``worst_Fz_rmse_pct_bw`` and
        ``worst_Fz_quantity`` (method ``b``, per contact, worst over contacts and phases);
        ``median_rmse_ratio`` (median over the per-contact wrench components of RMSE(a)/RMSE(b),
        on the multi-contact rows of :attr:`split_table` when available, else on all rows),
        ``median_torque_rmse_ratio`` (same over spring loads), ``ratio_rows`` (rows used for the ratios);
        ``worst_torque_rmse_pct_peak`` and ``worst_torque_quantity`` (method ``b``).
        """
        t = self.table
        out: dict[str, Any] = {"reference": self.reference, "weight_N": self.weight, "rows": self.n_rows}
        tb = t[t["method"] == b]
        fz = tb[tb["quantity"].map(lambda s: _kind(s) == "wrench" and s.endswith(".Fz"))]
        out.update(_worst(fz, "rmse_pct_bw", "Fz"))
        tau = tb[tb["quantity"].map(lambda s: _kind(s) == "torque")]
        out.update(_worst(tau, "rmse_pct_peak", "torque"))
        split = self.split_table if self.split_table is not None and self.split_rows > 0 else None
        base = split if split is not None else (t if not self.by_phase else None)
        ratios_w: list[float] = []
        ratios_t: list[float] = []
        if base is not None and a in self.methods and b in self.methods:
            ra = base[base["method"] == a].set_index("quantity")["rmse"]
            rb = base[base["method"] == b].set_index("quantity")["rmse"]
            for q in ra.index.intersection(rb.index):
                if rb[q] > 0 and math.isfinite(ra[q]) and math.isfinite(rb[q]):
                    (ratios_w if _kind(q) == "wrench" else ratios_t if _kind(q) == "torque" else []).append(
                        ra[q] / rb[q]
                    )
        out["median_rmse_ratio"] = float(np.median(ratios_w)) if ratios_w else float("nan")
        out["median_torque_rmse_ratio"] = float(np.median(ratios_t)) if ratios_t else float("nan")
        out["ratio_rows"] = self.split_rows if split is not None else (self.n_rows if base is not None else 0)
        return out

    # -- output --------------------------------------------------------------------------
    def to_markdown(self, digits: int = 4) -> str:
        """The metrics as an aligned Markdown pipe table (readable as plain text)."""
        return _text_table(self.table, digits)

    def __str__(self) -> str:
        head = (
            f"validation against {self.reference!r}: {self.n_rows} rows, methods {', '.join(self.methods)}, "
            f"weight {format_value(self.weight)} N ({self.weight_source})"
        )
        return head + "\n\n" + self.to_markdown()

    def to_csv(self, path: str | Path) -> Path:
        """Write :attr:`table` as CSV (full precision); returns the path."""
        path = Path(path)
        self.table.to_csv(path, index=False)
        return path


# ---- public entry point ------------------------------------------------------------------
def validate(
    estimates: pd.DataFrame | Mapping[str, Any] | str | Path,
    *,
    reference: str = "meas",
    methods: Sequence[str] | None = None,
    weight: float | None = None,
    by_phase: bool = False,
    rows: Any = None,
    units: Mapping[str, str] | None = None,
    reference_cutoff_hz: float | None = None,
) -> Validation:
    """Compare estimates with a reference.

    Args:
        estimates: estimate table (docs/log-format.md), or a mapping column -> 1-D array.
        reference: prefix of the reference columns: ``"meas"`` (force plates, measured SEA
            torques) or ``"true"`` (simulator); any method prefix works too (e.g. ``"nlp"``).
        methods: methods to evaluate; default: every prefix with ``<m>.ok``/``<m>.status``
            columns, or failing that any prefix sharing a quantity with the reference.
        weight: body weight [N] for ``rmse_pct_bw``. Default: ``estimates.attrs["weight"]`` if
            present, else the median over the selected rows of the summed reference ``Fz`` of
            all contacts (NaN if there is no reference ``Fz``).
        by_phase: group the metrics by the ``phase`` column (missing labels: ``"(none)"``).
        rows: boolean mask of the rows to use (default all).
        units: unit per quantity, overriding the defaults (also read from ``attrs["units"]``).
            Defaults: ``F*`` N, ``M*`` N m, ``cop_*`` m, ``tau.<joint>`` N m (N for joints named
            ``*_x|_y|_z``, the slides), ``defl.<joint>`` rad (m for slides).
        reference_cutoff_hz: low-pass the reference columns at this cutoff [Hz] first (the
            zero-lag Butterworth of :func:`castigliano.signals.lowpass`, over the whole table):
            scores at the bandwidth of the kinematics, as gait labs filter force-plate and
            kinematic data at one cutoff (Kristianslund et al. 2012, docs/references.md); an
            estimate from 6 Hz kinematics cannot follow what the plates see above it
            (docs/results.md). ``None``: the raw reference. Needs a ``time`` column.

    A row is excluded from a (method, quantity) metric when the estimate or the reference is
    NaN or the method's ``ok`` is false (or, without an ``ok`` column, when ``status`` has a
    failure flag); exclusions are counted in ``n_excluded``.

    A path (Parquet, CSV) is read in row blocks by :func:`validate_file` (bounded memory, the same
    table).

    Raises:
        LogError: no reference columns, no method columns, nothing in common, a mask or column
            of the wrong length, a non-numeric column.
    """
    if isinstance(estimates, str | Path):
        return validate_file(estimates, reference=reference, methods=methods, weight=weight, by_phase=by_phase,
                             rows=rows, units=units, reference_cutoff_hz=reference_cutoff_hz)  # fmt: skip
    df = _as_frame(estimates)
    n_total = len(df)
    mask = _row_mask(rows, n_total)
    _, methods, quantities = _compared(df, reference, methods)

    data: dict[str, np.ndarray] = {}

    def col(name: str) -> np.ndarray:
        if name not in data:
            data[name] = _numeric(df, name)
        return data[name]

    contacts = _contacts(quantities)
    totals = _totals(quantities, contacts, methods, df)
    ok = {m: _ok(df, m) for m in methods}

    # weight
    unit_map = dict(df.attrs.get("units", {}) or {})
    unit_map.update(units or {})
    weight_f, source = _weight(df, weight, reference, contacts, quantities, mask, col)

    band = _band_limiter(df, reference_cutoff_hz)

    def ref_series(q: str) -> np.ndarray:
        if q.startswith("total."):
            comp = q.split(".", 1)[1]
            return np.sum([band(col(f"{reference}.{c}.{comp}")) for c in contacts], axis=0)
        return band(col(f"{reference}.{q}"))

    def est_series(m: str, q: str) -> np.ndarray | None:
        if q.startswith("total."):
            comp = q.split(".", 1)[1]
            names = [f"{m}.{c}.{comp}" for c in contacts]
            if not all(n in df.columns for n in names):
                return None
            return np.sum([col(n) for n in names], axis=0)
        name = f"{m}.{q}"
        return col(name) if name in df.columns else None

    all_q = _ordered(quantities + totals)
    groups: list[tuple[str | None, np.ndarray]]
    if by_phase:
        if "phase" not in df.columns:
            raise LogError("by_phase=True needs a 'phase' column", column="phase")
        labels = df["phase"].astype(object).where(df["phase"].notna(), "(none)").astype(str).to_numpy()
        groups = [(p, mask & (labels == p)) for p in dict.fromkeys(labels[mask])]
    else:
        groups = [(None, mask)]

    def metrics_table(groups: list[tuple[str | None, np.ndarray]], qs: list[str]) -> pd.DataFrame:
        records: list[dict[str, Any]] = []
        for phase, g in groups:
            for m in methods:
                for q in qs:
                    est = est_series(m, q)
                    if est is None:
                        continue
                    ref = ref_series(q)
                    use = g & ok[m] & np.isfinite(est) & np.isfinite(ref)
                    rec: dict[str, Any] = {} if phase is None else {"phase": phase}
                    rec.update(method=m, quantity=q, unit=_unit(q, unit_map))
                    rec.update(_metrics(est[use], ref[use]))
                    rec["n_excluded"] = int(g.sum()) - rec["n"]
                    rec["rmse_pct_bw"] = (
                        100.0 * rec["rmse"] / weight_f if _is_force(q) and math.isfinite(weight_f) else float("nan")
                    )
                    records.append(rec)
        return _records_table(records, grouped=bool(groups) and groups[0][0] is not None)

    table = metrics_table(groups, all_q)

    split_table, split_rows = None, 0
    fz = [f"{reference}.{c}.Fz" for c in contacts if f"{c}.Fz" in quantities]
    if len(contacts) >= 2 and len(fz) == len(contacts) and math.isfinite(weight_f):
        loaded = np.all([col(f) > LOADED_FRACTION * weight_f for f in fz], axis=0)
        split_mask = mask & loaded
        split_rows = int(split_mask.sum())
        split_q = [q for q in quantities if _kind(q) in ("wrench", "torque")]
        split_table = metrics_table([(None, split_mask)], split_q)

    return Validation(
        table=table,
        reference=reference,
        methods=tuple(methods),
        weight=weight_f,
        weight_source=source,
        by_phase=by_phase,
        n_rows=int(mask.sum()),
        split_table=split_table,
        split_rows=split_rows,
    )


def _compared(
    df: pd.DataFrame, reference: str, methods: Sequence[str] | None
) -> tuple[list[str], list[str], list[str]]:
    """The reference quantities, the methods and the quantities compared (only ``df.columns`` is read)."""
    prefix = f"{reference}."
    ref_q = [c[len(prefix) :] for c in df.columns if isinstance(c, str) and c.startswith(prefix)]
    ref_q = [q for q in ref_q if q not in _METHOD_META]
    if not ref_q:
        raise LogError(
            f"no reference columns '{reference}.*' in the table (have: {_prefixes(df)})", column=f"{reference}.*"
        )
    if methods is None:
        methods = _detect_methods(df, reference, ref_q)
        if not methods:
            raise LogError(
                f"no method columns '<method>.<quantity>' matching the reference quantities (have: {_prefixes(df)})",
                column="<method>.*",
            )
    else:
        methods = list(methods)
        if not methods:
            raise LogError("methods is empty", column="<method>.*")
        for m in methods:
            if not any(isinstance(c, str) and c.startswith(f"{m}.") for c in df.columns):
                raise LogError(f"no columns for method {m!r} (have: {_prefixes(df)})", column=f"{m}.*")
    quantities = _ordered([q for q in ref_q if any(f"{m}.{q}" in df.columns for m in methods)])
    if not quantities:
        raise LogError(
            f"no quantity of the reference {reference!r} is estimated by {', '.join(methods)}", column=f"{reference}.*"
        )
    return ref_q, list(methods), quantities


def _band_limiter(df: pd.DataFrame, cutoff_hz: float | None) -> Callable[[np.ndarray], np.ndarray]:
    """The reference filter of :func:`validate`: identity, or a zero-lag low-pass at ``cutoff_hz``
    over the table's rows (NaN runs bridged for the filter and NaN again after it)."""
    if cutoff_hz is None:
        return lambda x: x
    from castigliano.signals import lowpass

    if "time" not in df.columns:
        raise LogError("reference_cutoff_hz needs a 'time' column for the sample rate", column="time")
    t = _numeric(df, "time")
    if t.size < 2 or not np.all(np.diff(t) > 0):
        raise LogError("reference_cutoff_hz needs increasing times", column="time")
    rate = 1.0 / float(np.median(np.diff(t)))
    if isinstance(cutoff_hz, bool) or not (isinstance(cutoff_hz, int | float) and 0 < cutoff_hz < rate / 2):
        raise InputError(f"must be in (0, {rate / 2:g}) Hz, got {cutoff_hz!r}", parameter="reference_cutoff_hz")
    cache: dict[int, np.ndarray] = {}

    def band(x: np.ndarray) -> np.ndarray:
        key = id(x)  # the columns are cached by validate() for the whole call: ids are stable
        if key not in cache:
            ok = np.isfinite(x)
            if ok.sum() < 2:
                cache[key] = x
            else:
                filled = np.interp(t, t[ok], x[ok])
                cache[key] = np.where(ok, lowpass(filled, rate, float(cutoff_hz)), np.nan)
        return cache[key]

    return band


# ---- streamed: a table file in row blocks (docs/validation.md § Long tables) -------------
#: rows per block of :func:`validate_file` (castigliano's Parquet row groups)
STREAM_BLOCK_ROWS = 65_536
#: the fields of a streamed accumulator, per (group, quantity): rows used, means of the reference
#: and the estimate (less their shifts), their centred sums of squares and co-moment, max |e|,
#: Σ(e / max|e|)², Σe, the reference's and the estimate's ranges, and the shifts (the first
#: reference and estimate values of the group: their differences from nearby values are exact)
_N, _MX, _MY, _M2X, _M2Y, _CXY, _EMAX, _SSQ, _SE, _XMIN, _XMAX, _YMIN, _YMAX, _KX, _KY = range(15)
_FIELDS = 15
_ONE_GROUP = np.zeros(1, dtype=np.int64)


def _new_acc(groups: int, width: int) -> np.ndarray:
    acc = np.zeros((groups, width, _FIELDS))
    acc[..., _XMIN] = acc[..., _YMIN] = np.inf
    acc[..., _XMAX] = acc[..., _YMAX] = -np.inf
    return acc


def _grow(acc: np.ndarray, groups: int) -> np.ndarray:
    if acc.shape[0] >= groups:
        return acc
    return np.concatenate([acc, _new_acc(groups - acc.shape[0], acc.shape[1])])


def _accumulate_py(ref: np.ndarray, est: np.ndarray, cols: np.ndarray, group: np.ndarray, present: np.ndarray,
                   acc: np.ndarray) -> None:  # fmt: skip
    """Merge one block into ``acc`` (groups, quantities, fields): for each quantity ``j`` of
    ``cols`` and group ``g`` of ``present``, the rows ``i`` with ``group[i] == g`` and finite
    ``ref[j, i]``, ``est[j, i]``. The values are shifted by the group's first ones, the block's
    sums centred on the block's own means (two passes over the block), then merged with Chan's
    update, so that large offsets do not cancel (the shift keeps a small variation on a large
    offset from losing digits in the means and their differences); the
    squared errors are summed scaled by the block's max |e| and rescaled on merging (no under- or
    overflow)."""
    k = ref.shape[1]
    for jj in range(cols.shape[0]):
        j = cols[jj]
        for gg in range(present.shape[0]):
            g = present[gg]
            n = 0
            sx = sy = se = emax = 0.0
            a = acc[g, j]
            shifted = a[_N] > 0
            kx = a[_KX]
            ky = a[_KY]
            xmin = ymin = np.inf
            xmax = ymax = -np.inf
            for i in range(k):
                if group[i] != g:
                    continue
                x = ref[j, i]
                y = est[j, i]
                if not (np.isfinite(x) and np.isfinite(y)):
                    continue
                if not shifted:
                    kx, ky, shifted = x, y, True
                e = y - x
                n += 1
                sx += x - kx
                sy += y - ky
                se += e
                emax = max(emax, abs(e))
                xmin = min(xmin, x)
                xmax = max(xmax, x)
                ymin = min(ymin, y)
                ymax = max(ymax, y)
            if n == 0:
                continue
            mx = sx / n  # the block's means
            my = sy / n
            m2x = m2y = cxy = ssq = 0.0
            for i in range(k):
                if group[i] != g:
                    continue
                x = ref[j, i]
                y = est[j, i]
                if not (np.isfinite(x) and np.isfinite(y)):
                    continue
                dx = (x - kx) - mx
                dy = (y - ky) - my
                m2x += dx * dx
                m2y += dy * dy
                cxy += dx * dy
                if emax > 0:
                    r = (y - x) / emax
                    ssq += r * r
            na = a[_N]
            nb = float(n)
            if na == 0:
                a[_N], a[_MX], a[_MY], a[_M2X], a[_M2Y], a[_CXY] = nb, mx, my, m2x, m2y, cxy
                a[_KX], a[_KY] = kx, ky
                a[_EMAX], a[_SSQ], a[_SE] = emax, ssq, se
            else:
                nn = na + nb
                dmx = mx - a[_MX]
                dmy = my - a[_MY]
                f = na * nb / nn
                a[_M2X] += m2x + dmx * dmx * f
                a[_M2Y] += m2y + dmy * dmy * f
                a[_CXY] += cxy + dmx * dmy * f
                a[_MX] += dmx * nb / nn
                a[_MY] += dmy * nb / nn
                a[_N] = nn
                s = max(a[_EMAX], emax)
                if s > 0:
                    old = a[_SSQ] * (a[_EMAX] / s) ** 2 if a[_EMAX] > 0 else 0.0
                    new = ssq * (emax / s) ** 2 if emax > 0 else 0.0
                    a[_SSQ] = old + new
                a[_EMAX] = s
                a[_SE] += se
            a[_XMIN] = min(a[_XMIN], xmin)
            a[_XMAX] = max(a[_XMAX], xmax)
            a[_YMIN] = min(a[_YMIN], ymin)
            a[_YMAX] = max(a[_YMAX], ymax)


try:  # compiled when numba is there (it is a dependency of the estimators); the same code otherwise
    from numba import njit

    _accumulate = njit(cache=True, nogil=True)(_accumulate_py)
except ImportError:  # pragma: no cover
    _accumulate = _accumulate_py


def _finish(a: np.ndarray) -> dict[str, Any]:
    """:func:`_metrics` from one accumulator."""
    n = int(a[_N])
    nan = float("nan")
    if n == 0:
        return dict(n=0, rmse=nan, rmse_pct_peak=nan, max_abs_error=nan, bias=nan, correlation=nan)
    emax = float(a[_EMAX])
    rmse = emax * math.sqrt(a[_SSQ] / n) if emax > 0 else 0.0
    peak = max(abs(a[_XMIN]), abs(a[_XMAX]))
    const_x = a[_XMAX] - a[_XMIN] <= 1e-12 * peak
    const_y = a[_YMAX] - a[_YMIN] <= 1e-12 * max(abs(a[_YMIN]), abs(a[_YMAX]))
    corr = nan
    if n >= 2 and not const_x and not const_y:
        den = math.sqrt(a[_M2X]) * math.sqrt(a[_M2Y])
        if den > 0 and math.isfinite(den):
            corr = float(np.clip(a[_CXY] / den, -1.0, 1.0))
    return dict(
        n=n,
        rmse=float(rmse),
        rmse_pct_peak=100.0 * rmse / peak if peak > 0 else nan,
        max_abs_error=emax,
        bias=float(a[_SE] / n),
        correlation=corr,
    )


@dataclass(frozen=True)
class _Window:
    """:class:`castigliano.chunked.Window` without its imports: rows ``[start, stop)``, of which
    ``[keep_start, keep_stop)`` are kept."""

    start: int
    keep_start: int
    keep_stop: int
    stop: int


#: the EDGE bit of castigliano.signals.RowFlag (tested equal), without importing scipy
_EDGE = 4


def scored_block(table: pd.DataFrame) -> np.ndarray:
    """:func:`castigliano.pipeline.scored_rows` of a block (the same rows, tested), without the
    estimation stack's imports: not the bench's ``settle`` phase, not the filters' ``EDGE`` rows."""
    keep = np.ones(len(table), dtype=bool)
    if "phase" in table.columns:
        keep &= (table["phase"].astype(str) != "settle").to_numpy()
    if "signal_flags" in table.columns:
        keep &= (table["signal_flags"].to_numpy().astype(np.int64) & _EDGE) == 0
    return keep


def _column_windows(pf: Any, columns: Sequence[str], batch_rows: int) -> Any:
    """Rows ``[a, b)`` of some columns of a Parquet file (:class:`castigliano.io.BatchWindows`).
    Decoded on one thread (on 2 shared cores pyarrow's threads cost more wall time than they save:
    1 h at 1 kHz, 4.7 s instead of 7.1 s, 0.49 GB instead of 0.53 GB, measured), a background one
    (:func:`castigliano.io.prefetched`), ahead of the scoring."""
    from castigliano.io import BatchWindows, prefetched

    batches = pf.iter_batches(batch_size=batch_rows, columns=list(columns), use_threads=False)
    return BatchWindows(prefetched(batches))  # the next batches decoded while one is scored


def _floats(table: Any, name: str, factor: float) -> np.ndarray:
    """Column ``name`` of a pyarrow table as float64 (nulls NaN), times its unit factor."""
    import pyarrow as pa

    arr = table.column(name)
    if pa.types.is_floating(arr.type) or pa.types.is_integer(arr.type):
        out = np.asarray(arr.to_numpy(), dtype=np.float64)
    else:
        out = _numeric(pd.DataFrame({name: arr.to_pandas()}), name)
    return out * factor if factor != 1.0 else out


def _file_attrs(schema: Any) -> dict[str, Any]:
    """``DataFrame.attrs`` as pyarrow stores them in a Parquet file's pandas metadata (what
    :func:`castigliano.io.read_log` restores: ``attributes``)."""
    import json

    raw = (schema.metadata or {}).get(b"pandas")
    try:
        return dict(json.loads(raw).get("attributes") or {}) if raw else {}
    except (ValueError, TypeError, AttributeError):
        return {}


def validate_file(
    path: str | Path,
    *,
    reference: str = "meas",
    methods: Sequence[str] | None = None,
    weight: float | None = None,
    by_phase: bool = False,
    rows: Any = None,
    units: Mapping[str, str] | None = None,
    reference_cutoff_hz: float | None = None,
    block_rows: int = STREAM_BLOCK_ROWS,
) -> Validation:
    """:func:`validate` of an estimate table file (Parquet, CSV), read in blocks of ``block_rows``
    rows: the same :class:`Validation` as ``validate(read_log(path), ...)`` in bounded memory.

    Only the columns compared are read (the reference and method columns, ``<m>.ok``/``<m>.status``,
    ``phase``, ``signal_flags``, ``time``); every metric comes from running sums per (phase, method,
    quantity) merged block by block (docs/validation.md § Long tables). ``rows`` is a boolean mask
    of the table's rows or a function of a block, called with a DataFrame of the block's ``time``,
    ``phase``, ``signal_flags`` and ok/status columns (those present) and returning its mask, e.g.
    :func:`castigliano.pipeline.scored_rows`. With ``reference_cutoff_hz`` the blocks are filtered
    inside windows with a halo (:func:`castigliano.chunked.plan_windows`) long enough for the
    filter's edge transient to vanish. A CSV file is converted to a temporary Parquet file first
    (:func:`castigliano.io.csv_to_parquet`).

    Memory: one window of the columns read, plus 1 byte per row (the mask) when the weight is
    inferred or the reference filtered, 8 bytes per selected row for an inferred weight (the
    median) and 16 per row for ``time`` when filtering (its median step).
    """
    import pyarrow.parquet as pq

    from castigliano.io import _check_names, _format, _parquet_units, csv_to_parquet

    p = Path(path)
    kind = _format(p)
    if not p.is_file():
        raise LogError("no such file" if not p.exists() else "not a file", path=str(p))
    if isinstance(block_rows, bool) or not isinstance(block_rows, int) or block_rows < 1:
        raise InputError(f"must be an integer >= 1, got {block_rows!r}", parameter="block_rows")
    args = dict(reference=reference, methods=methods, weight=weight, by_phase=by_phase, rows=rows, units=units,
                reference_cutoff_hz=reference_cutoff_hz, block_rows=block_rows)  # fmt: skip
    if kind != "parquet":
        import tempfile

        with tempfile.TemporaryDirectory(prefix="castigliano-validate-") as tmp:
            staged = Path(tmp) / (p.name.split(".")[0] + ".parquet")
            csv_to_parquet(p, staged)
            return validate_file(staged, **args)  # type: ignore[arg-type]
    try:
        pf = pq.ParquetFile(p, pre_buffer=False, buffer_size=1 << 20)
        raw_names = list(pf.schema_arrow.names)
        names = _check_names(raw_names, str(p))
    except LogError:
        raise
    except Exception as exc:
        raise LogError(f"cannot read the Parquet file: {type(exc).__name__}: {exc}", path=str(p)) from exc
    source = dict(zip(names, raw_names))
    n_total = int(pf.metadata.num_rows)
    if not names:
        raise LogError("empty log: no columns", path=str(p))
    if n_total == 0:
        raise LogError("empty log: no data rows", path=str(p))
    attrs = _file_attrs(pf.schema_arrow)
    from castigliano.io import UNIT_FACTORS

    file_units = {c: u for c, u in _parquet_units(p).items() if c in names}
    bad = {c: u for c, u in file_units.items() if u not in UNIT_FACTORS}
    if bad:
        c, u = next(iter(bad.items()))
        known = ", ".join(k for k in UNIT_FACTORS if k)
        raise LogError(f"unknown unit {u!r} in the Parquet field metadata; known: {known}", column=c, path=str(p))
    if file_units:
        attrs["units"] = {**dict(attrs.get("units", {}) or {}), **file_units}
    factor = {c: UNIT_FACTORS[u] for c, u in file_units.items()}  # as read_log converts them

    band = reference_cutoff_hz is not None
    mask_fn = rows if callable(rows) else None
    mask_all = None if rows is None or mask_fn is not None else _row_mask(rows, n_total)
    head = pd.DataFrame(columns=names)
    head.attrs = attrs
    _, methods, quantities = _compared(head, reference, methods)
    contacts = _contacts(quantities)
    totals = _totals(quantities, contacts, methods, head)
    unit_map = dict(attrs.get("units", {}) or {})
    unit_map.update(units or {})
    all_q = _ordered(quantities + totals)
    col_of = {q: i for i, q in enumerate(all_q)}

    def parts(prefix: str, q: str) -> list[str]:
        if q.startswith("total."):
            comp = q.split(".", 1)[1]
            return [f"{prefix}.{c}.{comp}" for c in contacts]
        return [f"{prefix}.{q}"]

    ref_cols = list(dict.fromkeys(c for q in all_q for c in parts(reference, q)))
    est_parts = {m: {q: parts(m, q) for q in all_q if all(c in names for c in parts(m, q))} for m in methods}
    ok_cols = [f"{m}.ok" if f"{m}.ok" in names else f"{m}.status" for m in methods]
    ok_cols = [c for c in ok_cols if c in names]
    meta_cols = [c for c in ("time", "phase", "signal_flags", *ok_cols) if c in names and (c != "time" or band)]
    est_cols = list(dict.fromkeys(c for m in methods for cs in est_parts[m].values() for c in cs))
    fz = [f"{reference}.{c}.Fz" for c in contacts if f"{c}.Fz" in quantities]

    # the weight (an argument or the file's attrs, else the median summed reference Fz of the selected rows)
    infer = weight is None and attrs.get("weight") is None and bool(fz)
    if not infer:
        weight_f, wsource = _weight(head, weight, reference, contacts, quantities, np.ones(0, bool), None)
    if by_phase and "phase" not in names:
        raise LogError("by_phase=True needs a 'phase' column", column="phase")

    def block_mask(meta: pd.DataFrame, a: int, b: int) -> np.ndarray:
        if mask_all is not None:
            return mask_all[a:b]
        if mask_fn is None:
            return np.ones(b - a, dtype=bool)
        m = np.asarray(mask_fn(meta))
        if m.ndim != 1 or m.shape[0] != b - a:
            raise LogError(f"rows mask has shape {m.shape} for a block of {b - a} rows", column="rows")
        if m.dtype != bool:
            raise TypeError(f"rows must be a boolean mask, got dtype {m.dtype}")
        return m

    def meta_frame(table: Any) -> pd.DataFrame:
        if not meta_cols:
            return pd.DataFrame(index=pd.RangeIndex(table.num_rows))
        df = table.select([source[c] for c in meta_cols]).to_pandas()
        df.columns = meta_cols
        if "time" in df.columns:
            df["time"] = _floats(table, source["time"], factor.get("time", 1.0))
        return df

    # the reference filter: the rate from the whole time column, windows with a halo
    if band:  # scipy (castigliano.signals) is imported only to filter: 1 s of the 5 s budget
        from castigliano.chunked import TRANSIENT_DECAY, plan_windows
        from castigliano.signals import lowpass

        if "time" not in names:
            raise LogError("reference_cutoff_hz needs a 'time' column for the sample rate", column="time")
        t_all = _floats(pq.read_table(p, columns=[source["time"]]), source["time"], factor.get("time", 1.0))
        steps = np.diff(t_all)
        if t_all.size < 2 or not np.all(steps > 0):
            raise LogError("reference_cutoff_hz needs increasing times", column="time")
        rate = 1.0 / float(np.median(steps))
        del steps
        cutoff = reference_cutoff_hz
        if isinstance(cutoff, bool) or not (isinstance(cutoff, int | float) and 0 < cutoff < rate / 2):
            raise InputError(f"must be in (0, {rate / 2:g}) Hz, got {cutoff!r}", parameter="reference_cutoff_hz")
        cutoff = float(cutoff)
        # lowpass(): order 2 forward and backward, odd padding over 3 rate / cutoff rows; its edge
        # transient decays as exp(-2 pi f_c sin(pi / 4) t) (castigliano.chunked.halo_rows)
        padlen = math.ceil(3.0 * rate / cutoff)
        decay_s = math.log(1.0 / TRANSIENT_DECAY) / (2 * math.pi * cutoff * math.sin(math.pi / 4))
        halo = math.ceil(decay_s * rate) + padlen
        windows = plan_windows(n_total, max(block_rows, 2 * halo), halo)
    else:
        windows = [_Window(a, a, min(a + block_rows, n_total), min(a + block_rows, n_total))
                   for a in range(0, n_total, block_rows)]  # fmt: skip

    # a first pass when the weight is inferred (the median) or the reference filtered (the values
    # that bridge a NaN run across a window's edge, as np.interp over the whole table does)
    first_pass = infer or band
    mask_saved: np.ndarray | None = None
    if first_pass:
        cols1 = list(dict.fromkeys([*meta_cols, *(fz if infer else []), *(ref_cols if band else [])]))
        mask_saved = np.empty(n_total, dtype=bool)
        totals_fz: list[np.ndarray] = []
        if band:
            starts = np.array([w.start for w in windows])
            stops = np.array([w.stop for w in windows])
            finite = dict.fromkeys(ref_cols, 0)
            prev = {c: np.full(len(windows), -1) for c in ref_cols}
            prev_x = {c: np.full(len(windows), np.nan) for c in ref_cols}
            nxt = {c: np.full(len(windows), -1) for c in ref_cols}
            nxt_x = {c: np.full(len(windows), np.nan) for c in ref_cols}
            last = {c: (-1, np.nan) for c in ref_cols}
        reader = _column_windows(pf, [source[c] for c in cols1], block_rows)
        for a in range(0, n_total, block_rows):
            b = min(a + block_rows, n_total)
            tb = reader.read(a, b)
            mk = block_mask(meta_frame(tb), a, b)
            mask_saved[a:b] = mk
            if infer:
                tot = np.sum([_floats(tb, source[f], factor.get(f, 1.0)) for f in fz], axis=0)[mk]
                totals_fz.append(tot[np.isfinite(tot)])
            if band:
                for c in ref_cols:
                    x = _floats(tb, source[c], factor.get(c, 1.0))
                    fin = np.flatnonzero(np.isfinite(x))
                    finite[c] += fin.size
                    sel = np.flatnonzero((starts > a) & (starts <= b))  # the last finite row before each start
                    if sel.size:
                        j = np.searchsorted(fin + a, starts[sel]) - 1
                        here = j >= 0
                        prev[c][sel[here]] = fin[j[here]] + a
                        prev_x[c][sel[here]] = x[fin[j[here]]]
                        prev[c][sel[~here]] = last[c][0]
                        prev_x[c][sel[~here]] = last[c][1]
                    if fin.size:
                        last[c] = (int(fin[-1] + a), float(x[fin[-1]]))
                        # the first finite row at or after each stop
                        pend = np.flatnonzero((nxt[c] < 0) & (stops < b) & (stops < n_total))
                        if pend.size:
                            j = np.searchsorted(fin + a, stops[pend])
                            here = j < fin.size
                            nxt[c][pend[here]] = fin[j[here]] + a
                            nxt_x[c][pend[here]] = x[fin[j[here]]]
        del reader
        if infer:
            total = np.concatenate(totals_fz) if totals_fz else np.empty(0)
            del totals_fz
            weight_f = float(np.median(total)) if total.size else float("nan")
            wsource = "median summed reference Fz"
            if not (math.isfinite(weight_f) and weight_f > 0):
                raise LogError(f"cannot infer the body weight: median summed reference Fz is {weight_f}; pass weight=",
                               column=fz[0])  # fmt: skip
            del total
    split = len(contacts) >= 2 and len(fz) == len(contacts) and math.isfinite(weight_f)
    split_q = [q for q in quantities if _kind(q) in ("wrench", "torque")] if split else []

    # the main pass: running sums per (group, method, quantity)
    Q = len(all_q)
    cols_m = {m: np.array([col_of[q] for q in est_parts[m]], dtype=np.int64) for m in methods}
    split_cols = {m: np.array([col_of[q] for q in split_q if q in est_parts[m]], dtype=np.int64) for m in methods}
    acc = {m: _new_acc(1, Q) for m in methods}
    acc_split = {m: _new_acc(1, Q) for m in methods}
    group_ids: dict[str, int] = {}
    group_rows = np.zeros(1, dtype=np.int64)
    n_rows = split_rows = 0
    reader = _column_windows(pf, [source[c] for c in dict.fromkeys([*meta_cols, *ref_cols, *est_cols])], block_rows)
    for wi, w in enumerate(windows):
        tw = reader.read(w.start, w.stop)
        lo, hi = w.keep_start - w.start, w.keep_stop - w.start
        tk = tw.slice(lo, hi - lo)
        k = hi - lo
        meta = meta_frame(tk)
        if mask_saved is not None:
            mk = mask_saved[w.keep_start : w.keep_stop]
        else:
            mk = block_mask(meta, w.keep_start, w.keep_stop)
        n_rows += int(mk.sum())
        raw = {c: _floats(tw if band else tk, source[c], factor.get(c, 1.0)) for c in ref_cols}
        if band:
            t_w = t_all[w.start : w.stop]
            ref = {c: x[lo:hi] for c, x in raw.items() if finite[c] < 2}  # too few values: not filtered
            todo = [c for c in ref_cols if finite[c] >= 2]
            if todo:
                filled = np.empty((len(t_w), len(todo)))
                for i, c in enumerate(todo):
                    fine = np.isfinite(raw[c])
                    tt, xx = t_w[fine], raw[c][fine]
                    if prev[c][wi] >= 0:
                        tt, xx = np.concatenate([[t_all[prev[c][wi]]], tt]), np.concatenate([[prev_x[c][wi]], xx])
                    if nxt[c][wi] >= 0:
                        tt, xx = np.concatenate([tt, [t_all[nxt[c][wi]]]]), np.concatenate([xx, [nxt_x[c][wi]]])
                    filled[:, i] = np.interp(t_w, tt, xx)
                low = lowpass(filled, rate, cutoff)  # every column at once (filtered along the rows)
                for i, c in enumerate(todo):
                    ref[c] = np.where(np.isfinite(raw[c][lo:hi]), low[lo:hi, i], np.nan)
            raw = {c: x[lo:hi] for c, x in raw.items()}
        else:
            ref = raw
        R = np.empty((Q, k))
        for q, i in col_of.items():
            names_q = parts(reference, q)
            R[i] = np.sum([ref[c] for c in names_q], axis=0) if q.startswith("total.") else ref[names_q[0]]
        # groups: the phases in order of appearance among the selected rows
        if by_phase:
            # the labels of validate() (missing: "(none)"), converted once per distinct raw value
            codes, uniq = pd.factorize(meta["phase"], use_na_sentinel=False)
            u = pd.Series(uniq, dtype=object)
            labels = u.where(u.notna(), "(none)").astype(str).to_numpy()
            for c in pd.unique(codes[mk]):  # in order of appearance among the selected rows
                group_ids.setdefault(labels[c], len(group_ids))
            gidx = np.array([group_ids.get(lab, -1) for lab in labels], dtype=np.int64)[codes]
            gidx[~mk] = -1
            n_groups = max(len(group_ids), 1)
        else:
            gidx = np.where(mk, 0, -1).astype(np.int64)
            n_groups = 1
        if group_rows.size < n_groups:
            group_rows = np.concatenate([group_rows, np.zeros(n_groups - group_rows.size, np.int64)])
        counts = np.bincount(gidx[gidx >= 0], minlength=n_groups)
        group_rows += counts
        present = np.flatnonzero(counts).astype(np.int64)
        gsplit, split_rows_block = None, 0
        if split:
            loaded = np.all([raw[f] > LOADED_FRACTION * weight_f for f in fz], axis=0)
            gsplit = np.where(mk & loaded, 0, -1).astype(np.int64)
            split_rows_block = int((gsplit == 0).sum())
            split_rows += split_rows_block
        for m in methods:
            E = np.full((Q, k), np.nan)
            for q, cs in est_parts[m].items():
                vals = [_floats(tk, source[c], factor.get(c, 1.0)) for c in cs]
                E[col_of[q]] = np.sum(vals, axis=0) if q.startswith("total.") else vals[0]
            okm = _ok(meta, m)
            acc[m] = _grow(acc[m], n_groups)
            _accumulate(R, E, cols_m[m], np.where(okm, gidx, -1), present, acc[m])
            if gsplit is not None and split_rows_block:
                _accumulate(R, E, split_cols[m], np.where(okm, gsplit, -1), _ONE_GROUP, acc_split[m])
    del reader

    def records_of(
        accs: Mapping[str, np.ndarray], groups: list[tuple[str | None, int, int]], qs: list[str]
    ) -> pd.DataFrame:
        records: list[dict[str, Any]] = []
        for phase, g, count in groups:
            for m in methods:
                for q in qs:
                    if q not in est_parts[m]:
                        continue
                    rec: dict[str, Any] = {} if phase is None else {"phase": phase}
                    rec.update(method=m, quantity=q, unit=_unit(q, unit_map))
                    rec.update(_finish(accs[m][g, col_of[q]]))
                    rec["n_excluded"] = count - rec["n"]
                    rec["rmse_pct_bw"] = (
                        100.0 * rec["rmse"] / weight_f if _is_force(q) and math.isfinite(weight_f) else float("nan")
                    )
                    records.append(rec)
        return _records_table(records, grouped=bool(groups) and groups[0][0] is not None)

    if by_phase:
        groups = [(lab, g, int(group_rows[g])) for lab, g in group_ids.items()]
    else:
        groups = [(None, 0, int(group_rows[0]))]
    table = records_of(acc, groups, all_q)
    split_table = records_of(acc_split, [(None, 0, split_rows)], split_q) if split else None
    return Validation(
        table=table,
        reference=reference,
        methods=tuple(methods),
        weight=weight_f,
        weight_source=wsource,
        by_phase=by_phase,
        n_rows=n_rows,
        split_table=split_table,
        split_rows=split_rows if split else 0,
    )


def _records_table(records: list[dict[str, Any]], *, grouped: bool) -> pd.DataFrame:
    cols = (["phase"] if grouped else []) + ["method", "quantity", "unit"]
    t = pd.DataFrame.from_records(records, columns=[*cols, *METRIC_COLUMNS])
    t["n"] = t["n"].astype("int64")
    t["n_excluded"] = t["n_excluded"].astype("int64")
    return t


# ---- metrics -----------------------------------------------------------------------------
def _metrics(est: np.ndarray, ref: np.ndarray) -> dict[str, Any]:
    n = int(est.size)
    nan = float("nan")
    if n == 0:
        return dict(n=0, rmse=nan, rmse_pct_peak=nan, max_abs_error=nan, bias=nan, correlation=nan)
    e = est - ref
    emax = float(np.max(np.abs(e)))
    rmse = emax * float(np.sqrt(np.mean((e / emax) ** 2))) if emax > 0 else 0.0  # scaled: no underflow
    peak = float(np.max(np.abs(ref)))
    corr = nan
    if n >= 2 and not _constant(ref) and not _constant(est):
        rc = ref - ref.mean()
        ec = est - est.mean()
        rc, ec = rc / np.max(np.abs(rc)), ec / np.max(np.abs(ec))  # no under/overflow in the products
        den = math.sqrt(float(rc @ rc) * float(ec @ ec))
        if den > 0 and math.isfinite(den):
            corr = float(np.clip((rc @ ec) / den, -1.0, 1.0))
    return dict(
        n=n,
        rmse=rmse,
        rmse_pct_peak=100.0 * rmse / peak if peak > 0 else nan,
        max_abs_error=emax,
        bias=float(np.mean(e)),
        correlation=corr,
    )


def _constant(x: np.ndarray) -> bool:
    """Constant up to round-off (a sum of complementary shares, e.g. total Fz of a simulator)."""
    return bool(np.ptp(x) <= 1e-12 * np.max(np.abs(x)))


def _worst(t: pd.DataFrame, metric: str, name: str) -> dict[str, Any]:
    vals = t[metric].to_numpy(dtype=float)
    if vals.size == 0 or not np.isfinite(vals).any():
        return {f"worst_{name}_{metric}": float("nan"), f"worst_{name}_quantity": None}
    i = int(np.nanargmax(vals))
    return {f"worst_{name}_{metric}": float(vals[i]), f"worst_{name}_quantity": str(t["quantity"].iloc[i])}


# ---- column conventions ------------------------------------------------------------------
def _kind(q: str) -> str:
    """``wrench`` (per-contact wrench component), ``total``, ``cop``, ``torque``, ``deflection`` or ``other``."""
    head, _, rest = q.partition(".")
    if head == "tau":
        return "torque"
    if head == "defl":
        return "deflection"
    if head == "total":
        return "total"
    if rest in _WRENCH:
        return "wrench"
    if rest in _COP:
        return "cop"
    return "other"


def _is_force(q: str) -> bool:
    return _kind(q) in ("wrench", "total") and q.rpartition(".")[2].startswith("F")


def _unit(q: str, overrides: Mapping[str, str]) -> str:
    if q in overrides:
        return overrides[q]
    kind = _kind(q)
    comp = q.rpartition(".")[2]
    if kind in ("wrench", "total"):
        return "N" if comp.startswith("F") else "N m"
    if kind == "cop":
        return "m"
    slide = bool(_SLIDE.search(comp))
    if kind == "torque":
        return "N" if slide else "N m"
    if kind == "deflection":
        return "m" if slide else "rad"
    return ""


def _ordered(quantities: Sequence[str]) -> list[str]:
    """Per-contact components first (contacts in order of appearance, components in schema order),
    then spring loads, deflections and the rest in order of appearance."""
    contacts = _contacts(quantities)
    comps = (*_WRENCH, *_COP)
    rank = {"wrench": 0, "cop": 0, "total": 1, "torque": 2, "deflection": 3, "other": 4}

    def key(iq: tuple[int, str]) -> tuple[int, int, int, int]:
        i, q = iq
        kind = _kind(q)
        if kind in ("wrench", "cop"):
            c, _, comp = q.partition(".")
            return (0, contacts.index(c) if c in contacts else len(contacts), comps.index(comp), i)
        return (rank[kind], 0, 0, i)

    return [q for _, q in sorted(enumerate(quantities), key=key)]


def _contacts(quantities: Sequence[str]) -> list[str]:
    return list(dict.fromkeys(q.partition(".")[0] for q in quantities if _kind(q) == "wrench"))


def _totals(quantities: Sequence[str], contacts: Sequence[str], methods: Sequence[str], df: pd.DataFrame) -> list[str]:
    """``total.F*``: the summed contact forces (fixed by the base equations, not by the split)."""
    if len(contacts) < 2:
        return []
    out = []
    for comp in ("Fx", "Fy", "Fz"):
        if all(f"{c}.{comp}" in quantities for c in contacts) and any(
            all(f"{m}.{c}.{comp}" in df.columns for c in contacts) for m in methods
        ):
            out.append(f"total.{comp}")
    return out


def _prefixes(df: pd.DataFrame) -> str:
    ps = dict.fromkeys(str(c).partition(".")[0] + ".*" if "." in str(c) else str(c) for c in df.columns)
    return ", ".join(ps) or "(no columns)"


def _detect_methods(df: pd.DataFrame, reference: str, ref_q: Sequence[str]) -> list[str]:
    cols = [c for c in df.columns if isinstance(c, str) and "." in c]
    heads = [c.partition(".")[0] for c in cols]
    cand = [h for h in dict.fromkeys(heads) if h != reference and h not in _NOT_METHODS]
    flagged = [h for h in cand if f"{h}.ok" in df.columns or f"{h}.status" in df.columns]
    pool = flagged or cand
    return [h for h in pool if any(f"{h}.{q}" in df.columns for q in ref_q)]


def _as_frame(estimates: pd.DataFrame | Mapping[str, Any]) -> pd.DataFrame:
    if isinstance(estimates, pd.DataFrame):
        return estimates
    if not isinstance(estimates, Mapping):
        raise TypeError(f"estimates must be a DataFrame or a mapping of columns, got {type(estimates).__name__}")
    lengths = {k: len(np.asarray(v)) for k, v in estimates.items()}
    if lengths:
        n0 = next(iter(lengths.values()))
        for k, n in lengths.items():
            if n != n0:
                first = next(iter(lengths))
                raise LogError(f"column has {n} rows, column {first!r} has {n0}", column=str(k))
    return pd.DataFrame({k: np.asarray(v) for k, v in estimates.items()})


def _row_mask(rows: Any, n: int) -> np.ndarray:
    if rows is None:
        return np.ones(n, dtype=bool)
    mask = np.asarray(rows)
    if mask.ndim != 1 or mask.shape[0] != n:
        raise LogError(f"rows mask has shape {mask.shape}, the table has {n} rows", column="rows")
    if mask.dtype != bool:
        raise TypeError(f"rows must be a boolean mask, got dtype {mask.dtype}")
    return mask.copy()


def _numeric(df: pd.DataFrame, name: str) -> np.ndarray:
    try:
        return pd.to_numeric(df[name], errors="raise").to_numpy(dtype=float, na_value=np.nan)
    except (ValueError, TypeError) as exc:
        raise LogError(f"column is not numeric ({exc})", column=name) from exc


def _ok(df: pd.DataFrame, m: str) -> np.ndarray:
    name = f"{m}.ok"
    if name in df.columns:
        s = df[name]
        if pd.api.types.is_bool_dtype(s.dtype):
            return s.fillna(False).to_numpy(dtype=bool)
        if pd.api.types.is_numeric_dtype(s.dtype):
            v = s.to_numpy(dtype=float, na_value=np.nan)
            return np.isfinite(v) & (v != 0)
        return s.astype(str).str.strip().str.lower().isin(["true", "1", "1.0", "yes"]).to_numpy(dtype=bool)
    name = f"{m}.status"
    if name in df.columns:
        from castigliano.results import Status

        v = _numeric(df, name)
        good = np.isfinite(v)
        flags = np.where(good, v, 0).astype(np.int64)
        return good & ((flags & int(Status.failures())) == 0)
    return np.ones(len(df), dtype=bool)


def _weight(
    df: pd.DataFrame,
    weight: float | None,
    reference: str,
    contacts: Sequence[str],
    quantities: Sequence[str],
    mask: np.ndarray,
    col: Any,
) -> tuple[float, str]:
    if weight is not None:
        w, source = float(weight), "argument"
    elif df.attrs.get("weight") is not None:
        w, source = float(df.attrs["weight"]), "attrs"
    else:
        fz = [f"{reference}.{c}.Fz" for c in contacts if f"{c}.Fz" in quantities]
        if not fz:
            return float("nan"), "none"
        total = np.sum([col(f) for f in fz], axis=0)[mask]
        total = total[np.isfinite(total)]
        w = float(np.median(total)) if total.size else float("nan")
        source = "median summed reference Fz"
        if not (math.isfinite(w) and w > 0):
            raise LogError(
                f"cannot infer the body weight: median summed reference Fz is {w}; pass weight=",
                column=fz[0],
            )
        return w, source
    if not (math.isfinite(w) and w > 0):
        raise ValueError(f"weight must be a positive number of newtons, got {w}")
    return w, source


# ---- text table --------------------------------------------------------------------------
_HEADERS = {
    "phase": "phase",
    "run": "run",
    "method": "method",
    "quantity": "quantity",
    "unit": "unit",
    "n": "n",
    "n_excluded": "excl.",
    "rmse": "RMSE",
    "rmse_pct_bw": "%BW",
    "rmse_pct_peak": "%peak",
    "max_abs_error": "max|err|",
    "bias": "bias",
    "correlation": "r",
}
_TEXT_COLS = ("run", "phase", "method", "quantity", "unit")


def table_cells(table: pd.DataFrame, digits: int = 4) -> tuple[list[str], list[list[str]], list[bool]]:
    """Headers, formatted cells and a right-align flag per column of a metrics table."""
    cols = [c for c in table.columns]
    headers = [_HEADERS.get(c, c) for c in cols]
    right = [c not in _TEXT_COLS for c in cols]
    rows = []
    for rec in table.itertuples(index=False):
        cells = []
        for c, v in zip(cols, rec):
            if c == "correlation":
                cells.append(f"{v:.3f}" if isinstance(v, float) and math.isfinite(v) else "-")
            else:
                cells.append(format_value(v, digits))
        rows.append(cells)
    return headers, rows, right


def _text_table(table: pd.DataFrame, digits: int = 4) -> str:
    headers, rows, right = table_cells(table, digits)
    widths = [max([len(h)] + [len(r[i]) for r in rows]) for i, h in enumerate(headers)]

    def line(cells: Sequence[str]) -> str:
        return "| " + " | ".join(c.rjust(w) if r else c.ljust(w) for c, w, r in zip(cells, widths, right)) + " |"

    rule = "|" + "|".join(("-" * (w + 1) + ":") if r else (":" + "-" * (w + 1)) for w, r in zip(widths, right)) + "|"
    return "\n".join([line(headers), rule, *(line(r) for r in rows)])
