"""Many log files, one estimate file each: on local processes or on a Dask cluster (docs/archive.md).

One task per file runs :func:`castigliano.pipeline.estimate_file` (read, estimate, write), the
same function as ``castigliano estimate LOG -o OUT``; a file that fails is recorded with its
error and skipped, the others go on. Where the tasks run is the executor's business only:
in this process (``workers=1``), in a :class:`concurrent.futures.ProcessPoolExecutor` (the
default) or on a Dask cluster (``scheduler=ADDRESS``, the optional extra ``dask``). The model
travels to the workers as its spec (the parsed model file and its path, :class:`ModelRef`) and is
rebuilt there; the logs and the outputs travel as paths, so the workers must see the same files
at the same paths (a shared filesystem on a cluster).

Everything that can be refused is refused before any file is estimated: no input, an unknown
extension, two inputs writing the same output, an output that would overwrite an input, methods
or options no estimator takes.
"""

from __future__ import annotations

import os
import time
import traceback
import uuid
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import pandas as pd

from castigliano.errors import CastiglianoError, InputError, LogError, MissingExtraError
from castigliano.model import RobotModel
from castigliano.pipeline import CONTACT_POLICIES, METHODS, FileResult, check_options, estimate_file, parse_methods
from castigliano.signals import SignalOptions

#: file endings a folder is searched for (``.pq`` is Parquet too, as for :func:`castigliano.io.read_log`)
LOG_ENDINGS = (".parquet", ".pq", ".csv", ".csv.gz")
#: output formats (``--format``), by their file ending
FORMATS = {"parquet": ".parquet", "csv": ".csv", "csv.gz": ".csv.gz"}
#: ``<stem>-est.<ext>``: the estimate file of ``<stem>.<ext>``
OUTPUT_TAG = "-est"
#: the per-file table written beside the outputs
SUMMARY_NAME = "summary.csv"
#: default cap of local worker processes: each holds a whole log and its estimates in memory
#: (until the pipeline is chunked), so a many-core machine is not allowed to run out of memory
MAX_LOCAL_WORKERS = 8


# -- the model, as it travels ----------------------------------------------------------------


@dataclass(frozen=True)
class ModelRef:
    """A model as it travels to worker processes: its spec (the parsed model file) and the file it
    came from (relative URDF paths are resolved against its folder). :meth:`build` rebuilds it,
    once per process."""

    spec: Mapping[str, Any]
    source: str | None = None

    @classmethod
    def of(cls, model: RobotModel | str | Path) -> ModelRef:
        """The reference of a model, a built-in model name or a model file path."""
        if not isinstance(model, RobotModel):
            from castigliano.modelfile import load_model

            model = load_model(model)
        if not model.spec:
            raise InputError(
                "this model was built in code, without a model-file spec: worker processes cannot rebuild it "
                "(run with workers=1, or load it from a model file)",
                parameter="model",
            )
        return cls(spec=dict(model.spec), source=str(Path(model.source).absolute()) if model.source else None)

    def build(self) -> RobotModel:
        import pickle

        key = (pickle.dumps(self.spec), self.source)
        model = _MODELS.get(key)
        if model is None:
            from castigliano.modelfile import model_from_spec

            src = Path(self.source) if self.source else None
            model = model_from_spec(self.spec, base_dir=src.parent if src else None, source=src)
            if len(_MODELS) >= 4:
                _MODELS.clear()
            _MODELS[key] = model
        return model


_MODELS: dict[tuple[bytes, str | None], RobotModel] = {}  # per process: a worker rebuilds a model once


# -- per-file records and the result -----------------------------------------------------------


