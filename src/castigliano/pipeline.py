"""The main job, log to estimates: log → signals → dynamics terms → estimators → estimate table.

The estimate table follows ``docs/log-format.md``: one row per input row, in input order; the
input's ``time``, ``phase``, ``meas.*`` and ``true.*`` columns are copied, then per method ``m``
the wrench components ``m.<contact>.<comp>``, centres of pressure ``m.<contact>.cop_x``, spring
loads ``m.tau.<joint>``, deflections ``m.defl.<joint>``, ``m.energy``, ``m.status`` and ``m.ok``.
Rows that cannot be estimated (flagged invalid by the signal stage) keep their place with NaN
values and the ``BAD_INPUT`` status.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd

from castigliano.errors import InputError, LogError
from castigliano.estimators import FusedEstimator, make_estimator
from castigliano.model import RobotModel
from castigliano.odometry import OdometryReport, deflection_consistent_signals, odometry_applies
from castigliano.results import Estimate, Status
from castigliano.signals import SignalOptions, Signals, prepare

METHODS = ("energy", "pinv")
#: contact-flag policies of :func:`estimate_log` (docs/contact-modes.md)
CONTACT_POLICIES = ("trust", "check", "detect")
COPIED_PREFIXES = ("meas.", "true.")
COPIED_COLUMNS = ("time", "phase")
#: the configuration the estimators used, one column per coordinate (docs/log-format.md, Estimate columns)
STATE_PREFIX = "state."
#: [s] the fused estimator's base rows are looser this close to a contact change (docs/design.md (F7))
IMPACT_WINDOW_S = 0.1
#: [s] the deflection fixed point's solve runs in warm-started chains that begin (cold) at the log rows
#: passing a multiple of this many seconds of samples: a pass solves on all cores, and a row of a long
#: log gets the same chain, hence the same answer, in any window of it (docs/long-logs.md)
CHAIN_S = 1.0


@dataclass
class EstimateRun:
    """Result of :func:`estimate_log`: the estimate table, the signals it came from, how the
    odometry fixed point converged (``None`` when it did not run) and notes."""

    table: pd.DataFrame
    signals: Signals
    methods: tuple[str, ...]
    notes: list[str] = field(default_factory=list)
    odometry: OdometryReport | None = None
    modes: Any = None  #: the :class:`castigliano.modes.ContactModes` of the check/detect policies

    def summary(self) -> str:
        """Rows ok per method, with the rows carrying each flag (errors first, then warnings)."""
        lines = [f"{len(self.table)} rows, methods: {', '.join(self.methods)}"]
        errors = int(Status.failures())
        for m in self.methods:
            ok = self.table[f"{m}.ok"].to_numpy()
            status = self.table[f"{m}.status"].to_numpy().astype(np.int64)
            counts = {f: int(((status & int(f)) != 0).sum()) for f in Status if f.name}
            err = [f"{f.name} {n}" for f, n in counts.items() if n and int(f) & errors]
            warn = [f"{f.name} {n}" for f, n in counts.items() if n and f in _WARNINGS]
            extra = (f"; errors: {', '.join(err)}" if err else "") + (f"; warnings: {', '.join(warn)}" if warn else "")
            lines.append(f"  {m}: {int(ok.sum())} rows ok, {int((~ok).sum())} not ok{extra}")
        lines += [f"  note: {n}" for n in self.notes]
        return "\n".join(lines)


#: flags worth counting that do not make a row fail (docs/design.md §3)
_WARNINGS = (Status.COP_OUTSIDE_SOLE, Status.MEASUREMENT_MISMATCH, Status.RANK_DEFICIENT)


def method_options(method: str, options: Mapping[str, Any] | None) -> dict[str, Any]:
    """The estimator options (``estimate_log(estimator_options=)``, shared by all methods) that
    ``method``'s estimator takes (e.g. ``prestress_sigma`` goes to ``fused`` only)."""
    from castigliano.estimators.base import estimator_option_names

    known = estimator_option_names(method)
    return {k: v for k, v in (options or {}).items() if k in known}


