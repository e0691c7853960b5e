"""The chunked pipeline: a long log file in windows of bounded size (``docs/long-logs.md``).

The log is cut into *blocks* of rows; each block is processed inside a *window* that adds a halo
of rows on both sides, and only the block's rows are kept:

    window = [k0 - halo, k1 + halo) ∩ [0, S),   kept = [k0, k1)

Every stage of the one-shot pipeline (:func:`castigliano.pipeline.estimate_log`) is then either
local (validation, derivatives, the estimators: their dependence on a row decays within the halo,
which :func:`halo_rows` sizes so that a zero-lag filter's edge transient falls below 1e-13 of the
signal) or carried from the block before:

* the stance odometry: the anchor foot's world position and the anchors of the rows already done
  (:class:`~castigliano.signals.OdometryCarry`), so the base is continuous and exact across blocks;
* the deflection fixed point (O4, :func:`castigliano.odometry.deflection_consistent_signals`): one
  pass is one sweep over all windows; the positions of the unencoded joints, the steps and the
  per-row changes live in files (:class:`_RowState`), and the convergence test and the Aitken
  extrapolation use the same whole-log statistics as the one-shot pipeline;
* the sample rate and the holes in time: from the whole ``time`` column, read first.

What differs from the one-shot pipeline: the contact-mode posterior (the ``check``/``detect``
policies, an HMM smoothed over each window) and the spike detector's robust range (per window);
both are local in effect and measured in the tests. Memory holds one window (plus 40 bytes per row
of the fixed point's state, in files) whatever the log's length.
"""

from __future__ import annotations

import math
import tempfile
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from castigliano.errors import InputError, LogError
from castigliano.model import RobotModel
from castigliano.signals import OdometryCarry, SignalOptions, Signals

#: a block is this long by default [s]
DEFAULT_BLOCK_S = 60.0
#: a zero-lag filter's edge transient decays below this fraction within the halo
TRANSIENT_DECAY = 1e-13
#: logs with more rows than this go through the chunked pipeline by default (estimate_file)
CHUNKED_ABOVE_ROWS = 400_000


@dataclass(frozen=True)
class Window:
    """Rows ``[start, stop)`` processed, of which ``[keep_start, keep_stop)`` are kept."""

    start: int
    keep_start: int
    keep_stop: int
    stop: int


def plan_windows(n_rows: int, block: int, halo: int) -> list[Window]:
    """Blocks of ``block`` rows with ``halo`` rows on each side (clipped to the log)."""
    if block < 1 or halo < 0:
        raise InputError(f"block must be >= 1 and halo >= 0, got {block}, {halo}", parameter="block")
    out = []
    for k0 in range(0, n_rows, block):
        k1 = min(k0 + block, n_rows)
        out.append(Window(max(0, k0 - halo), k0, k1, min(n_rows, k1 + halo)))
    return out


def halo_rows(rate: float, options: SignalOptions, mode_options: Any = None) -> int:
    """Rows on each side of a block so that the result of its rows does not depend on the cut:
    the slowest zero-lag Butterworth in use (the low-pass at ``cutoff_hz``, the pitch fusion at
    ``pitch_crossover_hz``, the contact modes' deflection filter), whose edge transient decays as
    ``exp(-2 pi f_c sin(pi / 2n) t)`` (order ``n``), falls below :data:`TRANSIENT_DECAY`, plus the
    longest finite window (Savitzky-Golay, spike detector) and one second for the estimators'
    running statistics."""
    from castigliano.io import SPIKE_HALF_WINDOW
    from castigliano.modes import ModeOptions
    from castigliano.signals import effective_cutoff

    mo = mode_options or ModeOptions()
    cutoffs = [f for f in (effective_cutoff(rate, options), options.pitch_crossover_hz,
                           getattr(mo, "deflection_cutoff_hz", None)) if f]  # fmt: skip
    n = max(1, int(options.filter_order))
    decay_s = max((math.log(1.0 / TRANSIENT_DECAY) / (2 * math.pi * f * math.sin(math.pi / (2 * n))) for f in cutoffs),
                  default=0.0)  # fmt: skip
    finite_s = 2 * options.sg_window_s + 1.0
    return math.ceil((decay_s + finite_s) * rate) + 2 * SPIKE_HALF_WINDOW