@dataclass(frozen=True)
class FileOutcome:
    """What happened to one input file: its :class:`FileResult`, or the error that stopped it.

    ``error`` is the exception's class name and ``message`` its text (plain strings: they travel
    back from any worker, whatever the exception's constructor); ``traceback`` is kept for errors
    that are not a :class:`CastiglianoError` (a bug to report, not bad input)."""

    log: str  #: the input path (absolute)
    output: str  #: the estimate file (written when ``ok``)
    seconds: float  #: wall time of this file in its worker
    result: FileResult | None = None
    error: str = ""
    message: str = ""
    traceback: str = ""

    @property
    def ok(self) -> bool:
        return self.result is not None


@dataclass(frozen=True)
class ArchiveResult:
    """Result of :func:`estimate_files`: one :class:`FileOutcome` per input, in input order."""

    files: tuple[FileOutcome, ...]
    methods: tuple[str, ...]
    output_dir: str
    seconds: float  #: wall time of the whole run
    executor: str  #: where the tasks ran, e.g. ``"on 2 local processes"``
    summary_path: str | None = None  #: the ``summary.csv`` written, if any
    notes: tuple[str, ...] = field(default=())

    @property
    def results(self) -> tuple[FileResult, ...]:
        return tuple(f.result for f in self.files if f.result is not None)

    @property
    def failures(self) -> tuple[FileOutcome, ...]:
        return tuple(f for f in self.files if not f.ok)

    @property
    def rows(self) -> int:
        return sum(r.rows for r in self.results)

    def table(self) -> pd.DataFrame:
        """One row per file: ``file`` (its name), ``rows``, ``<method> ok`` (rows with ``ok`` true),
        ``seconds``, ``error`` (class) and ``message``, ``log`` and ``output`` (paths)."""
        recs = []
        for f in self.files:
            rec: dict[str, Any] = {"file": Path(f.log).name, "rows": f.result.rows if f.result else None}
            for m in self.methods:
                rec[f"{m} ok"] = f.result.rows_ok.get(m) if f.result else None
            rec.update(seconds=round(f.seconds, 3), error=f.error, message=f.message, log=f.log, output=f.output)
            recs.append(rec)
        df = pd.DataFrame.from_records(recs)
        for c in ["rows", *(f"{m} ok" for m in self.methods)]:
            df[c] = df[c].astype("Int64")
        return df

    def summary(self) -> str:
        """The table (without paths and messages), the totals, then each failure with its message."""
        df = self.table()
        shown = df.drop(columns=["message", "log", "output"]).astype(object).where(df.notna(), "")
        n_fail = len(self.failures)
        lines = [
            shown.to_string(index=False),
            f"{len(self.files)} files: {len(self.files) - n_fail} estimated ({self.rows} rows), {n_fail} failed; "
            f"{self.seconds:.1f} s {self.executor}; outputs in {self.output_dir}",
        ]
        lines += [f"  failed: {Path(f.log).name}: {f.error}: {f.message}" for f in self.failures]
        lines += [f"  note: {n}" for n in self.notes]
        return "\n".join(lines)


# -- planning: inputs, outputs, refusals -------------------------------------------------------


def _ending(path: Path) -> str | None:
    name = path.name.lower()
    return next((e for e in sorted(LOG_ENDINGS, key=len, reverse=True) if name.endswith(e)), None)


def is_output_name(path: Path) -> bool:
    """Whether ``path`` is named like a file this module writes (``*-est.<ext>``, ``summary.csv``)."""
    e = _ending(path)
    return path.name == SUMMARY_NAME or (e is not None and path.name[: -len(e)].endswith(OUTPUT_TAG))