def check_options(methods: Sequence[str], options: Mapping[str, Any] | None) -> None:
    """An option that none of ``methods`` takes is refused (:class:`InputError` naming it)."""
    from castigliano.estimators.base import estimator_option_names

    taken = set().union(*(estimator_option_names(m) for m in methods)) if methods else set()
    for k in options or {}:
        if k not in taken:
            raise InputError(
                f"no estimator of {', '.join(methods)} takes the option {k!r} ({', '.join(sorted(taken))})",
                parameter=k,
            )


def parse_methods(methods: str | Sequence[str]) -> tuple[str, ...]:
    """``"energy"`` (exact geometry), ``"energy_linear"``, ``"energy_exact"`` (= energy, under its
    old name), ``"pinv"``, ``"nlp"``, ``"all"`` (= energy, pinv) or a comma-separated list /
    sequence of those."""
    from castigliano.estimators.base import METHOD_NAMES

    items = [m.strip() for m in methods.split(",")] if isinstance(methods, str) else [str(m) for m in methods]
    out: list[str] = []
    for m in items:
        for name in METHODS if m == "all" else (m,):
            if name not in METHOD_NAMES:
                raise InputError(f"unknown method {name!r}; use {', '.join(METHOD_NAMES)} or all", parameter="method")
            if name not in out:
                out.append(name)
    if not out:
        raise InputError("no method given", parameter="method")
    return tuple(out)


def chain_starts(rows: np.ndarray, rate: float, first_row: int = 0) -> np.ndarray:
    """Where the solve's chains begin among ``rows`` (increasing rows of a window that starts at the
    log's row ``first_row``): positions of the first row and of every row that passes a multiple of
    :data:`CHAIN_S` of samples (``round(CHAIN_S * rate)`` rows; ``Estimator.estimate_batch(chains=)``)."""
    n = max(1, round(CHAIN_S * rate)) if np.isfinite(rate) and rate > 0 else max(1, len(rows))
    block = (np.asarray(rows, dtype=np.int64) + int(first_row)) // n
    return np.flatnonzero(np.concatenate([[True], block[1:] != block[:-1]])) if block.size else block


def estimate_table(
    model: RobotModel,
    signals: Signals,
    methods: Sequence[str] = METHODS,
    *,
    source: pd.DataFrame | None = None,
    estimator_options: Mapping[str, Any] | None = None,
    progress: Callable[[str, int], None] | None = None,
    estimates: Mapping[str, Estimate] | None = None,
    columns: Mapping[str, Mapping[str, np.ndarray]] | None = None,
    first_row: int = 0,
) -> pd.DataFrame:
    """Estimate every valid row of ``signals`` with each method and lay the results out as columns.

    ``estimates``: results already made on these signals' estimable rows (e.g. the odometry fixed
    point's last pass), used instead of estimating that method again; ``columns``: a method's columns
    already laid out (:func:`method_columns`, the chunked pipeline's stored last pass).
    Every method that supports it (``Estimator.supports_chains``: all but ``fused``) is solved in
    warm-start chains aligned on the log's rows, on all cores, as the deflection fixed point's passes
    are (:func:`chain_starts`; the window's first row is the log's row ``first_row``): a row's answer
    is the same in the whole log and in any block of the chunked pipeline."""
    S = signals.time.shape[0]
    cols: dict[str, Any] = {"time": signals.time, "signal_flags": np.asarray(signals.flags, dtype=np.int64)}
    if source is not None:
        for c in source.columns:
            if c in COPIED_COLUMNS[1:] or c.startswith(COPIED_PREFIXES):
                cols[c] = source[c].to_numpy()
    cols.update(state_columns(model, signals.Q))
    idx = np.flatnonzero(estimable_rows(signals))
    point: np.ndarray | None = None  # contact points in the world [m], from the kinematics
    for m in methods:
        laid = (columns or {}).get(m)
        if laid is not None:
            cols.update({c: v for c, v in laid.items() if c != POINT_COLUMN})
            if point is None and POINT_COLUMN in laid:
                point = np.asarray(laid[POINT_COLUMN], dtype=float).reshape(S, len(model.contacts), 3)
            continue
        res: Estimate | None = (estimates or {}).get(m)
        options = method_options(m, estimator_options)
        if m == "fused":  # (F7) the impact window is 0.1 s of this log's samples
            options.setdefault("impact_window", max(1.0, round(IMPACT_WINDOW_S * signals.rate)))
        est = make_estimator(m, model, **options) if res is None else None
        if est is not None and idx.size:
            cb = (lambda n, m=m: progress(m, n)) if progress else None
            extra: dict[str, Any] = {}
            if isinstance(est, FusedEstimator) and signals.full_band_deflection is not None:
                # the split from the deflections at full bandwidth (docs/design.md (F7): with the
                # base rows soft, the SEAs are the faster and more precise sensor)
                extra["measured_deflection"] = signals.full_band_deflection[idx]
                extra["measured_deflection_rate"] = signals.full_band_deflection_rate[idx]
            if est.supports_chains:
                extra["chains"] = chain_starts(idx, signals.rate, first_row)
            res = est.estimate_batch(
                signals.Q[idx], signals.QD[idx], signals.QDD[idx], contacts=signals.contacts[idx], progress=cb, **extra
            )
        cols.update(method_columns(model, m, res, idx, S, signals.quasi_static))
        if res is not None and point is None:
            point = np.full((S, len(model.contacts), 3), np.nan)
            point[idx] = res.contact_point
    if source is not None and point is not None:
        cols.update(reference_cops(model, source, point))
    if point is not None:
        cols.update(contact_point_columns(model, point))
    return pd.DataFrame(cols)