class _RowState:
    """A per-row float64 array of shape ``(S, n)`` kept in a file (read and written by rows), so
    that memory holds only the window in use."""

    def __init__(self, folder: Path, name: str, n_rows: int, width: int, fill: float = 0.0) -> None:
        self.path = folder / f"{name}.npy"
        arr = np.lib.format.open_memmap(self.path, mode="w+", dtype=np.float64, shape=(n_rows, width))
        arr[:] = fill
        arr.flush()
        del arr
        self.shape = (n_rows, width)

    def read(self, a: int, b: int) -> np.ndarray:
        arr = np.load(self.path, mmap_mode="r")
        out = np.array(arr[a:b])
        del arr
        return out

    def write(self, a: int, values: np.ndarray) -> None:
        arr = np.load(self.path, mmap_mode="r+")
        arr[a : a + values.shape[0]] = values
        arr.flush()
        del arr

    def blocks(self, rows: int = 1 << 18) -> Iterator[tuple[int, np.ndarray]]:
        for a in range(0, self.shape[0], rows):
            yield a, self.read(a, min(a + rows, self.shape[0]))


@dataclass
class _Odometry:
    """The stance odometry carried from window to window within one sweep."""

    anchors: np.ndarray | None = None  # (S,) int8 anchors chosen in the first sweep (then kept)
    handover_rows: list[np.ndarray] | None = None
    reference_rows: list[np.ndarray] | None = None
    position: np.ndarray | None = None  # the anchor's world position at the next window's keep_start
    position_row: int = -1


def _window_info(df: Any, model: RobotModel, opts: SignalOptions, w: Window, rate: float, dt: float,
                 segments: Sequence[tuple[int, int]], irregular: bool) -> Any:  # fmt: skip
    """:func:`castigliano.io.validate_log` of a window, with the whole log's rate and holes in time."""
    from castigliano.io import validate_log

    try:
        info = validate_log(df, model, max_nan_gap=opts.max_nan_gap)
    except LogError as exc:  # rows of the file, not of the window
        raise LogError(exc.detail, column=exc.column, row=None if exc.row is None else exc.row + w.start,
                       path=exc.path) from exc  # fmt: skip
    segs = tuple(
        (max(a, w.start) - w.start, min(b, w.stop) - w.start) for a, b in segments if a < w.stop and b > w.start
    )
    return replace(info, rate=rate, dt=dt, segments=segs, irregular=irregular)


def _carry(odo: _Odometry, w: Window, segments: Sequence[tuple[int, int]]) -> OdometryCarry | None:
    """The odometry carried into window ``w``: only when its first segment began before it."""
    if w.start == 0 or odo.position is None or odo.anchors is None or odo.position_row != w.keep_start - 1:
        return None
    seg = next(((a, b) for a, b in segments if a <= w.start < b), None)
    if seg is None or seg[0] == w.start or seg[1] <= w.keep_start:
        return None  # the window starts its segment (fresh odometry), or a hole comes before its rows
    row = w.keep_start - 1 - w.start  # the previous block's last row
    return OdometryCarry(row, odo.position, odo.anchors[w.start : w.keep_start].astype(np.int64))


def _window_anchors(odo: _Odometry, w: Window) -> Any:
    """The first sweep's anchors over window ``w`` (later sweeps keep them, as the one-shot does)."""
    from castigliano.odometry import Anchors

    if odo.anchors is None or odo.handover_rows is None or odo.reference_rows is None:
        return None
    rows = np.concatenate(odo.handover_rows) if odo.handover_rows else np.empty(0, np.int64)
    refs = np.concatenate(odo.reference_rows) if odo.reference_rows else np.empty(0, np.int64)
    inside = (rows > w.start) & (rows < w.stop)
    return Anchors(odo.anchors[w.start : w.stop].astype(np.int64), rows[inside] - w.start, refs[inside] - w.start)