def expand_inputs(inputs: Iterable[str | Path]) -> tuple[list[Path], list[str]]:
    """Input files: files as given, folders as their log files (``*.parquet``, ``*.pq``, ``*.csv``,
    ``*.csv.gz``; not recursive; sorted by name), skipping there the files named like this module's
    outputs (``*-est.*``, ``summary.csv``: a rerun into the same folder does not estimate its
    estimates). The same file given twice counts once. Returns the files and notes.

    Raises :class:`LogError` for a missing file or an unknown extension, :class:`InputError` when
    no file is found."""
    from castigliano.io import check_table_path

    files: list[Path] = []
    seen: set[Path] = set()
    notes: list[str] = []
    given = [Path(p) for p in inputs]
    for p in given:
        if p.is_dir():
            found = sorted((c for c in p.iterdir() if c.is_file() and _ending(c)), key=lambda c: c.name)
            skipped = [c for c in found if is_output_name(c)]
            if skipped:
                notes.append(
                    f"{p}: skipped {len(skipped)} files named like estimate outputs (*{OUTPUT_TAG}.*, {SUMMARY_NAME})"
                )
            found = [c for c in found if not is_output_name(c)]
            if not found:
                is_bag = (p / "metadata.yaml").is_file()
                bag = " (a ROS 2 bag: convert it with `castigliano import-bag`)" if is_bag else ""
                raise InputError(
                    f"no log files ({', '.join('*' + e for e in LOG_ENDINGS)}) in the folder {str(p)!r}{bag}",
                    parameter="inputs",
                )
        elif p.exists():
            check_table_path(p)
            found = [p]
        else:
            raise LogError("no such file or folder", path=str(p))
        for c in found:
            key = c.resolve()
            if key not in seen:
                seen.add(key)
                files.append(c.absolute())
    if not files:
        raise InputError("no input log given", parameter="inputs")
    return files, notes


def output_path(log: Path, output_dir: Path, fmt: str | None = None) -> Path:
    """``<output_dir>/<stem>-est.<ext>``: the input's format unless ``fmt`` (``parquet``, ``csv``,
    ``csv.gz``) is given."""
    e = _ending(log)
    if e is None:  # pragma: no cover - expand_inputs refused it
        raise LogError("unknown log file extension", path=str(log))
    if fmt is not None and fmt not in FORMATS:
        raise InputError(f"unknown format {fmt!r}; use {', '.join(FORMATS)}", parameter="format")
    ext = FORMATS[fmt] if fmt is not None else log.name[-len(e) :]
    return output_dir / f"{log.name[: -len(e)]}{OUTPUT_TAG}{ext}"


def plan_outputs(
    files: Sequence[Path], output_dir: Path, fmt: str | None = None, *, overwrite_inputs: bool = False
) -> list[Path]:
    """The output of each input, refusing (:class:`InputError`) two inputs with the same output and,
    unless ``overwrite_inputs``, an output or the summary that would overwrite an input."""
    if output_dir.exists() and not output_dir.is_dir():
        raise InputError(f"{str(output_dir)!r} is a file: with several logs the output is a folder", parameter="output")
    if not output_dir.exists() and _ending(output_dir):
        raise InputError(
            f"{str(output_dir)!r} is named like a log file: with several logs the output is a folder",
            parameter="output",
        )
    outs = [output_path(f, output_dir.absolute(), fmt) for f in files]
    by_out: dict[Path, Path] = {}
    for f, o in zip(files, outs, strict=True):
        key = o.resolve()
        if key in by_out:
            raise InputError(
                f"{str(by_out[key])!r} and {str(f)!r} would both be written to {str(o)!r}; "
                "rename one or estimate them into different folders",
                parameter="output",
            )
        by_out[key] = f
    if not overwrite_inputs:
        inputs = {f.resolve(): f for f in files}
        for o in [*outs, output_dir / SUMMARY_NAME]:
            if o.resolve() in inputs:
                raise InputError(
                    f"{str(o)!r} would overwrite the input log {str(inputs[o.resolve()])!r} (pass --force to allow)",
                    parameter="output",
                )
    return outs


# -- the task ------------------------------------------------------------------------------------