def contact_point_columns(model: RobotModel, point: np.ndarray) -> dict[str, np.ndarray]:
    """``point.<contact>.x``, ``.z`` (and ``.y`` spatial) [m]: each contact point in the world, from
    the kinematics (the point the wrenches are expressed at; NaN in rows not estimated), so that a
    wrench measured elsewhere (a lab force plate, :mod:`castigliano.c3d`) can be moved to it."""
    axes = ("x", "y", "z") if model.base == "spatial" else ("x", "z")
    return {
        f"point.{c}.{a}": point[:, k, "xyz".index(a)].copy()
        for k, c in enumerate(model.contact_names)
        for a in axes
    }


def state_names(model: RobotModel) -> tuple[str, ...]:
    """The ``state.*`` columns of ``model``: the base pose (planar ``state.base.x, z, pitch``; spatial
    ``state.base.x, y, z, qx, qy, qz, qw``) then ``state.q.<joint>`` of every joint, pelvis slides included."""
    from castigliano.io import SPATIAL_POSE

    base = ("base.x", "base.z", "base.pitch") if model.base == "planar" else SPATIAL_POSE
    return (*(STATE_PREFIX + b for b in base), *(f"{STATE_PREFIX}q.{j}" for j in model.joint_names))


def state_columns(model: RobotModel, Q: np.ndarray) -> dict[str, np.ndarray]:
    """The configurations ``Q (S, nq)`` the estimators used as ``state.*`` columns [m, rad]
    (:func:`state_names`; an unbounded revolute joint's ``(cos, sin)`` as its angle ``atan2(sin, cos)``)."""
    nq_root = model.pin.joints[1].nq
    names = state_names(model)
    out = {names[i]: Q[:, i].copy() for i in range(nq_root)}
    for i in range(len(model.joint_names)):
        jm = model.pin.joints[i + 2]
        a = Q[:, jm.idx_q]
        out[names[nq_root + i]] = np.arctan2(Q[:, jm.idx_q + 1], a) if jm.nq == 2 else a.copy()
    return out


