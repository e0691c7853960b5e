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
  extrapolation use the same whole-log statistics as the one-shot pipeline; the passes solve in
  chains aligned on the log's rows (:func:`castigliano.odometry.solve_pass`: a row solves as in the
  whole log, on both cores), read only the signal columns, and the last pass's columns of the
  driver are kept (:class:`_Stored`) instead of being solved again in the final sweep;
* the sample rate and the holes in time: from the whole ``time`` column, read first.

What differs from the one-shot pipeline: the contact-mode posterior (the ``check``/``detect``
policies, an HMM smoothed over each window) and the spike detector's robust range (per window);
both are local in effect and measured in the tests. Memory holds one window (plus 40 bytes per row
of the fixed point's state, in files) whatever the log's length.
"""

from __future__ import annotations

import dataclasses
import math
import tempfile
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from castigliano.errors import InputError, LogError
from castigliano.model import RobotModel
from castigliano.signals import OdometryCarry, SignalOptions, Signals

#: a block is this long by default [s]
DEFAULT_BLOCK_S = 20.0
#: a zero-lag filter's edge transient decays below this fraction within the halo
TRANSIENT_DECAY = 1e-13
#: logs with more rows than this go through the chunked pipeline by default (estimate_file)
CHUNKED_ABOVE_ROWS = 60_000


@dataclass(frozen=True)
class Window:
    """Rows ``[start, stop)`` processed, of which ``[keep_start, keep_stop)`` are kept."""

    start: int
    keep_start: int
    keep_stop: int
    stop: int


def has_contact_flags(model: RobotModel, columns: Sequence[str]) -> bool:
    """Whether a log with these columns has every contact flag of the model (``contact.<c>``)."""
    return all(f"contact.{c}" in columns for c in model.contact_names)


def plan_windows(n_rows: int, block: int, halo: int) -> list[Window]:
    """Blocks of ``block`` rows with ``halo`` rows on each side (clipped to the log)."""
    if block < 1 or halo < 0:
        raise InputError(f"block must be >= 1 and halo >= 0, got {block}, {halo}", parameter="block")
    out = []
    for k0 in range(0, n_rows, block):
        k1 = min(k0 + block, n_rows)
        out.append(Window(max(0, k0 - halo), k0, k1, min(n_rows, k1 + halo)))
    return out


def halo_rows(rate: float, options: SignalOptions, mode_options: Any = None, memory_samples: float = 0.0) -> int:
    """Rows on each side of a block so that the result of its rows does not depend on the cut:
    the slowest zero-lag Butterworth in use (the low-pass at ``cutoff_hz``, the pitch fusion at
    ``pitch_crossover_hz``, the contact modes' deflection filter), whose edge transient decays as
    ``exp(-2 pi f_c sin(pi / 2n) t)`` (order ``n``), falls below :data:`TRANSIENT_DECAY`, plus the
    longest finite window (Savitzky-Golay, spike detector) and one second; ``memory_samples``: an
    estimator's exponential memory in samples (the fused estimator's ``dynamics_window``), which
    must decay below :data:`TRANSIENT_DECAY` too."""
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
    memory = math.ceil(memory_samples * math.log(1.0 / TRANSIENT_DECAY)) if memory_samples > 0 else 0
    return max(math.ceil((decay_s + finite_s) * rate) + 2 * SPIKE_HALF_WINDOW, memory)


class _RowState:
    """A per-row float64 array of shape ``(S, n)`` kept in a file (read and written by rows), so
    that memory holds only the window in use."""

    def __init__(self, folder: Path, name: str, n_rows: int, width: int, fill: float = 0.0) -> None:
        self.path = folder / f"{name}.npy"
        self.shape = (n_rows, width)
        with open(self.path, "wb") as f:  # written, not mapped: a mapping would count the whole file as resident
            np.lib.format.write_array_header_1_0(f, {"descr": "<f8", "fortran_order": False, "shape": self.shape})
            if fill == 0.0:
                f.truncate(f.tell() + 8 * n_rows * width)  # a sparse file of zeros
            else:
                rows = max(1, (1 << 21) // max(width, 1))
                chunk = np.full((rows, width), fill, dtype="<f8").tobytes()
                for a in range(0, n_rows, rows):
                    f.write(chunk if a + rows <= n_rows else chunk[: 8 * (n_rows - a) * width])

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
    check_cutoff: bool = False,
) -> Any:
    """:func:`castigliano.pipeline.estimate_file` in windows (see the module's docstring): the same
    table, written block by block, with memory bounded by one window. ``block_rows``/``halo``:
    default :data:`DEFAULT_BLOCK_S` of rows and :func:`halo_rows`. Returns a
    :class:`~castigliano.pipeline.FileResult`."""
    from castigliano.estimators import make_estimator
    from castigliano.io import _IRREGULAR, SEGMENT_GAP_STEPS, LogWindows, TableWriter, csv_to_parquet, segments_of
    from castigliano.odometry import (
        OdometryReport,
        aitken_gain,
        first_pass_estimator,
        odometry_applies,
        start_only_pass,
        unencoded_joints,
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
        if contacts == "check" and not has_contact_flags(model, reader.columns):
            raise InputError(
                "the log has no contact flags: the check policy runs as detect, which the chunked pipeline "
                "does not do (estimate it in one shot, or with contacts='trust': flags from the kinematics)",
                parameter="contacts",
            )
        if S < 2:
            raise LogError("a log needs at least 2 rows to define a sample rate", path=str(log))
        t = reader.column("time")  # 8 bytes per row: the one whole-log array (the rate, the holes in time)
        step = np.diff(t)
        bad = np.flatnonzero(~np.isfinite(t[1:]) | ~np.isfinite(t[:-1]) | (step <= 0))
        if bad.size:  # the validation of that row's window says what is wrong there
            r = int(bad[0])
            w = Window(max(0, r - 2), max(0, r - 2), min(S, r + 3), min(S, r + 3))
            _window_info(reader.read(w.start, w.stop), model, opts, w, 1.0, 1.0, ((0, S),), False)
        del reader
        dt = float(np.median(step))
        rate = 1.0 / dt if dt > 0 else float("nan")
        segments = segments_of(t, dt) if dt > 0 else ((0, S),)
        irregular = bool(np.any((np.abs(step - dt) > _IRREGULAR * dt) & (step <= SEGMENT_GAP_STEPS * dt)))
        del t, step
        if check_cutoff and opts.cutoff_hz is not None and dt > 0 and opts.cutoff_hz >= 0.5 / dt:
            raise InputError(
                f"--cutoff {opts.cutoff_hz:g} Hz is not below the log's Nyquist frequency {0.5 / dt:g} Hz "
                "(it would turn the low-pass off)",
                parameter="cutoff",
            )
        block = block_rows or max(1, round(DEFAULT_BLOCK_S * rate))
        memory = 0.0
        if "fused" in meths:  # its innovation statistics: an exponential memory of dynamics_window samples
            memory = float((estimator_options or {}).get("dynamics_window", 200.0))
        h = halo if halo is not None else halo_rows(rate, opts, memory_samples=memory)
        windows = plan_windows(S, block, h)
        started = time.perf_counter()
        work = [0.0]
        n_sweeps = (max_passes if odometry else 0) + 1
        total = float(S * (n_sweeps + len(meths)))

        def tick(rows: float) -> None:
            work[0] += rows
            if progress is not None:
                progress(min(work[0], total), total)

        infos: dict[int, Any] = {}  # each window's validation, made in the first sweep (it does not change)

        def sweep(signals_only: bool = False) -> Iterator[tuple[Window, Any, Any, Window | None]]:
            # the fixed point's passes after the first read only the columns the signals need
            rd = _signal_windows(source, units, model.gravity) if signals_only and infos else (
                LogWindows(source, units=units, gravity=model.gravity))  # fmt: skip
            # the passes read the next window (Parquet decoding releases the GIL) while this one is
            # processed; the final sweep, whose windows have every column, holds one at a time
            _release_memory()  # the last sweep's heap (then only pyarrow's pool, window by window)
            with ThreadPoolExecutor(1, thread_name_prefix="castigliano-read") as pool:
                ahead = pool.submit(rd.read, windows[0].start, windows[0].stop)
                for i, w in enumerate(windows):
                    df = ahead.result()
                    if i + 1 < len(windows) and signals_only:
                        ahead = pool.submit(rd.read, windows[i + 1].start, windows[i + 1].stop)
                    elif i + 1 < len(windows):
                        ahead = _Ready(windows[i + 1], rd)
                    if i not in infos:
                        infos[i] = _window_info(df, model, opts, w, rate, dt, segments, irregular)
                    info = infos[i]
                    yield w, df, info, windows[i + 1] if i + 1 < len(windows) else None
                    del df, info  # one window in memory at a time (and the next one being read)
                    _release_memory(trim=False)

        # -- the deflection fixed point (O4), one sweep per pass ----------------------------------
        first = next(sweep(), None)
        iterate = odometry and first is not None and odometry_applies(model, first[2])
        names = unencoded_joints(model)
        odo = _Odometry(np.zeros(S, dtype=np.int8), [], [])
        q_u = _RowState(folder, "q_u", S, len(names)) if iterate else None
        changes: list[float] = []
        largest: list[float] = []
        report = None
        stored: _Stored | None = None  # the driver's columns of the last pass, when they are the final ones
        window_notes: list[str] = []
        if iterate:
            assert q_u is not None
            driver = next((m for m in meths if m.startswith("energy")), "energy")
            estimator = make_estimator(driver, model, **method_options(driver, estimator_options))
            first_estimator = first_pass_estimator(estimator)
            step_f = _RowState(folder, "step", S, len(names))
            prev_f = _RowState(folder, "prev_step", S, len(names))
            moved_f = _RowState(folder, "moved", S, 1, fill=np.nan)
            relax, have_prev = 1.0, False
            margin = max(round(rate), 4 * opts.max_nan_gap)  # rows estimated beyond the block (see below)
            store = _Stored(folder, model, driver, S)
            for k in range(max_passes):
                dot_sp = dot_pp = 0.0
                anchors_fixed = k > 0
                keep = store.worth(changes, tol, k, max_passes)  # this pass may be the last: keep its columns
                start_only = start_only_pass(k, max_passes)  # only the next pass's start: cheap
                for w, df, info, nxt in sweep(signals_only=k > 0):
                    qu = q_u.read(w.start, w.stop)
                    anchors = _window_anchors(odo, w) if anchors_fixed else None
                    carry = _carry(odo, w, segments)
                    sig = prepare(df, model, opts, info=info, unencoded_positions=qu if k else None, anchors=anchors,
                                  carry=carry, measurements=False)  # fmt: skip
                    _record_odometry(odo, sig, w, None if nxt is None else nxt.keep_start, first_sweep=k == 0)
                    kept = slice(w.keep_start - w.start, w.keep_stop - w.start)
                    step = np.zeros((w.keep_stop - w.keep_start, len(names)))
                    est, idx, good, new = _fixed_point_estimate(
                        first_estimator if start_only else estimator, model, sig, kept, margin, w.start,
                        opts if start_only else None)  # fmt: skip
                    if keep:
                        store.add(sig, est, idx, kept, w)
                    if est is not None:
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
                    del df, info, sig, qu, step, moved
                    est = new = q_new = None
                change, most = _change_statistics(moved_f)
                changes.append(change)
                largest.append(most)
                store.valid = keep
                if changes[-1] <= tol:
                    break
                store.valid = False  # the signals change: the last pass's columns are not the final ones
                if len(changes) > 1 and changes[-1] > changes[-2]:
                    relax, gain = max(0.25, 0.5 * relax), 1.0
                else:
                    gain = aitken_gain(dot_sp, dot_pp) if have_prev else 1.0  # the sums over the windows
                for a, st in step_f.blocks():
                    q_u.write(a, q_u.read(a, a + st.shape[0]) + relax * gain * st)
                    prev_f.write(a, st)
                have_prev = True
            report = OdometryReport(len(changes), tuple(changes), bool(changes) and changes[-1] <= tol,
                                    estimator.method, tuple(largest))  # fmt: skip
            stored = store if store.valid and report.converged and driver in meths else None

        # -- the final sweep: every method, the table block by block ------------------------------
        # rows estimated around a block: the fused estimator's memory before it and its impact window
        # (F7, before and after a contact change) after it; the other estimators are row by row
        # (and one second before every block: the solve's warm-start chain starts cold there, and its first
        # rows' converged answers sit ~1e-9 from the one-shot chain's; a second of warm rows brings them in)
        pre = max(math.ceil(memory * math.log(1.0 / TRANSIENT_DECAY)) if memory else 0, round(rate))
        post = 0
        if "fused" in meths:
            from castigliano.pipeline import IMPACT_WINDOW_S

            post = int((estimator_options or {}).get("impact_window", max(1.0, round(IMPACT_WINDOW_S * rate))))
        rows_ok = dict.fromkeys(meths, 0)
        n_bad = 0
        summary_counts: dict[str, np.ndarray] = {}
        check = contacts == "check"
        modes_state = _ModesState(folder, model, S) if check else None
        staged = folder / "table.parquet"  # the check adds its columns in a last pass
        with TableWriter(staged if check else output) as out:
            for w, df, info, nxt in sweep():
                qu = q_u.read(w.start, w.stop) if q_u is not None and changes else None
                anchors = _window_anchors(odo, w) if iterate else None
                carry = _carry(odo, w, segments)
                sig = prepare(df, model, opts, info=info, unencoded_positions=qu, anchors=anchors, carry=carry)
                _record_odometry(odo, sig, w, None if nxt is None else nxt.keep_start, first_sweep=not iterate)
                kept = slice(w.keep_start - w.start, w.keep_stop - w.start)
                a, b = max(0, kept.start - pre), min(sig.n_samples, kept.stop + post)  # the rows the estimators need
                laid = None
                if stored is not None:
                    laid = {stored.method: stored.read(w.start + a, w.start + b)}
                table, _, more = finish_table(df.iloc[a:b].reset_index(drop=True), model, _slice_signals(sig, a, b),
                                              meths, "trust", estimator_options=estimator_options, columns=laid,
                                              first_row=w.start + a)  # fmt: skip
                part = table.iloc[kept.start - a : kept.stop - a].reset_index(drop=True)
                if modes_state is not None:
                    modes_state.add(df, sig, w, part)
                out.write(part)
                if not check:
                    _count(part, meths, rows_ok, summary_counts)
                n_bad += int((~estimable_rows(sig)[kept]).sum())
                _add_notes(window_notes, sig.notes + more, w)
                tick(len(meths) * (w.keep_stop - w.keep_start))
                del df, info, sig, table, part
        if modes_state is not None:
            bad_rows, first_bad = modes_state.finish(rate, staged, output, meths, rows_ok, summary_counts)
            if bad_rows:
                window_notes.append(
                    f"contacts: the flags contradict the evidence in {bad_rows} rows "
                    f"(first: row {first_bad}); they are flagged CONTACT_MISMATCH"
                )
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


def _change_statistics(moved: _RowState) -> tuple[float, float]:
    """The fixed point's convergence statistics from the per-row changes (NaN: in an edge zone):
    their :data:`castigliano.odometry.CHANGE_PERCENTILE` and their largest, as the one-shot pipeline
    takes them, with one array of the log's length (8 bytes per row) and no copy of it."""
    from castigliano.odometry import CHANGE_PERCENTILE

    values, n = np.empty(moved.shape[0]), 0  # the finite changes at the front (nanpercentile's numbers)
    for _, block in moved.blocks():
        v = block[:, 0][np.isfinite(block[:, 0])]
        values[n : n + v.size] = v
        n += v.size
    if not n:  # every row in an edge zone: the one-shot takes them all, as 0
        return 0.0, 0.0
    most = float(np.max(values[:n]))
    return float(np.percentile(values[:n], CHANGE_PERCENTILE, overwrite_input=True)), most


def _slice_signals(sig: Signals, a: int, b: int) -> Signals:
    """Rows ``a:b`` of ``sig`` (every per-row array; the anchors as their window)."""
    S = sig.n_samples
    if a == 0 and b == S:
        return sig
    changes: dict[str, Any] = {}
    for f in dataclasses.fields(sig):
        v = getattr(sig, f.name)
        if isinstance(v, np.ndarray) and v.ndim and v.shape[0] == S:
            changes[f.name] = v[a:b]
    changes["anchors"] = None if sig.anchors is None else sig.anchors.window(a, b)
    return replace(sig, **changes)


def _fixed_point_estimate(estimator: Any, model: RobotModel, sig: Signals, kept: slice, margin: int,
                          first_row: int = 0, first_pass_options: SignalOptions | None = None) -> tuple:  # fmt: skip
    """The fixed point's estimate of a window (whose first row is the log's row ``first_row``): only
    the block's rows and ``margin`` rows on each side (its step is taken on the block; the rows beyond
    bridge the rows that cannot be trusted near the block's ends by interpolation in time, as over the
    whole log), from the start of the solve's chain there (:func:`castigliano.odometry.solve_pass`:
    the rows solve as in the whole log). If no trusted row falls within the margin on a side, the
    whole window is estimated. Returns the estimate, the window rows it is of, which of them can be
    trusted and the unencoded joints' positions they imply (``None`` four times: no estimable row).
    ``first_pass_options``: the signals' options of a first pass that is only the next one's start (its
    rows: :func:`castigliano.odometry.first_pass_rows`; ``estimator`` is then ``first_pass_estimator``'s)."""
    from castigliano.odometry import first_pass_rows, solve_pass, unencoded_positions
    from castigliano.pipeline import CHAIN_S, estimable_rows
    from castigliano.results import Status

    every = np.flatnonzero(estimable_rows(sig))
    if first_pass_options is not None:
        every = first_pass_rows(every, sig.rate, first_pass_options, first_row)
    n = sig.n_samples
    chain = max(1, round(CHAIN_S * sig.rate))
    lo, hi = max(0, kept.start - margin), min(n, kept.stop + margin)
    lo = max(0, (first_row + lo) // chain * chain - first_row)  # back to the start of its chain
    for rows in (every[(every >= lo) & (every < hi)], every):
        if not rows.size:
            continue
        est = solve_pass(estimator, sig, rows, first_row)
        new = unencoded_positions(model, est.deflection)
        good = np.isfinite(new).all(axis=1) & np.asarray(est.ok) & ((est.status & int(Status.TENSILE_CONTACT)) == 0)
        trusted = rows[good]
        covered = (lo == 0 or (trusted < kept.start).any()) and (hi == n or (trusted >= kept.stop).any())
        if covered or rows.size == every.size:
            return est, rows, good, new
    return None, None, None, None


class _Ready:
    """A window read when its result is asked for (the future of a read not made ahead)."""

    def __init__(self, w: Window, reader: Any) -> None:
        self.w, self.reader = w, reader

    def result(self) -> Any:
        return self.reader.read(self.w.start, self.w.stop)


def _signal_windows(source: Path, units: Any, gravity: float) -> Any:
    """:class:`castigliano.io.LogWindows` of the columns the signals need: not the copied ones
    (``meas.*``, ``true.*``, ``phase``), which only the estimate table takes (and their units)."""
    from castigliano.io import LogWindows, _unit_targets, is_numeric_column
    from castigliano.pipeline import COPIED_COLUMNS, COPIED_PREFIXES

    rd = LogWindows(source, units=units, gravity=gravity)
    raw = rd._file.schema_arrow.names
    names = [c for c in raw if not (c.strip() in COPIED_COLUMNS[1:] or c.strip().startswith(COPIED_PREFIXES))]
    if len(names) == len(raw):
        return rd
    from castigliano.io import BatchWindows

    kept = [c.strip() for c in names]
    numeric = [c for c in kept if is_numeric_column(c) and not c.startswith("contact.")]
    rd._units = {k: u for k, u in rd._units.items() if _unit_targets(k, numeric)}
    rd._rows = BatchWindows(rd._file.iter_batches(batch_size=16_384, columns=names, use_threads=False))
    return rd


class _Stored:
    """The fixed point driver's estimate table columns (:func:`castigliano.pipeline.method_columns`,
    with the contact points) of the kept rows of a pass, in a file: when that pass turns out to be
    the last (converged), the final sweep lays them out instead of solving the rows again (the
    one-shot pipeline does the same with the last pass's estimate). Kept only in a pass predicted to
    be the last (:meth:`worth`): 8 bytes per row per column."""

    #: keep a pass's columns when the change it is predicted to make is below this times the tolerance
    MARGIN = 10.0

    def __init__(self, folder: Path, model: RobotModel, method: str, n_rows: int) -> None:
        self.folder, self.model, self.method, self.S = folder, model, method, n_rows
        self.names: list[str] = []
        self.file: _RowState | None = None
        self.valid = False  # the columns are those of the last pass, complete

    def worth(self, changes: Sequence[float], tol: float, k: int, max_passes: int) -> bool:
        """Whether pass ``k`` (0-based) may converge: its change predicted from the last two, which
        shrink geometrically (a pass that is only the next one's start is never kept)."""
        from castigliano.odometry import start_only_pass

        if start_only_pass(k, max_passes):
            return False
        if k == 0:
            return True  # the only pass
        last = changes[-1]
        ratio = min(1.0, last / changes[-2]) if len(changes) > 1 and changes[-2] > 0 else 1.0
        return last * ratio <= self.MARGIN * tol

    def add(self, sig: Signals, est: Any, idx: np.ndarray | None, kept: slice, w: Window) -> None:
        """The kept rows' columns of this window's estimate (``idx``: its rows in the window)."""
        from castigliano.pipeline import method_columns

        n = kept.stop - kept.start
        if est is None or idx is None:
            sub, rows = None, np.empty(0, dtype=np.int64)
        else:
            inside = (idx >= kept.start) & (idx < kept.stop)
            sub, rows = est[inside], idx[inside] - kept.start
        qs = None if sig.quasi_static is None else sig.quasi_static[kept]
        cols = method_columns(self.model, self.method, sub, rows, n, qs, point=True)
        flat = {c: np.asarray(v, dtype=float).reshape(n, -1) for c, v in cols.items()}
        if self.file is None:
            self.names = list(flat)
            self.widths = [v.shape[1] for v in flat.values()]
            self.file = _RowState(self.folder, "stored", self.S, sum(self.widths), fill=np.nan)
        self.file.write(w.keep_start, np.concatenate([flat[c] for c in self.names], axis=1))

    def read(self, a: int, b: int) -> dict[str, np.ndarray]:
        """The columns of the log's rows ``a:b`` (the types of :func:`method_columns`)."""
        assert self.file is not None
        block = self.file.read(a, b)
        out: dict[str, np.ndarray] = {}
        o = 0
        for c, wdt in zip(self.names, self.widths, strict=True):
            v = block[:, o : o + wdt]
            o += wdt
            if c.endswith(".status"):
                out[c] = np.where(np.isnan(v[:, 0]), 0, v[:, 0]).astype(np.int64)
            elif c.endswith(".ok"):
                out[c] = v[:, 0] > 0.5
            else:
                out[c] = v[:, 0].copy() if wdt == 1 else v.copy()
        return out


def _release_memory(trim: bool = True) -> None:
    """Give freed memory back to the system: pyarrow's pool, and with ``trim`` glibc's heap (``malloc_trim``).

    A sweep trims once, when it starts, and then only pyarrow's pool after each window: its windows
    have the same size, so the heap that one frees holds the next one; trimming it in between made the
    next window fault every page in again (on 2 min of 1 kHz log, 515 k page faults against ~240 k, ~1.5 s
    of system time; same peak)."""
    import ctypes

    import pyarrow as pa

    pa.default_memory_pool().release_unused()
    if not trim:
        return
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):  # not glibc
        pass


def _count(part: Any, meths: Sequence[str], rows_ok: dict[str, int], counts: dict[str, Any]) -> None:
    """Add a block's rows ok and status bits to the summary's counts."""
    for m in meths:
        rows_ok[m] += int(part[f"{m}.ok"].to_numpy().sum())
        st = part[f"{m}.status"].to_numpy().astype(np.int64)
        bits = np.array([int(((st & (1 << b)) != 0).sum()) for b in range(32)])
        counts[m] = counts.get(m, 0) + bits


#: rows per block of the contact check's sweeps over its files (``_ModesState.finish``): a block holds
#: ~30 floats of evidence and ~30 of likelihoods, filtered and smoothed probabilities per row (exo2d),
#: ~2 kB a row; 2**16 rows keep that to ~0.1 GB where 2**18 made the hour's memory peak
_SWEEP_ROWS = 1 << 16


class _ModesState:
    """The ``check`` contact policy over blocks, exactly as :func:`castigliano.modes.contact_modes`
    on the whole log: the per-row terms of each block's kept rows go to files; then the ground
    height, a forward sweep, a backward sweep (carrying the HMM's alpha and beta across blocks), and
    a last pass that adds the probabilities and the flag check to the staged table."""

    def __init__(self, folder: Path, model: RobotModel, n_rows: int) -> None:
        from castigliano.modes import ModeOptions, enumerate_modes

        self.model, self.S, self.folder = model, n_rows, folder
        self.opts = ModeOptions()
        self.modes = enumerate_modes(len(model.contacts), self.opts.max_modes)
        k, M = len(model.contacts), self.modes.shape[0]
        self.n_lin = sum(1 for c in model.wrench_components if c.startswith("F"))
        self.switching = self.opts.wrench_state and self.opts.use_dynamics  # the rows' information (E4)
        D = k * len(model.wrench_components)
        self.ev = _RowState(folder, "ev", n_rows, 1 + D + D * (D + 1) // 2 if self.switching else M)
        self.h = _RowState(folder, "h", n_rows, k)
        self.V = _RowState(folder, "V", n_rows, k * self.n_lin)
        self.flags = _RowState(folder, "flags", n_rows, k)

    def add(self, df: Any, sig: Signals, w: Window, part: Any) -> None:
        """The kept rows' evidence and contact kinematics, and their ``contact_mode`` column."""
        from castigliano.modes import deflection_rates, log_deflections, mode_labels, mode_terms

        kept = slice(w.keep_start - w.start, w.keep_stop - w.start)
        defl = log_deflections(df, self.model, sig.rate, self.opts.deflection_cutoff_hz)
        rates = None if defl is None else deflection_rates(self.model, defl, sig.rate)  # on the window, then kept
        mt = mode_terms(self.model, sig.Q[kept], sig.QD[kept], sig.QDD[kept],
                        None if defl is None else defl[kept], self.opts,
                        measured_deflection_rate=None if rates is None else rates[kept])  # fmt: skip
        self.ev.write(w.keep_start, mt.information if self.switching else mt.log_evidence)
        self.h.write(w.keep_start, mt.height)
        self.V.write(w.keep_start, mt.velocity.reshape(mt.velocity.shape[0], -1))
        self.flags.write(w.keep_start, sig.contacts[kept].astype(float))
        part["contact_mode"] = mode_labels(self.model, sig.contacts[kept])

    def _ground_height(self) -> float:
        """:func:`castigliano.modes.ground_height` of the whole log from the files: each block's
        :func:`~castigliano.modes.lowest_heights` gathered at the front of one array and partitioned in
        place (8 bytes per row, no copy)."""
        from castigliano.modes import lowest_heights

        lows, n = np.empty(self.S), 0
        for _, h in self.h.blocks():
            low = lowest_heights(h)
            lows[n : n + low.size] = low
            n += low.size
        return float(np.median(lows[:n], overwrite_input=True)) if n else 0.0

    def finish(self, rate: float, staged: Path, output: Path, meths: Sequence[str], rows_ok: dict[str, int],
               counts: dict[str, Any]) -> tuple[int, int]:  # fmt: skip
        """The smoothing sweeps and the last pass; returns the rows flagged and the first of them."""
        import pyarrow.parquet as pq

        from castigliano.io import TableWriter
        from castigliano.modes import (
            SwitchingState,
            _backward_block,
            _backward_block_tv,
            _forward_block,
            _likelihoods,
            flag_contradictions,
            independent_fraction,
            kinematic_log_likelihood,
            posterior,
            switch_probability,
            switching_forward,
            switching_model,
            transition_matrix,
        )
        from castigliano.results import Status

        o, modes, S, k = self.opts, self.modes, self.S, len(self.model.contacts)
        g = o.ground_height if o.ground_height is not None else self._ground_height()
        p_switch = switch_probability(o.switch_rate_hz, float(rate))
        T = transition_matrix(modes, p_switch)
        two = np.array([[False], [True]])
        T2 = transition_matrix(two, p_switch)
        w_dyn = independent_fraction(o.deflection_cutoff_hz, float(rate))
        w_kin = independent_fraction(o.kinematics_cutoff_hz, float(rate))
        M = modes.shape[0]
        chains = [(M, T)] + [(2, T2)] * (k if o.use_kinematics else 0)  # the modes, then each contact's kinematics
        width = sum(m for m, _ in chains)
        L = _RowState(self.folder, "lik", S, width)
        A = _RowState(self.folder, "alpha", S, width)
        sm = switching_model(self.model, modes, o, float(rate)) if self.switching else None
        Sv = _RowState(self.folder, "survival", S, M * k) if sm is not None else None  # the rows' transitions (E4)
        sw_state = SwitchingState.initial(sm) if sm is not None else None
        prev = [np.full(m, 1.0 / m) for m, _ in chains]
        first = True
        _release_memory()  # the final sweep's last window
        for a, ev in self.ev.blocks(_SWEEP_ROWS):
            b = a + ev.shape[0]
            h, V = self.h.read(a, b), self.V.read(a, b).reshape(b - a, k, self.n_lin)
            kin = kinematic_log_likelihood(h, V, modes, o, g) if o.use_kinematics else np.zeros((b - a, M))
            sw_alpha = None
            if sm is not None and sw_state is not None and Sv is not None:
                ll_dyn, sw_alpha, surv, sw_state = switching_forward(sm, ev, w_kin * kin, sw_state)
                Sv.write(a, surv.reshape(b - a, M * k))
                lls = [ll_dyn + w_kin * kin]
            else:
                lls = [w_dyn * ev + w_kin * kin]
            if o.use_kinematics:
                lls += [kinematic_log_likelihood(h[:, c : c + 1], V[:, c : c + 1], two, o, g) for c in range(k)]
            lik = [_likelihoods(np.ascontiguousarray(np.where(np.isnan(x), 0.0, x))) for x in lls]
            alpha = [sw_alpha if c == 0 and sw_alpha is not None else _forward_block(li, Tc, p, first)
                     for c, (li, (_, Tc), p) in enumerate(zip(lik, chains, prev, strict=True))]  # fmt: skip
            L.write(a, np.concatenate(lik, axis=1))
            A.write(a, np.concatenate(alpha, axis=1))
            prev = [al[-1].copy() for al in alpha]
            first = False
        P = _RowState(self.folder, "post", S, width)
        starts = range(0, S, _SWEEP_ROWS)  # the forward sweep's blocks
        nxt_lik = nxt_beta = None
        nxt_surv = np.ones((M, k))
        for a in reversed(starts):
            b = min(a + _SWEEP_ROWS, S)
            lik_all, alpha_all = L.read(a, b), A.read(a, b)
            betas, o0 = [], 0
            for c, (m, Tc) in enumerate(chains):
                li = np.ascontiguousarray(lik_all[:, o0 : o0 + m])
                ln = nxt_lik[c] if nxt_lik is not None else np.ones(m)
                bn = nxt_beta[c] if nxt_beta is not None else np.ones(m)
                if c == 0 and sm is not None and Sv is not None:
                    surv = np.ascontiguousarray(Sv.read(a, b).reshape(b - a, M, k))
                    betas.append(_backward_block_tv(li, surv, sm.on, float(sm.switch_probability), ln, nxt_surv,
                                                    bn, b == S))  # fmt: skip
                    nxt_surv = surv[0].copy()
                else:
                    betas.append(_backward_block(li, Tc, ln, bn, b == S))
                o0 += m
            post = []
            o0 = 0
            for (m, _), be in zip(chains, betas, strict=True):
                post.append(posterior(np.ascontiguousarray(alpha_all[:, o0 : o0 + m]), be))
                o0 += m
            P.write(a, np.concatenate(post, axis=1))
            o0, nxt_lik, nxt_beta = 0, [], []
            for (m, _), be in zip(chains, betas, strict=True):
                nxt_lik.append(lik_all[0, o0 : o0 + m].copy())
                nxt_beta.append(be[0].copy())
                o0 += m
        flagged, first_bad = 0, -1
        names = self.model.contact_names
        with TableWriter(output) as out:
            row = 0
            staged_file = pq.ParquetFile(staged, pre_buffer=False, buffer_size=1 << 20)
            for batch in staged_file.iter_batches(batch_size=1 << 14, use_threads=False):
                part = batch.to_pandas()
                n = len(part)
                post = P.read(row, row + n)
                pm = post[:, :M]
                kin_p = post[:, M + 1 :: 2] if o.use_kinematics else np.full((n, k), 0.5)
                flags = self.flags.read(row, row + n) > 0.5
                bad, _ = flag_contradictions(modes, pm, kin_p, flags, o.mismatch_threshold)
                mismatch = np.where(bad, int(Status.CONTACT_MISMATCH), 0)
                for m in meths:
                    part[f"{m}.status"] = part[f"{m}.status"].to_numpy() | mismatch
                    part[f"{m}.ok"] = part[f"{m}.ok"].to_numpy() & ~bad
                cp = pm @ modes.astype(float)
                labels = part.pop("contact_mode")
                for c, name in enumerate(names):
                    part[f"contact.{name}.p"] = cp[:, c]
                part["contact_mode"] = labels
                if bad.any() and first_bad < 0:
                    first_bad = row + int(np.argmax(bad))
                flagged += int(bad.sum())
                _count(part, meths, rows_ok, counts)
                out.write(part)
                row += n
                del part, post, pm, kin_p, flags, bad, cp
                _release_memory()
        return flagged, first_bad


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
