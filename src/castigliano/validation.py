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

__all__ = ["METRIC_COLUMNS", "Validation", "format_value", "validate"]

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
_NOT_METHODS = frozenset({"time", "phase", "meas", "true", "q", "qd", "qdd", "motor", "base", "contact"})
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
    estimates: pd.DataFrame | Mapping[str, Any],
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

    Raises:
        LogError: no reference columns, no method columns, nothing in common, a mask or column
            of the wrong length, a non-numeric column.
    """
    df = _as_frame(estimates)
    n_total = len(df)
    mask = _row_mask(rows, n_total)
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
        cols = (["phase"] if groups and groups[0][0] is not None else []) + ["method", "quantity", "unit"]
        t = pd.DataFrame.from_records(records, columns=[*cols, *METRIC_COLUMNS])
        t["n"] = t["n"].astype("int64")
        t["n_excluded"] = t["n_excluded"].astype("int64")
        return t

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