def _record_odometry(odo: _Odometry, sig: Signals, w: Window, next_keep_start: int | None, first_sweep: bool) -> None:
    """Keep what the next window needs: the anchors of the kept rows (first sweep) and the anchor
    position at the next window's first kept row."""
    a = sig.anchors
    if a is None:
        odo.position = None
        return
    if first_sweep:
        assert odo.anchors is not None and odo.handover_rows is not None and odo.reference_rows is not None
        odo.anchors[w.keep_start : w.keep_stop] = a.anchor[w.keep_start - w.start : w.keep_stop - w.start]
        h = a.handover_rows + w.start
        keep = (h >= w.keep_start) & (h < w.keep_stop)
        odo.handover_rows.append(h[keep])
        odo.reference_rows.append(a.reference_rows[keep] + w.start)
    if next_keep_start is not None and a.position is not None:
        odo.position = a.position[next_keep_start - 1 - w.start].copy()
        odo.position_row = next_keep_start - 1


def estimate_file_chunked(
    log: str | Path,
    output: str | Path,
    model: RobotModel,
    methods: str | Sequence[str] = ("energy", "pinv"),
    *,
    options: SignalOptions | None = None,
    estimator_options: Mapping[str, Any] | None = None,
    odometry: bool = True,
    contacts: str = "check",
    units: str | Mapping[str, str] | None = None,
    progress: Callable[[float, float], None] | None = None,
    block_rows: int | None = None,
    halo: int | None = None,
    tol: float = 1e-6,
    max_passes: int = 5,
) -> Any:
    """:func:`castigliano.pipeline.estimate_file` in windows (see the module's docstring): the same
    table, written block by block, with memory bounded by one window. ``block_rows``/``halo``:
    default :data:`DEFAULT_BLOCK_S` of rows and :func:`halo_rows`. Returns a
    :class:`~castigliano.pipeline.FileResult`."""
    from castigliano.estimators import make_estimator
    from castigliano.io import LogWindows, TableWriter, csv_to_parquet, segments_of
    from castigliano.odometry import (
        CHANGE_PERCENTILE,
        OdometryReport,
        odometry_applies,
        unencoded_joints,
        unencoded_positions,
    )
    from castigliano.pipeline import (
        CONTACT_POLICIES,
        FileResult,
        check_options,
        estimable_rows,
        finish_table,
        method_options,
        parse_methods,
    )
    from castigliano.results import Status
    from castigliano.signals import RowFlag, prepare

    log, output = Path(log), Path(output)
    meths = parse_methods(methods)
    check_options(meths, estimator_options)
    if contacts not in CONTACT_POLICIES:
        raise InputError(f"must be one of {', '.join(CONTACT_POLICIES)}, got {contacts!r}", parameter="contacts")
    if contacts == "detect":
        raise InputError("the chunked pipeline takes contacts 'trust' or 'check'", parameter="contacts")
    opts = options or SignalOptions()
    with tempfile.TemporaryDirectory(prefix="castigliano-") as tmp:
        folder = Path(tmp)
        notes: list[str] = []
        source = log
        if not log.name.lower().endswith((".parquet", ".pq")):
            source = folder / "log.parquet"
            notes += csv_to_parquet(log, source)
        reader = LogWindows(source, units=units, gravity=model.gravity)
        S = reader.n_rows
        if S < 2:
            raise LogError("a log needs at least 2 rows to define a sample rate", path=str(log))
        t = reader.column("time")
        bad = np.flatnonzero(~np.isfinite(t[1:]) | ~np.isfinite(t[:-1]) | (np.diff(t) <= 0))
        if bad.size:  # the validation of that row's window says what is wrong there
            r = int(bad[0])
            w = Window(max(0, r - 2), max(0, r - 2), min(S, r + 3), min(S, r + 3))
            _window_info(reader.read(w.start, w.stop), model, opts, w, 1.0, 1.0, ((0, S),), False)
        del reader
        dt = float(np.median(np.diff(t)))
        rate = 1.0 / dt if dt > 0 else float("nan")
        segments = segments_of(t, dt) if dt > 0 else ((0, S),)
        irregular = bool(np.any((np.abs(np.diff(t) - dt) > 0.1 * dt) & (np.diff(t) <= 10 * dt)))
        del t
        block = block_rows or max(1, round(DEFAULT_BLOCK_S * rate))
        h = halo if halo is not None else halo_rows(rate, opts)
        windows = plan_windows(S, block, h)
        started = time.perf_counter()
        work = [0.0]
        n_sweeps = (max_passes if odometry else 0) + 1
        total = float(S * (n_sweeps + len(meths)))

        def tick(rows: float) -> None:
            work[0] += rows
            if progress is not None:
                progress(min(work[0], total), total)

        def sweep() -> Iterator[tuple[Window, Any, Any, Window | None]]:
            rd = LogWindows(source, units=units, gravity=model.gravity)
            for i, w in enumerate(windows):
                df = rd.read(w.start, w.stop)
                info = _window_info(df, model, opts, w, rate, dt, segments, irregular)
                yield w, df, info, windows[i + 1] if i + 1 < len(windows) else None

        # -- the deflection fixed point (O4), one sweep per pass ----------------------------------
        first = next(sweep(), None)
        iterate = odometry and first is not None and odometry_applies(model, first[2])
        names = unencoded_joints(model)
        odo = _Odometry(np.zeros(S, dtype=np.int8), [], [])
        q_u = _RowState(folder, "q_u", S, len(names)) if iterate else None
        changes: list[float] = []
        largest: list[float] = []
        report = None
        window_notes: list[str] = []
        if iterate:
            assert q_u is not None
            driver = next((m for m in meths if m.startswith("energy")), "energy")
            estimator = make_estimator(driver, model, **method_options(driver, estimator_options))
            step_f = _RowState(folder, "step", S, len(names))
            prev_f = _RowState(folder, "prev_step", S, len(names))
            moved_f = _RowState(folder, "moved", S, 1, fill=np.nan)
            relax, have_prev = 1.0, False
            for k in range(max_passes):
                dot_sp = dot_pp = 0.0
                anchors_fixed = k > 0
                for w, df, info, nxt in sweep():
                    qu = q_u.read(w.start, w.stop)
                    anchors = _window_anchors(odo, w) if anchors_fixed else None
                    carry = _carry(odo, w, segments)
                    sig = prepare(df, model, opts, info=info, unencoded_positions=qu if k else None, anchors=anchors,
                                  carry=carry)  # fmt: skip
                    _record_odometry(odo, sig, w, None if nxt is None else nxt.keep_start, first_sweep=k == 0)
                    idx = np.flatnonzero(estimable_rows(sig))
                    kept = slice(w.keep_start - w.start, w.keep_stop - w.start)
                    step = np.zeros((w.keep_stop - w.keep_start, len(names)))
                    if idx.size:
                        est = estimator.estimate_batch(
                            sig.Q[idx], sig.QD[idx], sig.QDD[idx], contacts=sig.contacts[idx]
                        )
                        new = unencoded_positions(model, est.deflection)
                        good = np.isfinite(new).all(axis=1) & np.asarray(est.ok)
                        good &= (est.status & int(Status.TENSILE_CONTACT)) == 0
                        if good.any():
                            tg = sig.time[idx[good]]
                            q_new = np.stack([np.interp(sig.time, tg, new[good, j]) for j in range(len(names))], axis=1)
                            step = q_new[kept] - qu[kept]
                    inner = (np.asarray(sig.flags[kept]).astype(np.int64) & int(RowFlag.EDGE)) == 0
                    moved = np.where(inner, np.abs(step).max(axis=1), np.nan)
                    step_f.write(w.keep_start, step)
                    moved_f.write(w.keep_start, moved[:, None])
                    if have_prev:
                        prev = prev_f.read(w.keep_start, w.keep_stop)
                        dot_sp += float(np.vdot(step, prev))
                        dot_pp += float(np.vdot(prev, prev))
                    tick(w.keep_stop - w.keep_start)
                    _add_notes(window_notes, sig.notes, w)
                moved_all = np.concatenate([m[:, 0] for _, m in moved_f.blocks()])
                inner_all = np.isfinite(moved_all)
                sel = moved_all[inner_all] if inner_all.any() else np.nan_to_num(moved_all)
                changes.append(float(np.percentile(sel, CHANGE_PERCENTILE)))
                largest.append(float(np.nanmax(moved_all)) if inner_all.any() else 0.0)
                del moved_all, inner_all, sel
                if changes[-1] <= tol:
                    break
                if len(changes) > 1 and changes[-1] > changes[-2]:
                    relax, gain = max(0.25, 0.5 * relax), 1.0
                else:
                    # odometry._aitken_gain with the sums over the windows
                    rho = dot_sp / dot_pp if have_prev and dot_pp > 0 else 0.0
                    gain = 1.0 / (1.0 - rho) if have_prev and 0.0 < rho < 0.9 else 1.0
                for a, st in step_f.blocks():
                    q_u.write(a, q_u.read(a, a + st.shape[0]) + relax * gain * st)
                    prev_f.write(a, st)
                have_prev = True
            report = OdometryReport(len(changes), tuple(changes), bool(changes) and changes[-1] <= tol,
                                    estimator.method, tuple(largest))  # fmt: skip

        # -- the final sweep: every method, the contact check, the table block by block ------------
        rows_ok = dict.fromkeys(meths, 0)
        n_bad = 0
        summary_counts: dict[str, np.ndarray] = {}
        with TableWriter(output) as out:
            for w, df, info, nxt in sweep():
                qu = q_u.read(w.start, w.stop) if q_u is not None and changes else None
                anchors = _window_anchors(odo, w) if iterate else None
                carry = _carry(odo, w, segments)
                sig = prepare(df, model, opts, info=info, unencoded_positions=qu, anchors=anchors, carry=carry)
                _record_odometry(odo, sig, w, None if nxt is None else nxt.keep_start, first_sweep=not iterate)
                table, _, more = finish_table(df, model, sig, meths, contacts, estimator_options=estimator_options)
                kept = slice(w.keep_start - w.start, w.keep_stop - w.start)
                part = table.iloc[kept].reset_index(drop=True)
                out.write(part)
                for m in meths:
                    rows_ok[m] += int(part[f"{m}.ok"].to_numpy().sum())
                    st = part[f"{m}.status"].to_numpy().astype(np.int64)
                    bits = np.array([int(((st & (1 << b)) != 0).sum()) for b in range(32)])
                    summary_counts[m] = summary_counts.get(m, 0) + bits
                n_bad += int((~estimable_rows(sig)[kept]).sum())
                _add_notes(window_notes, sig.notes + more, w)
                tick(len(meths) * (w.keep_stop - w.keep_start))
        if len(window_notes) > MAX_WINDOW_NOTES:
            window_notes = [*window_notes[:MAX_WINDOW_NOTES], f"... and {len(window_notes) - MAX_WINDOW_NOTES} more"]
        notes += window_notes
        if report is not None and report.passes > 1:
            notes.append(str(report))
        if n_bad:
            notes.append(f"{n_bad} rows could not be estimated (bad input); they are kept with status BAD_INPUT")
        notes.append(f"chunked: {len(windows)} blocks of {block} rows, halo {h} rows, "
                     f"{time.perf_counter() - started:.1f} s")  # fmt: skip
        summary = _summary(S, meths, rows_ok, summary_counts, notes)
        return FileResult(log=str(log), output=str(output), rows=S, methods=meths, rows_ok=rows_ok, summary=summary,
                          notes=tuple(notes))  # fmt: skip