def state_configurations(model: RobotModel, table: pd.DataFrame) -> np.ndarray:
    """``(S, nq)`` configurations from the ``state.*`` columns of an estimate table (the inverse of
    :func:`state_columns`). Raises :class:`LogError` naming the first missing column."""
    from castigliano.signals import configurations

    names = state_names(model)
    missing = [c for c in names if c not in table.columns]
    if missing:
        raise LogError(
            f"the estimate table has no {STATE_PREFIX}* configuration columns ({len(missing)} of {len(names)} "
            "missing); estimate the log again with this version, or give the input log",
            column=missing[0],
        )
    values = np.column_stack([pd.to_numeric(table[c], errors="coerce").to_numpy(dtype=float) for c in names])
    nq_root = model.pin.joints[1].nq
    return configurations(model, values[:, :nq_root], values[:, nq_root:])


def reference_cops(
    model: RobotModel, source: pd.DataFrame, point: np.ndarray, min_normal_force: float = 1.0
) -> dict[str, np.ndarray]:
    """Centres of pressure of the reference wrenches (``meas.*``, ``true.*``) on the horizontal
    plane through each contact point: ``x = x_p - My/Fz`` (``y = y_p + Mx/Fz`` spatial), NaN
    below ``min_normal_force`` [N]. ``point (S, k, 3)``: contact points from the kinematics."""
    out: dict[str, np.ndarray] = {}
    for ref in ("meas", "true"):
        for k, c in enumerate(model.contact_names):
            fz_col, my_col = f"{ref}.{c}.Fz", f"{ref}.{c}.My"
            if fz_col not in source.columns or my_col not in source.columns:
                continue
            fz = source[fz_col].to_numpy(dtype=float)
            loaded = np.isfinite(fz) & (fz > min_normal_force)
            safe = np.where(loaded, fz, 1.0)
            out[f"{ref}.{c}.cop_x"] = np.where(loaded, point[:, k, 0] - source[my_col].to_numpy(float) / safe, np.nan)
            mx_col = f"{ref}.{c}.Mx"
            if model.base == "spatial" and mx_col in source.columns:
                out[f"{ref}.{c}.cop_y"] = np.where(
                    loaded, point[:, k, 1] + source[mx_col].to_numpy(float) / safe, np.nan
                )
    return out


def estimable_rows(signals: Signals) -> np.ndarray:
    """Rows whose states are finite and not bridged over a NaN gap. Rows without contact are
    estimable: the estimators flag them ``NO_CONTACT`` (zero wrenches, torques = ``tau_dyn``)."""
    from castigliano.signals import RowFlag

    finite = np.isfinite(signals.Q).all(axis=1) & np.isfinite(signals.QD).all(axis=1)
    finite &= np.isfinite(signals.QDD).all(axis=1)
    filled = (np.asarray(signals.flags).astype(np.int64) & int(RowFlag.FILLED)) != 0
    return finite & ~filled


def scored_rows(table: pd.DataFrame) -> np.ndarray:
    """Rows an honest score uses (``castigliano validate``/``report``/``sensitivity`` and the main
    job): not the bench's ``settle`` phase, and not the ``EDGE`` rows within the zero-lag filters'
    edge zone at the ends of the log (their accelerations are unreliable)."""
    from castigliano.signals import RowFlag

    keep = np.ones(len(table), dtype=bool)
    if "phase" in table.columns:
        keep &= (table["phase"].astype(str) != "settle").to_numpy()
    if "signal_flags" in table.columns:
        keep &= (table["signal_flags"].to_numpy().astype(np.int64) & int(RowFlag.EDGE)) == 0
    return keep


#: in a quasi-static row (:attr:`Signals.quasi_static`) the contacts' total vertical force must be the
#: weight within this fraction, else WEIGHT_MISMATCH (an error): measured qd/qdd or IMU columns that
#: disagree with the positions (a unit, a bias), or a wrong mass
WEIGHT_TOLERANCE = 0.10


#: the key of :func:`method_columns`'s contact points ``(S, k * 3)`` [m] (with ``point=True``; not a table column)
POINT_COLUMN = "contact_point"