def estimate_one(
    log: str, output: str, model: RobotModel | ModelRef, methods: Sequence[str], kwargs: dict
) -> FileOutcome:
    """One file: :func:`estimate_file` timed, any exception caught into the record. The task that
    every executor runs (in this process, a local worker process or a Dask worker)."""
    t0 = time.perf_counter()
    try:
        m = model.build() if isinstance(model, ModelRef) else model
        res = estimate_file(log, output, m, methods, **kwargs)
    except Exception as exc:  # a failed file is recorded and skipped, whatever the cause
        tb = "" if isinstance(exc, CastiglianoError) else traceback.format_exc()
        return FileOutcome(
            log, output, time.perf_counter() - t0, error=type(exc).__name__, message=str(exc), traceback=tb
        )
    return FileOutcome(log, output, time.perf_counter() - t0, result=res)


def _lost(log: str, output: str, exc: BaseException) -> FileOutcome:
    """A task whose worker died or could not run it (e.g. ``BrokenProcessPool``, Dask's ``KilledWorker``)."""
    return FileOutcome(log, output, float("nan"), error=type(exc).__name__, message=str(exc) or repr(exc))


# -- executors -------------------------------------------------------------------------------------


def import_dask() -> Any:
    """``dask.distributed``, or :class:`MissingExtraError` naming the ``dask`` extra."""
    try:
        import dask.distributed as dd
    except ImportError as exc:
        raise MissingExtraError("dask.distributed", "dask") from exc
    return dd


def local_workers(n_files: int, workers: int | None = None) -> int:
    """``workers`` if given (≥ 1), else the CPU count capped at :data:`MAX_LOCAL_WORKERS` and at the files."""
    if workers is not None:
        if int(workers) < 1:
            raise InputError(f"must be at least 1, got {workers}", parameter="workers")
        return int(workers)
    return max(1, min(os.cpu_count() or 1, MAX_LOCAL_WORKERS, n_files))


def _run_local(
    tasks: list[tuple[str, str]], model: RobotModel, args: tuple, n: int, report: Callable[[], None]
) -> dict:
    out: dict[int, FileOutcome] = {}
    if n == 1:  # in this process: the caller's model as it is (debuggers and profilers see everything)
        for i, (log, o) in enumerate(tasks):
            out[i] = estimate_one(log, o, model, *args)
            report()
        return out
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed

    ref = ModelRef.of(model)
    # spawn, not fork: the parent may hold threads (numba, pyarrow, a progress bar)
    with ProcessPoolExecutor(max_workers=n, mp_context=mp.get_context("spawn")) as pool:
        futures = {pool.submit(estimate_one, log, o, ref, *args): i for i, (log, o) in enumerate(tasks)}
        try:
            for fut in as_completed(futures):
                i = futures[fut]
                try:
                    out[i] = fut.result()
                except Exception as exc:  # the worker process died (memory, a crash): this file is lost, not the run
                    out[i] = _lost(*tasks[i], exc)
                report()
        except BaseException:  # Ctrl-C, a failing progress callback: do not start the files still queued
            pool.shutdown(wait=False, cancel_futures=True)
            raise
    return out


def _run_dask(tasks: list[tuple[str, str]], model: RobotModel, args: tuple, scheduler: Any, report: Callable[[], None]):
    dd = import_dask()
    ref = ModelRef.of(model)
    own = not isinstance(scheduler, dd.Client)
    if own:
        try:
            client = dd.Client(scheduler)
        except (OSError, TimeoutError, ValueError) as exc:
            raise InputError(
                f"cannot connect to the Dask scheduler at {scheduler!r}: {exc}", parameter="scheduler"
            ) from exc
    else:
        client = scheduler
    where = f"on the Dask scheduler {client.scheduler.address}"
    out: dict[int, FileOutcome] = {}
    try:
        futures = {
            client.submit(estimate_one, log, o, ref, *args, key=f"castigliano-estimate-{i}-{uuid.uuid4().hex}"): i
            for i, (log, o) in enumerate(tasks)
        }
        for fut in dd.as_completed(futures):
            i = futures[fut]
            try:
                out[i] = fut.result()
            except Exception as exc:  # the task could not run (KilledWorker, a worker without castigliano)
                out[i] = _lost(*tasks[i], exc)
            report()
    finally:
        if own:
            client.close()
    return out, where