#: notes of the windows kept in the result (the first ones; the rest are counted)
MAX_WINDOW_NOTES = 20


def _add_notes(notes: list[str], new: Sequence[str], w: Window) -> None:
    """The window's notes not seen yet; those that name rows say which window's rows they count."""
    for n in new:
        text = f"rows {w.start}-{w.stop - 1}: {n}" if "row " in n and w.start else n
        if n not in notes and text not in notes:
            notes.append(text)


def _summary(S: int, meths: Sequence[str], rows_ok: Mapping[str, int], counts: Mapping[str, Any],
             notes: Sequence[str]) -> str:  # fmt: skip
    """:meth:`castigliano.pipeline.EstimateRun.summary` from the per-block counts."""
    from castigliano.pipeline import _WARNINGS
    from castigliano.results import Status

    errors = int(Status.failures())
    lines = [f"{S} rows, methods: {', '.join(meths)}"]
    for m in meths:
        c = counts.get(m)
        per = {f: int(c[int(f).bit_length() - 1]) for f in Status if f.name and int(f)} if c is not None else {}
        err = [f"{f.name} {n}" for f, n in per.items() if n and int(f) & errors]
        warn = [f"{f.name} {n}" for f, n in per.items() if n and f in _WARNINGS]
        extra = (f"; errors: {', '.join(err)}" if err else "") + (f"; warnings: {', '.join(warn)}" if warn else "")
        lines.append(f"  {m}: {rows_ok[m]} rows ok, {S - rows_ok[m]} not ok{extra}")
    lines += [f"  note: {n}" for n in notes]
    return "\n".join(lines)