def method_columns(
    model: RobotModel,
    m: str,
    res: Estimate | None,
    idx: np.ndarray,
    S: int,
    quasi_static: np.ndarray | None = None,
    *,
    point: bool = False,
) -> dict[str, Any]:
    """The estimate table's columns of method ``m`` (``docs/log-format.md``) for ``S`` rows, of which
    ``res`` estimated rows ``idx`` (the others NaN, ``BAD_INPUT``); the weight check on the
    ``quasi_static`` rows. ``point``: also the contact points under :data:`POINT_COLUMN`."""
    def full(values: np.ndarray | None) -> np.ndarray:
        out = np.full(S, np.nan)
        if values is not None:
            out[idx] = values
        return out

    cols: dict[str, Any] = {}
    for k, c in enumerate(model.contact_names):
        for j, comp in enumerate(model.wrench_components):
            cols[f"{m}.{c}.{comp}"] = full(None if res is None else res.wrench[:, k, j])
        cols[f"{m}.{c}.cop_x"] = full(None if res is None else res.cop[:, k, 0])
        if model.base == "spatial":
            cols[f"{m}.{c}.cop_y"] = full(None if res is None else res.cop[:, k, 1])
    for e, name in enumerate(model.element_names):
        cols[f"{m}.tau.{name}"] = full(None if res is None else res.spring_load[:, e])
        if m != "pinv":
            cols[f"{m}.defl.{name}"] = full(None if res is None else res.deflection[:, e])
    if m != "pinv":
        cols[f"{m}.energy"] = full(None if res is None else res.energy)
    if m == "fused":  # the posterior standard deviations and the measurements' chi-square
        for k, c in enumerate(model.contact_names):
            for j, comp in enumerate(model.wrench_components):
                cols[f"{m}.{c}.{comp}_std"] = full(None if res is None else res.wrench_std[:, k, j])
        for e, name in enumerate(model.element_names):
            cols[f"{m}.tau_std.{name}"] = full(None if res is None else res.spring_load_std[:, e])
        cols[f"{m}.chi2"] = full(None if res is None else res.chi2)
        cols[f"{m}.chi2_dof"] = full(None if res is None else res.chi2_dof)
    status = np.full(S, int(Status.BAD_INPUT), dtype=np.int64)
    ok = np.zeros(S, dtype=bool)
    if res is not None:
        status[idx] = res.status
        ok[idx] = res.ok
        if quasi_static is not None and quasi_static.shape == (S,):  # the weight check (design.md §3)
            fz = sum(cols[f"{m}.{c}.Fz"] for c in model.contact_names)
            off = quasi_static & (np.abs(fz - model.weight) > WEIGHT_TOLERANCE * model.weight)
            off &= (status & int(Status.NO_CONTACT | Status.BAD_INPUT)) == 0
            status[off] |= int(Status.WEIGHT_MISMATCH)
            ok[off] = False
    cols[f"{m}.status"] = status
    cols[f"{m}.ok"] = ok
    if point:
        pts = np.full((S, len(model.contacts) * 3), np.nan)
        if res is not None:
            pts[idx] = res.contact_point.reshape(idx.size, -1)
        cols[POINT_COLUMN] = pts
    return cols