def estimate_files(
    inputs: Iterable[str | Path],
    output_dir: str | Path,
    model: RobotModel | str | Path,
    methods: str | Sequence[str] = METHODS,
    *,
    options: SignalOptions | None = None,
    estimator_options: Mapping[str, Any] | None = None,
    odometry: bool = True,
    contacts: str = "check",
    units: str | Mapping[str, str] | None = None,
    check_cutoff: bool = False,
    fmt: str | None = None,
    overwrite_inputs: bool = False,
    scheduler: Any = None,
    workers: int | None = None,
    progress: Callable[[int, int], None] | None = None,
    write_summary: bool = True,
) -> ArchiveResult:
    """Estimate many logs, one :func:`estimate_file` task per file; a file that fails is recorded
    (:class:`FileOutcome` with its error) and the others go on.

    ``inputs``: log files and folders (:func:`expand_inputs`); outputs are ``<stem>-est.<ext>`` in
    ``output_dir`` (:func:`output_path`; ``fmt`` forces ``parquet``, ``csv`` or ``csv.gz``), and the
    table of :meth:`ArchiveResult.table` as ``summary.csv`` there (``write_summary``). ``model``:
    a model, a built-in name or a model file. The estimation options are :func:`estimate_file`'s.

    Where the tasks run: ``scheduler`` (a Dask scheduler address such as ``"tcp://host:8786"``, or a
    ``dask.distributed.Client``) runs them on that cluster; else ``workers`` local processes
    (:func:`local_workers`; ``1``: in this process). ``progress(done, total)``: files done.

    Raises, before any file is estimated: :class:`InputError` / :class:`LogError` for refused inputs
    or outputs (see :func:`plan_outputs`), methods or options, :class:`MissingExtraError` when
    ``scheduler`` is given without the ``dask`` extra."""
    meths = parse_methods(methods)
    check_options(meths, estimator_options)
    if contacts not in CONTACT_POLICIES:
        raise InputError(f"must be one of {', '.join(CONTACT_POLICIES)}, got {contacts!r}", parameter="contacts")
    if scheduler is not None and workers is not None:
        raise InputError(
            "the workers of a Dask cluster are the cluster's: give a scheduler or workers", parameter="workers"
        )
    if scheduler is not None:
        import_dask()  # the missing extra is said before the model is loaded or a file is looked at
    if not isinstance(model, RobotModel):
        from castigliano.modelfile import load_model

        model = load_model(model)
    files, notes = expand_inputs(inputs)
    out_dir = Path(output_dir)
    outs = plan_outputs(files, out_dir, fmt, overwrite_inputs=overwrite_inputs)
    tasks = [(str(f), str(o)) for f, o in zip(files, outs, strict=True)]
    kwargs = dict(
        options=options,
        estimator_options=dict(estimator_options) if estimator_options else None,
        odometry=odometry,
        contacts=contacts,
        units=units,
        check_cutoff=check_cutoff,
    )
    args = (meths, kwargs)
    out_dir.mkdir(parents=True, exist_ok=True)
    count = [0]

    def report() -> None:
        count[0] += 1
        if progress is not None:
            progress(count[0], len(tasks))

    t0 = time.perf_counter()
    if scheduler is not None:
        done, where = _run_dask(tasks, model, args, scheduler, report)
    else:
        n = min(local_workers(len(tasks), workers), len(tasks))
        done = _run_local(tasks, model, args, n, report)
        where = "in this process" if n == 1 else f"on {n} local processes"
    res = ArchiveResult(
        files=tuple(done[i] for i in range(len(tasks))),
        methods=meths,
        output_dir=str(out_dir.absolute()),
        seconds=time.perf_counter() - t0,
        executor=where,
        notes=tuple(notes),
    )
    if write_summary:
        from castigliano.io import write_table

        path = write_table(res.table(), out_dir / SUMMARY_NAME)
        res = replace(res, summary_path=str(path))
    return res