def estimate_log(
    log: pd.DataFrame,
    model: RobotModel,
    methods: str | Sequence[str] = METHODS,
    *,
    options: SignalOptions | None = None,
    estimator_options: Mapping[str, Any] | None = None,
    progress: Callable[[str, int], None] | None = None,
    odometry: bool = True,
    contacts: str = "check",
    mode_options: Any = None,
) -> EstimateRun:
    """The whole pipeline on a log table (validated against the model's schema first).

    ``odometry``: when the base is rebuilt from the stance feet, put the compliant joints without
    encoder at their estimated deflections (:func:`castigliano.odometry.deflection_consistent_signals`,
    driven by the first energy method asked for, else ``energy``); ``False``: at zero.

    ``contacts`` (docs/contact-modes.md): ``"trust"`` takes the ``contact.*`` flags as given (or the
    kinematic detection when the log has none); ``"check"`` (default) takes them and sets
    ``CONTACT_MISMATCH`` (an error: ``ok`` false) on the rows where they contradict the contact-mode
    evidence of :mod:`castigliano.modes`; ``"detect"`` ignores the flags and uses the most probable
    mode of the smoothed posterior (``check`` without flags does that too). Both add the columns
    ``contact.<c>.p`` and ``contact_mode``. ``mode_options``: a :class:`castigliano.modes.ModeOptions`.
    """
    from castigliano.io import validate_log

    meths = parse_methods(methods)
    check_options(meths, estimator_options)
    if contacts not in CONTACT_POLICIES:
        raise InputError(f"must be one of {', '.join(CONTACT_POLICIES)}, got {contacts!r}", parameter="contacts")
    opts = options or SignalOptions()
    info = validate_log(log, model, max_nan_gap=opts.max_nan_gap)
    policy_notes: list[str] = []
    cm = None
    if contacts == "check" and not info.has_contact_flags:
        contacts = "detect"
        policy_notes.append("contacts: the log has no contact flags: check runs as detect")
    if contacts == "detect":
        log, info, cm = _detect_contacts(log, model, opts, info, mode_options)
        policy_notes.append(f"contacts: detected from the evidence ({_mode_counts(cm)})")
    report: OdometryReport | None = None
    done: dict[str, Estimate] = {}
    if odometry and odometry_applies(model, info):
        driver = next((m for m in meths if m.startswith("energy")), "energy")
        cb = (lambda k, n: progress(f"odometry pass {k} ({driver})", n)) if progress else None
        sig, report, last = deflection_consistent_signals(
            log,
            model,
            make_estimator(driver, model, **method_options(driver, estimator_options)),
            opts,
            info,
            progress=cb,
        )
        if report.converged and last is not None and driver in meths:
            done[driver] = last  # made on the final signals: no second pass for the driver
    else:
        sig = prepare(log, model, opts, info=info)
    table, cm, more = finish_table(
        log,
        model,
        sig,
        meths,
        contacts,
        estimator_options=estimator_options,
        progress=progress,
        estimates=done,
        mode_options=mode_options,
        modes=cm,
    )
    notes = list(sig.notes) + policy_notes + more
    if report is not None and report.passes > 1:
        notes.append(str(report))
    n_bad = int((~estimable_rows(sig)).sum())
    if n_bad:
        notes.append(f"{n_bad} rows could not be estimated (bad input); they are kept with status BAD_INPUT")
    return EstimateRun(table=table, signals=sig, methods=meths, notes=notes, odometry=report, modes=cm)


def finish_table(
    log: pd.DataFrame,
    model: RobotModel,
    sig: Signals,
    meths: tuple[str, ...],
    contacts: str,
    *,
    estimator_options: Mapping[str, Any] | None = None,
    progress: Callable[[str, int], None] | None = None,
    estimates: Mapping[str, Estimate] | None = None,
    mode_options: Any = None,
    modes: Any = None,
    columns: Mapping[str, Mapping[str, np.ndarray]] | None = None,
    first_row: int = 0,
) -> tuple[pd.DataFrame, Any, list[str]]:
    """The estimate table of final signals: every method, then the contact policy's check and
    columns (``check``: :mod:`castigliano.modes` on these signals; ``detect``: ``modes`` already made).
    ``estimates``, ``columns``, ``first_row``: see :func:`estimate_table`.
    Returns the table, the contact modes (or ``None``) and notes."""
    table = estimate_table(model, sig, meths, source=log, estimator_options=estimator_options, progress=progress,
                           estimates=estimates, columns=columns, first_row=first_row)  # fmt: skip
    table.attrs["weight"] = model.weight
    table.attrs["model"] = model.name
    notes: list[str] = []
    cm = modes
    if contacts == "check":
        from castigliano import modes as _modes

        mo = mode_options or _modes.ModeOptions()
        defl = _modes.log_deflections(log, model, sig.rate, mo.deflection_cutoff_hz)
        cm = _modes.contact_modes(model, sig.Q, sig.QD, sig.QDD, sig.rate, defl, mo)
        bad, _ = _modes.contact_flag_check(cm, sig.contacts, mo.mismatch_threshold)
        for m in meths:
            mismatch = np.where(bad, int(Status.CONTACT_MISMATCH), 0)
            table[f"{m}.status"] = table[f"{m}.status"].to_numpy() | mismatch
            table[f"{m}.ok"] = table[f"{m}.ok"].to_numpy() & ~bad
        if bad.any():
            notes.append(
                f"contacts: the flags contradict the evidence in {int(bad.sum())} rows "
                f"(first: row {int(np.argmax(bad))}); they are flagged CONTACT_MISMATCH"
            )
    if cm is not None:
        for k, c in enumerate(model.contact_names):
            table[f"contact.{c}.p"] = cm.contact_probability[:, k]
        from castigliano.modes import mode_labels

        table["contact_mode"] = mode_labels(model, sig.contacts)
    return table, cm, notes


@dataclass(frozen=True)
class FileResult:
    """What :func:`estimate_file` did with one log file."""

    log: str  #: the input path
    output: str  #: the estimate table written
    rows: int
    methods: tuple[str, ...]
    rows_ok: dict[str, int]  #: per method, rows with ``ok`` true
    summary: str  #: :meth:`EstimateRun.summary`
    notes: tuple[str, ...] = ()


#: the odometry fixed point's cap of passes, for progress totals (it usually stops earlier)
ODOMETRY_PASSES = 5


def estimate_file(
    log: str | Any,
    output: str | Any,
    model: RobotModel,
    methods: str | Sequence[str] = METHODS,
    *,
    options: SignalOptions | None = None,
    estimator_options: Mapping[str, Any] | None = None,
    odometry: bool = True,
    contacts: str = "check",
    units: str | Mapping[str, str] | None = None,
    progress: Callable[[float, float], None] | None = None,
    overwrite_input: bool = False,
    check_cutoff: bool = False,
    chunk: bool | None = None,
) -> FileResult:
    """One log file to one estimate file (``castigliano estimate``): read, :func:`estimate_log`, write.

    ``progress(done, total)``: work units done so far (rows times passes). ``overwrite_input``: allow
    ``output`` to be ``log`` itself. ``check_cutoff``: refuse a low-pass cutoff at or above the
    log's Nyquist frequency (a user's explicit choice) instead of disabling the low-pass with a note.
    ``chunk``: process the log in windows of bounded memory (:mod:`castigliano.chunked`); default:
    for Parquet logs longer than :data:`castigliano.chunked.CHUNKED_ABOVE_ROWS` rows and CSV files
    larger than :data:`CHUNKED_ABOVE_CSV_BYTES` (not with ``contacts="detect"``).
    Raises :class:`LogError` naming the file for schema errors."""
    from pathlib import Path

    from castigliano.io import check_table_path, read_log, write_table

    log, output = Path(log), Path(output)
    check_table_path(output)
    if not overwrite_input and output.exists() and log.exists() and output.resolve() == log.resolve():
        raise LogError("the output is the input log: it would be overwritten (pass --force to allow)", path=str(output))
    meths = parse_methods(methods)
    if chunk is None:
        chunk = contacts != "detect" and _long_log(log) and (contacts == "trust" or _has_flags(log, model))
    if chunk:
        from castigliano.chunked import estimate_file_chunked

        return estimate_file_chunked(
            log,
            output,
            model,
            meths,
            options=options,
            estimator_options=estimator_options,
            odometry=odometry,
            contacts=contacts,
            units=units,
            progress=progress,
        )
    df = read_log(log, units=units, gravity=model.gravity)
    if check_cutoff and options is not None and "time" in df.columns and len(df) > 1:
        dt = float(np.nanmedian(np.diff(df["time"].to_numpy(dtype=float))))
        if dt > 0 and options.cutoff_hz >= 0.5 / dt:
            raise InputError(
                f"--cutoff {options.cutoff_hz:g} Hz is not below the log's Nyquist frequency {0.5 / dt:g} Hz "
                "(it would turn the low-pass off)",
                parameter="cutoff",
            )
    total = float(len(df) * (len(meths) + (ODOMETRY_PASSES if odometry else 0)))
    done: dict[str, int] = {}

    def step(name: str, n: int) -> None:
        done[name] = n
        if progress is not None:
            progress(float(sum(done.values())), total)

    try:
        run = estimate_log(
            df,
            model,
            meths,
            options=options,
            estimator_options=estimator_options,
            progress=step,
            odometry=odometry,
            contacts=contacts,
        )
    except LogError as exc:  # name the file in schema errors found after reading it
        if exc.path is not None:
            raise
        raise LogError(exc.detail, column=exc.column, row=exc.row, path=str(log)) from exc
    path = write_table(run.table, output)
    ok = {m: int(run.table[f"{m}.ok"].to_numpy().sum()) for m in meths}
    return FileResult(
        log=str(log),
        output=str(path),
        rows=len(run.table),
        methods=meths,
        rows_ok=ok,
        summary=run.summary(),
        notes=tuple(run.notes),
    )


#: CSV logs larger than this go through the chunked pipeline by default (about 50 000 rows of a bench log)
CHUNKED_ABOVE_CSV_BYTES = 100_000_000


def _long_log(path: Any) -> bool:
    """Whether ``path`` is long enough for the chunked pipeline (:func:`estimate_file`'s default)."""
    from castigliano.chunked import CHUNKED_ABOVE_ROWS

    name = path.name.lower()
    try:
        if name.endswith((".parquet", ".pq")):
            import pyarrow.parquet as pq

            return int(pq.ParquetFile(path).metadata.num_rows) > CHUNKED_ABOVE_ROWS
        return path.stat().st_size > CHUNKED_ABOVE_CSV_BYTES
    except Exception:  # unreadable: the one-shot reader says why
        return False


def _has_flags(path: Any, model: RobotModel) -> bool:
    """Whether the log file has the contact flags (without them ``check`` runs as ``detect``, one-shot)."""
    from castigliano.chunked import has_contact_flags
    from castigliano.io import _check_names, _csv_header

    try:
        if path.name.lower().endswith((".parquet", ".pq")):
            import pyarrow.parquet as pq

            names = pq.read_schema(path).names
        else:
            names = _csv_header(path, path.name.lower().endswith(".gz"))
        return has_contact_flags(model, _check_names(names, str(path)))
    except Exception:  # unreadable: the one-shot reader says why
        return False


def _mode_counts(cm: Any) -> str:
    n = np.bincount(cm.map_mode, minlength=len(cm.labels))
    return ", ".join(f"{lab} {int(c)} rows" for lab, c in zip(cm.labels, n, strict=True) if c)


def _detect_contacts(log: pd.DataFrame, model: RobotModel, opts: SignalOptions, info: Any, mode_options: Any) -> tuple:
    """The ``detect`` policy: the most probable mode of the smoothed posterior, computed on the
    signals of the log without its flags (kinematic contact guess for the base), written into a copy
    of the log as its ``contact.*`` columns (so that the base, the odometry and the estimators use it)."""
    from castigliano import modes as _modes
    from castigliano.io import validate_log

    mo = mode_options or _modes.ModeOptions()
    flags = [f"contact.{c}" for c in model.contact_names]
    bare = log.drop(columns=[c for c in flags if c in log.columns])
    sig = prepare(bare, model, opts)
    defl = _modes.log_deflections(bare, model, sig.rate, mo.deflection_cutoff_hz)
    cm = _modes.contact_modes(model, sig.Q, sig.QD, sig.QDD, sig.rate, defl, mo)
    out = bare.copy()
    for k, c in enumerate(flags):
        out[c] = cm.active[:, k].astype(float)
    return out, validate_log(out, model, max_nan_gap=opts.max_nan_gap), cm
