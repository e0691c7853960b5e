"""Log tables: reading, writing and validation against the schema of ``docs/log-format.md``.

>>> df = read_log("walk.parquet")              # CSV (.csv, .csv.gz) or Parquet (.parquet, .pq)
>>> info = validate_log(df, model)             # LogError naming the column and row if bad
>>> info.rate, info.has_velocities, info.warnings

Every failure on bad input is a :class:`~castigliano.errors.LogError` carrying ``path``,
``column`` and ``row`` (0-based data row, header not counted); no pandas or numpy exception
escapes for a bad file or a bad table.
"""

from __future__ import annotations

import csv
import difflib
import gzip
import itertools
import math
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from castigliano.errors import LogError
from castigliano.imu import GYRO_LIMIT, IMU_COLUMNS
from castigliano.model import RobotModel

#: file name endings read and written by :func:`read_log` / :func:`write_table`
SUPPORTED_EXTENSIONS: tuple[str, ...] = (".csv", ".csv.gz", ".parquet", ".pq")

#: column groups whose values must be numbers (everything else, e.g. ``phase``, is carried as is)
NUMERIC_PREFIXES: tuple[str, ...] = ("q.", "qd.", "qdd.", "motor.", "base.", "contact.", "imu.", "meas.", "true.")

#: default longest run of consecutive NaN samples bridged (interpolated and flagged) in a used column
DEFAULT_MAX_NAN_GAP = 3

_TWO_PI = 2.0 * math.pi
_DEGREE_LIMIT = _TWO_PI * 1.1  # |angle| above this looks like degrees
_IRREGULAR = 0.10  # relative deviation of a time step from the median that counts as irregular
MIN_RATE = 5.0  # [Hz] below this the log's time is almost surely not in seconds (gait logs: 50-2000 Hz)

#: a time step longer than this many median steps is a hole: the log is split into segments there
#: (docs/log-format.md, "Holes in time"); shorter irregular steps only warn
SEGMENT_GAP_STEPS = 5.0
#: spike detection (Hampel): half window [samples], threshold [robust sigmas], floor [fraction of the
#: column's robust range] (docs/log-format.md, "Spikes")
SPIKE_HALF_WINDOW = 5
SPIKE_SIGMAS = 8.0
SPIKE_RANGE_FLOOR = 0.1
SPIKE_STEP_FACTOR = 5.0
#: a column with more outlier rows than this fraction is refused (a broken sensor, not a glitch)
SPIKE_MAX_FRACTION = 0.01

#: first name parts of the columns an estimate table adds (they are never suggested as a log column)
ESTIMATE_PREFIXES = ("energy", "energy_linear", "energy_exact", "pinv", "fused", "nlp")

#: unit names accepted by a units declaration, and their factor to SI (``"g"``: the model's gravity)
UNIT_FACTORS: dict[str, float] = {
    "rad": 1.0, "deg": math.pi / 180.0, "m": 1.0, "cm": 1e-2, "mm": 1e-3, "s": 1.0, "ms": 1e-3,
    "rad/s": 1.0, "deg/s": math.pi / 180.0, "rad/s2": 1.0, "rad/s^2": 1.0, "deg/s2": math.pi / 180.0,
    "deg/s^2": math.pi / 180.0, "m/s2": 1.0, "m/s^2": 1.0, "g": 9.81, "N": 1.0, "Nm": 1.0, "N.m": 1.0,
    "1": 1.0, "": 1.0,
}  # fmt: skip
_PANDAS_MAJOR = int(pd.__version__.split(".")[0])


def is_numeric_column(name: str) -> bool:
    """Whether the schema requires column ``name`` to hold numbers (``time`` and the
    ``q. qd. qdd. motor. base. contact. imu. meas. true.`` groups)."""
    return name == "time" or name.startswith(NUMERIC_PREFIXES)


# -- file formats ----------------------------------------------------------------------------


def check_table_path(path: str | Path) -> Path:
    """Refuse an unsupported file name before any long work is done (``LogError`` names it)."""
    p = Path(path)
    _format(p)
    return p


def _format(path: Path) -> str:
    name = path.name.lower()
    if name.endswith(".csv.gz"):
        return "csv.gz"
    if name.endswith(".csv"):
        return "csv"
    if name.endswith((".parquet", ".pq")):
        return "parquet"
    bag = " (a ROS 2 bag: convert it with `castigliano import-bag`)" if name.endswith((".mcap", ".db3")) else ""
    raise LogError(
        f"unknown log file extension {''.join(path.suffixes) or '(none)'!r}; supported: "
        + ", ".join(SUPPORTED_EXTENSIONS) + bag,
        path=str(path),
    )


def _check_names(names: Sequence[object], path: str) -> list[str]:
    """Column names as stripped strings; LogError on empty or duplicated names."""
    out: list[str] = []
    seen: dict[str, int] = {}
    for i, raw in enumerate(names):
        name = str(raw).strip()
        if not name:
            hint = " (a pandas index written without index=False?)" if i == 0 else ""
            raise LogError(f"column {i + 1} of the header has no name{hint}", path=path)
        if name in seen:
            raise LogError(
                f"duplicated column name (columns {seen[name] + 1} and {i + 1} of the header)", column=name, path=path
            )
        seen[name] = i
        out.append(name)
    return out


def _csv_header(path: Path, compressed: bool) -> list[str]:
    """The raw header row (pandas would silently rename duplicates to ``x.1``)."""
    opener = gzip.open if compressed else open
    try:
        with opener(path, "rt", encoding="utf-8-sig", newline="") as fh:  # type: ignore[operator]
            header = next(csv.reader(fh), None)
    except (OSError, UnicodeDecodeError, EOFError, csv.Error) as exc:
        raise LogError(f"cannot read the file: {exc}", path=str(path)) from exc
    if not header or all(not h.strip() for h in header):
        raise LogError("empty log: no header row", path=str(path))
    return header


def _first_bad_value(values: pd.Series) -> tuple[int, object] | None:
    """Row and value of the first entry that is neither a number nor missing."""
    coerced = pd.to_numeric(values, errors="coerce")
    bad = np.flatnonzero(np.asarray(coerced.isna()) & np.asarray(values.notna()))
    if bad.size == 0:
        return None
    i = int(bad[0])
    return i, values.iloc[i]


def _to_float(series: pd.Series, column: str, path: str | None) -> np.ndarray:
    """A column as a float64 array; LogError naming the first non-numeric row and value."""
    dtype = series.dtype
    if pd.api.types.is_bool_dtype(dtype) or pd.api.types.is_numeric_dtype(dtype):
        try:
            return series.to_numpy(dtype=np.float64, na_value=np.nan)
        except (TypeError, ValueError):  # pragma: no cover - exotic extension dtypes
            pass
    if pd.api.types.is_datetime64_any_dtype(dtype) or pd.api.types.is_timedelta64_dtype(dtype):
        raise LogError(
            f"must hold numbers in SI units (seconds for time), got {dtype} values", column=column, path=path
        )
    bad = _first_bad_value(series)
    if bad is not None:
        row, value = bad
        raise LogError(f"non-numeric value {value!r}", column=column, row=row, path=path)
    try:
        return pd.to_numeric(series, errors="coerce").to_numpy(dtype=np.float64, na_value=np.nan)
    except (TypeError, ValueError) as exc:  # pragma: no cover - defensive
        raise LogError(f"cannot convert to numbers: {exc}", column=column, path=path) from exc


def coerce_numeric(df: pd.DataFrame, *, path: str | None = None) -> pd.DataFrame:
    """A copy of ``df`` whose schema columns (:func:`is_numeric_column`) are float64.

    Raises :class:`LogError` naming the first non-numeric value (column, row)."""
    names = _check_names(list(df.columns), path or "")
    out = df.copy()
    out.columns = names
    for name in names:
        if is_numeric_column(name) and out[name].dtype != np.float64:
            out[name] = _to_float(out[name], name, path)
    return out


def _read_csv(path: Path, compressed: bool) -> pd.DataFrame:
    where = str(path)
    names = _check_names(_csv_header(path, compressed), where)
    numeric = [n for n in names if is_numeric_column(n)]
    kw: dict[str, object] = {"header": 0, "names": names, "index_col": False, "skipinitialspace": True}
    if _PANDAS_MAJOR < 3:
        kw["float_precision"] = "round_trip"  # pandas 3's default parser is already exact
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", pd.errors.ParserWarning)
            try:
                df = pd.read_csv(path, dtype=dict.fromkeys(numeric, "float64"), **kw)  # type: ignore[arg-type]
            except ValueError as exc:
                if isinstance(exc, pd.errors.ParserError):
                    raise
                # a non-numeric entry: read the numeric columns as text to say where it is
                df = pd.read_csv(path, dtype=dict.fromkeys(numeric, str), **kw)  # type: ignore[arg-type]
                for name in numeric:
                    bad = _first_bad_value(df[name])
                    if bad is not None:
                        raise LogError(f"non-numeric value {bad[1]!r}", column=name, row=bad[0], path=where) from None
                raise LogError(f"cannot parse the numbers: {exc}", path=where) from exc
    except LogError:
        raise
    except pd.errors.EmptyDataError as exc:
        raise LogError("empty log: no header row", path=where) from exc
    except pd.errors.ParserWarning as exc:
        raise LogError("a row has more fields than the header", path=where) from exc
    except pd.errors.ParserError as exc:
        msg = " ".join(str(exc).split())
        row = None
        marker = "in line "
        if marker in msg:
            digits = msg.split(marker, 1)[1].split(",")[0].strip()
            row = int(digits) - 2 if digits.isdigit() else None
        raise LogError(f"malformed CSV: {msg}", row=row, path=where) from exc
    except (OSError, UnicodeDecodeError, EOFError) as exc:
        raise LogError(f"cannot read the file: {exc}", path=where) from exc
    except Exception as exc:  # any other reader failure on a corrupt file
        raise LogError(f"cannot read the file: {type(exc).__name__}: {exc}", path=where) from exc
    if not compressed and len(df) > 1 and not _ends_with_newline(path):
        # a log cut while being written stops inside its last value ("0.0859..." read as "0.0"): drop it
        df = df.iloc[:-1].copy()
        df.attrs["notes"] = [
            f"the last line of {path.name} has no line end: the file may have been cut inside that row, "
            f"which was dropped ({len(df)} rows kept)"
        ]
    return df


def _ends_with_newline(path: Path) -> bool:
    try:
        with open(path, "rb") as f:
            f.seek(0, 2)
            if f.tell() == 0:
                return True
            f.seek(-1, 2)
            return f.read(1) in (b"\n", b"\r")
    except OSError:
        return True


def _read_parquet(path: Path) -> pd.DataFrame:
    where = str(path)
    try:
        import pyarrow.parquet as pq

        schema = pq.read_schema(path)
        _check_names(schema.names, where)
        df = pq.read_table(path).to_pandas()
    except LogError:
        raise
    except Exception as exc:  # pyarrow raises ArrowInvalid, OSError, ... on a corrupt file
        raise LogError(f"cannot read the Parquet file: {type(exc).__name__}: {exc}", path=where) from exc
    if not isinstance(df.index, pd.RangeIndex):
        # a named index (pandas wrote `time` as the index) is a column of the log; an unnamed one is not
        named = [n for n in df.index.names if n is not None and n not in df.columns]
        df = df.reset_index(drop=not named)
    return coerce_numeric(df, path=where)


def parse_units(spec: str | Mapping[str, str] | None) -> dict[str, str]:
    """A units declaration as ``{column or group: unit}``: ``"q=deg,base.x=mm"`` or a mapping.

    A key is a column (``base.x``) or a group prefix without its dot (``q`` for every ``q.*``
    column, ``imu.acc`` for ``imu.acc_*``); a unit is a key of :data:`UNIT_FACTORS`.

    Raises:
        InputError: a malformed item or an unknown unit.
    """
    from castigliano.errors import InputError

    if spec is None:
        return {}
    if isinstance(spec, str):
        items: dict[str, str] = {}
        for part in (p.strip() for p in spec.split(",")):
            if not part:
                continue
            key, sep, unit = part.partition("=")
            if not sep or not key.strip():
                raise InputError(f"a units item is column=unit (e.g. q=deg,base.x=mm), got {part!r}", parameter="units")
            items[key.strip()] = unit.strip()
    elif isinstance(spec, Mapping):
        items = {str(k).strip(): str(v).strip() for k, v in spec.items()}
    else:
        raise InputError(f"must be 'column=unit,...' or a mapping, got {type(spec).__name__}", parameter="units")
    for key, unit in items.items():
        if unit not in UNIT_FACTORS:
            raise InputError(
                f"unknown unit {unit!r} for {key!r}; known: {', '.join(u for u in UNIT_FACTORS if u)}",
                parameter="units",
            )
    return items


def _unit_targets(key: str, columns: Sequence[str]) -> list[str]:
    if key in columns:
        return [key]
    return [c for c in columns if c.startswith(key + ".") or c.startswith(key + "_")]


def apply_units(df: pd.DataFrame, units: str | Mapping[str, str] | None, *, gravity: float = 9.81) -> pd.DataFrame:
    """``df`` with the declared columns converted to SI (``parse_units``); the declaration is
    recorded in ``df.attrs["units"]`` and a note in ``df.attrs["notes"]``. Only schema (numeric)
    columns are converted; ``contact.*`` flags never are.

    Raises:
        InputError: a bad declaration, or a key that matches no column of the log.
    """
    from castigliano.errors import InputError

    decl = parse_units(units)
    if not decl:
        return df
    out = df.copy()
    out.attrs = dict(df.attrs)
    cols = [str(c) for c in out.columns]
    done: dict[str, str] = dict(out.attrs.get("units", {}))
    for key, unit in decl.items():
        targets = [c for c in _unit_targets(key, cols) if is_numeric_column(c) and not c.startswith("contact.")]
        if not targets:
            raise InputError(f"the units declaration names {key!r}, which matches no numeric column of the log",
                             parameter="units")  # fmt: skip
        factor = gravity if unit == "g" else UNIT_FACTORS[unit]
        for c in targets:
            if c in done and done[c] != unit:
                raise InputError(f"column {c!r} declared in {done[c]!r} and in {unit!r}", parameter="units")
            if c not in done:
                out[c] = _to_float(out[c], c, None) * factor
                done[c] = unit
    out.attrs["units"] = done
    converted = sorted({u for u in done.values() if u not in ("rad", "m", "s", "rad/s", "m/s2", "m/s^2", "N", "1", "")})
    out.attrs["notes"] = [*out.attrs.get("notes", []), f"declared units converted to SI: {_units_text(done)}"] if (
        converted) else list(out.attrs.get("notes", []))  # fmt: skip
    return out


def _units_text(done: Mapping[str, str]) -> str:
    by_unit: dict[str, list[str]] = {}
    for c, u in done.items():
        by_unit.setdefault(u, []).append(c)
    return "; ".join(f"{u}: {', '.join(cs[:4])}{' ...' if len(cs) > 4 else ''}" for u, cs in by_unit.items())


def _parquet_units(path: Path) -> dict[str, str]:
    """Units declared in the Parquet schema's field metadata (key ``unit``)."""
    import pyarrow.parquet as pq

    out: dict[str, str] = {}
    for f in pq.read_schema(path):
        meta = f.metadata or {}
        unit = meta.get(b"unit", meta.get(b"units"))
        if unit is not None:
            out[str(f.name).strip()] = unit.decode("utf-8", "replace").strip()
    return out


def read_log(
    path: str | Path,
    *,
    units: str | Mapping[str, str] | None = None,
    gravity: float = 9.81,
    model: RobotModel | str | None = None,
    mapping: Any = None,
) -> pd.DataFrame:
    """Read a log table (CSV, gzipped CSV or Parquet, chosen by the file name's ending), or a ROS 2
    bag (a rosbag2 directory, ``.mcap``, ``.db3``: :func:`castigliano.rosbag.read_bag` with ``model``
    and ``mapping``, whose names make the columns).

    Schema columns (``time``, ``q.*``, ``base.*``, ... see :data:`NUMERIC_PREFIXES`) come back as
    float64, other columns as read. Missing entries (empty, ``nan``, ``NA``) are NaN; whether
    they are acceptable is :func:`validate_log`'s business.

    Units: a declaration ``units`` (``"q=deg,base.x=mm"``, :func:`parse_units`) and, for
    Parquet, the field metadata ``unit`` of each column (e.g. ``unit=deg``) are converted to SI
    on read (:func:`apply_units`, ``gravity`` for ``g``); the argument wins over the metadata.

    Raises:
        LogError: unreadable file, unknown extension, empty or duplicated column names,
            non-numeric value in a schema column (its row and value), no data rows.
        InputError: a bad units declaration.
    """
    p = Path(path)
    from castigliano.rosbag import is_bag

    if is_bag(p):
        if model is None:
            raise LogError("a ROS 2 bag's columns are named after the model's joints and contacts: convert it with "
                           "`castigliano import-bag BAG -o log.parquet --model M`, or pass read_log(path, model=...)",
                           path=str(p))  # fmt: skip
        from castigliano.rosbag import read_bag

        decl = parse_units(units)
        df = read_bag(p, model, mapping)
        return apply_units(df, decl, gravity=gravity) if decl else df
    kind = _format(p)
    if not p.is_file():
        raise LogError("no such file" if not p.exists() else "not a file", path=str(p))
    decl = parse_units(units)  # refuse a bad declaration before reading
    df = _read_parquet(p) if kind == "parquet" else _read_csv(p, compressed=kind == "csv.gz")
    if len(df.columns) == 0:
        raise LogError("empty log: no columns", path=str(p))
    if len(df) == 0:
        raise LogError("empty log: no data rows", path=str(p))
    if kind == "parquet":
        try:
            meta = {c: u for c, u in _parquet_units(p).items() if c in df.columns and c not in decl}
        except Exception:  # pragma: no cover - the schema was read above
            meta = {}
        bad = {c: u for c, u in meta.items() if u not in UNIT_FACTORS}
        if bad:
            c, u = next(iter(bad.items()))
            raise LogError(f"unknown unit {u!r} in the Parquet field metadata; known: "
                           + ", ".join(k for k in UNIT_FACTORS if k), column=c, path=str(p))  # fmt: skip
        decl = {**meta, **decl}
    if decl:
        df = apply_units(df, decl, gravity=gravity)
    return df


# -- logs in row windows (the chunked pipeline) -----------------------------------------------------

#: rows per Parquet row group written by castigliano: a reader of windows never decodes more at once
ROW_GROUP_ROWS = 65_536


def dictionary_columns(schema: Any) -> list[str]:
    """The columns castigliano writes to Parquet with dictionary encoding: all but the floating-point
    ones. A float column of measurements rarely repeats a value, and trying a dictionary on it first
    made the write ~3x slower (0.72 against 0.22 s of CPU for 2 min of a 1 kHz estimate table,
    134 columns; ``benchmarks/long_log.py`` prints it) for files ~20 % smaller and reads about as
    fast; flags, statuses and labels keep theirs."""
    import pyarrow as pa

    return [f.name for f in schema if not pa.types.is_floating(f.type)]


def parquet_writer(path: str | Path, schema: Any) -> Any:
    """The ``pyarrow.parquet.ParquetWriter`` every castigliano table and staged log is written with
    (:func:`dictionary_columns`); pieces go in with ``row_group_size=ROW_GROUP_ROWS``."""
    import pyarrow.parquet as pq

    return pq.ParquetWriter(path, schema, use_dictionary=dictionary_columns(schema))


def prefetched(items: Any, depth: int = 2) -> Any:
    """Iterate ``items`` (e.g. pyarrow's record batches) in a background thread, ``depth`` ahead, so
    that decoding the next ones overlaps the work on the current one (pyarrow and castigliano's
    compiled loops release the GIL). The thread's exception is raised here; leaving the loop early
    stops the thread."""
    import queue
    import threading

    q: queue.Queue[tuple[Any, BaseException | None]] = queue.Queue(maxsize=max(1, depth))
    stop = threading.Event()
    end = object()

    def put(item: Any, exc: BaseException | None = None) -> bool:
        while not stop.is_set():
            try:
                q.put((item, exc), timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def run() -> None:
        try:
            for x in items:
                if not put(x):
                    return
            put(end)
        except BaseException as exc:  # forwarded to the consumer
            put(end, exc)

    thread = threading.Thread(target=run, name="castigliano-prefetch", daemon=True)
    thread.start()
    try:
        while True:
            x, exc = q.get()
            if x is end:
                if exc is not None:
                    raise exc
                return
            yield x
    finally:
        stop.set()


class BatchWindows:
    """Rows ``[a, b)`` of a stream of pyarrow record batches as a pyarrow table. Windows come in order
    (``a`` never decreases; they may overlap); the batches before ``a`` are released."""

    def __init__(self, batches: Any) -> None:
        self._iter = iter(batches)
        self._batches: list[Any] = []  # record batches held, the first starting at row self._start
        self._start = 0
        self._end = 0

    def read(self, a: int, b: int) -> Any:
        import pyarrow as pa

        if a < self._start:
            raise ValueError(f"windows must come in order: row {a} was released")
        while self._end < b:
            try:
                batch = next(self._iter)
            except StopIteration:
                break
            self._batches.append(batch)
            self._end += batch.num_rows
        while self._batches and self._start + self._batches[0].num_rows <= a:  # release rows before a
            self._start += self._batches.pop(0).num_rows
        return pa.Table.from_batches(self._batches).slice(a - self._start, b - a)


class LogWindows:
    """Rows ``[a, b)`` of a Parquet log, read in increasing windows without holding the file.

    The rows go through :func:`read_log`'s conversions (float64 schema columns, a named index as a
    column, declared and Parquet-metadata units). Windows must come in order (``a`` never
    decreases); the reader keeps the record batches from the current ``a`` on. A file written with
    large row groups is decoded one row group at a time (pyarrow), which bounds memory by the
    largest row group (castigliano writes :data:`ROW_GROUP_ROWS`).
    """

    def __init__(self, path: str | Path, *, units: str | Mapping[str, str] | None = None, gravity: float = 9.81,
                 batch_rows: int = 16_384) -> None:  # fmt: skip
        import pyarrow.parquet as pq

        self.path = Path(path)
        where = str(self.path)
        try:
            self._file = pq.ParquetFile(self.path, pre_buffer=False, buffer_size=1 << 20)
            _check_names(self._file.schema_arrow.names, where)
        except LogError:
            raise
        except Exception as exc:
            raise LogError(f"cannot read the Parquet file: {type(exc).__name__}: {exc}", path=where) from exc
        self.n_rows = int(self._file.metadata.num_rows)
        self.columns = [str(c).strip() for c in self._file.schema_arrow.names]
        decl = parse_units(units)
        meta = {c: u for c, u in _parquet_units(self.path).items() if c in self.columns and c not in decl}
        bad = {c: u for c, u in meta.items() if u not in UNIT_FACTORS}
        if bad:
            c, u = next(iter(bad.items()))
            raise LogError(f"unknown unit {u!r} in the Parquet field metadata; known: "
                           + ", ".join(k for k in UNIT_FACTORS if k), column=c, path=where)  # fmt: skip
        self._units = {**meta, **decl}
        self._gravity = gravity
        self._rows = BatchWindows(self._file.iter_batches(batch_size=batch_rows, use_threads=False))

    def column(self, name: str) -> np.ndarray:
        """One whole column as float64 (e.g. ``time``, for the global sample rate)."""
        import pyarrow.parquet as pq

        if name not in self.columns:
            raise LogError(f"missing required column {name!r}", column=name, path=str(self.path))
        raw = pq.read_table(self.path, columns=[name]).column(0).to_pandas()
        return _to_float(raw, name, str(self.path))

    def read(self, a: int, b: int) -> pd.DataFrame:
        """Rows ``a:b`` as a log table (index ``0..b-a-1``); row numbers in errors are the file's."""
        df = self._rows.read(a, b).to_pandas()
        if not isinstance(df.index, pd.RangeIndex):
            named = [n for n in df.index.names if n is not None and n not in df.columns]
            df = df.reset_index(drop=not named)
        df.index = pd.RangeIndex(b - a)
        try:
            df = coerce_numeric(df, path=str(self.path))
        except LogError as exc:  # the file's row, not the window's
            raise LogError(exc.detail, column=exc.column, row=None if exc.row is None else exc.row + a,
                           path=str(self.path)) from exc  # fmt: skip
        if self._units:
            df = apply_units(df, self._units, gravity=self._gravity)
        return df


class TableWriter:
    """Write an estimate table in pieces (Parquet row groups or CSV blocks) to ``path``; the first
    piece fixes the columns and their types. Use as a context manager."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._kind = _format(self.path)
        self._writer: Any = None
        self._schema: Any = None
        self.rows = 0

    def __enter__(self) -> TableWriter:
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise LogError(f"cannot create the directory: {exc}", path=str(self.path)) from exc
        return self

    def write(self, df: pd.DataFrame) -> None:
        import pyarrow as pa

        _check_names(list(df.columns), str(self.path))
        try:
            if self._kind == "parquet":
                table = pa.Table.from_pandas(df, schema=self._schema, preserve_index=False)
                if self._writer is None:
                    self._schema = table.schema
                    self._writer = parquet_writer(self.path, self._schema)
                self._writer.write_table(table, row_group_size=ROW_GROUP_ROWS)
            else:
                import pyarrow.csv as pacsv

                table = pa.Table.from_pandas(df, schema=self._schema, preserve_index=False)
                if self._writer is None:
                    self._schema = table.schema
                    sink = (pa.CompressedOutputStream(str(self.path), "gzip") if self._kind == "csv.gz"
                            else pa.OSFile(str(self.path), "wb"))  # fmt: skip
                    self._sink = sink
                    self._writer = pacsv.CSVWriter(sink, self._schema)
                self._writer.write_table(table)
        except OSError as exc:
            raise LogError(f"cannot write the file: {exc}", path=str(self.path)) from exc
        self.rows += len(df)

    def __exit__(self, *exc: object) -> None:
        if self._writer is not None:
            self._writer.close()
            if getattr(self, "_sink", None) is not None:
                self._sink.close()


def csv_to_parquet(path: str | Path, out: str | Path, *, chunk_rows: int = ROW_GROUP_ROWS) -> list[str]:
    """Convert a CSV log to Parquet in chunks (bounded memory) with :func:`read_log`'s parsing rules;
    returns its notes. A file that does not parse is read whole by :func:`read_log`, whose error
    names the row and column."""
    p = Path(path)
    kind = _format(p)
    if not p.is_file():
        raise LogError("no such file" if not p.exists() else "not a file", path=str(p))
    compressed = kind == "csv.gz"
    names = _check_names(_csv_header(p, compressed), str(p))
    numeric = [n for n in names if is_numeric_column(n)]
    kw: dict[str, object] = {"header": 0, "names": names, "index_col": False, "skipinitialspace": True}
    if _PANDAS_MAJOR < 3:
        kw["float_precision"] = "round_trip"
    notes: list[str] = []
    writer = None
    rows = 0
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", pd.errors.ParserWarning)
            dtypes = dict.fromkeys(numeric, "float64")
            reader = pd.read_csv(p, dtype=dtypes, chunksize=chunk_rows, **kw)  # type: ignore[call-overload]
            pending = None
            for chunk in reader:
                if pending is not None:
                    writer = _write_piece(writer, pending, out)
                    rows += len(pending)
                pending = chunk
            if pending is not None:
                if not compressed and rows + len(pending) > 1 and not _ends_with_newline(p):
                    pending = pending.iloc[:-1]
                    notes.append(
                        f"the last line of {p.name} has no line end: the file may have been cut inside that row, "
                        f"which was dropped ({rows + len(pending)} rows kept)"
                    )
                writer = _write_piece(writer, pending, out)
                rows += len(pending)
    except Exception:
        if writer is not None:
            writer.close()
        read_log(p)  # raises the precise LogError
        raise
    if writer is None:
        raise LogError("empty log: no data rows", path=str(p))
    writer.close()
    return notes


def _write_piece(writer: Any, df: pd.DataFrame, out: str | Path) -> Any:
    import pyarrow as pa

    table = pa.Table.from_pandas(df, preserve_index=False, schema=None if writer is None else writer.schema)
    if writer is None:
        writer = parquet_writer(out, table.schema)
    writer.write_table(table, row_group_size=ROW_GROUP_ROWS)
    return writer


def write_table(df: pd.DataFrame, path: str | Path) -> Path:
    """Write ``df`` as CSV (``.csv``, ``.csv.gz``) or Parquet (``.parquet``, ``.pq``); parent
    directories are created. Floats are written exactly: CSV uses the shortest decimal that
    reads back to the same float64 (at most 17 significant digits), NaN as an empty field.
    The index is not written. Returns the path."""
    p = Path(path)
    kind = _format(p)
    where = str(p)
    _check_names(list(df.columns), where)
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise LogError(f"cannot create the directory: {exc}", path=where) from exc
    try:
        if kind == "parquet":
            import pyarrow as pa
            import pyarrow.parquet as pq

            table = pa.Table.from_pandas(df, preserve_index=False)
            pq.write_table(table, p, row_group_size=ROW_GROUP_ROWS, use_dictionary=dictionary_columns(table.schema))
        else:
            _write_csv(df, p, compressed=kind == "csv.gz")
    except OSError as exc:
        raise LogError(f"cannot write the file: {exc}", path=where) from exc
    return p


def _write_csv(df: pd.DataFrame, path: Path, compressed: bool) -> None:
    import pyarrow as pa
    import pyarrow.csv as pacsv

    try:
        table = pa.Table.from_pandas(df, preserve_index=False)
    except (pa.ArrowException, TypeError, ValueError):  # mixed object columns: let pandas format them
        df.to_csv(path, index=False, float_format="%.17g", compression="gzip" if compressed else None)
        return
    if compressed:
        with pa.CompressedOutputStream(str(path), "gzip") as out:
            pacsv.write_csv(table, out)
    else:
        pacsv.write_csv(table, str(path))


# -- schema ----------------------------------------------------------------------------------

_OPTIONAL_GROUPS = (
    "velocities",
    "accelerations",
    "base_position",
    "contact_flags",
    "unmeasured_positions",
    "imu",
    "motor_encoders",
    "measured_wrenches",
    "measured_torques",
    "ground_truth",
)
#: groups :func:`castigliano.signals.prepare` uses only when every column is present
USED_GROUPS = ("velocities", "accelerations", "base_position", "contact_flags", "unmeasured_positions", "imu")
SPATIAL_POSE = ("base.x", "base.y", "base.z", "base.qx", "base.qy", "base.qz", "base.qw")


@dataclass(frozen=True)
class LogSchema:
    """The columns of a log for one model (``docs/log-format.md``).

    Attributes:
        base: ``"planar"`` or ``"spatial"``.
        joints: every joint, in the model's (Pinocchio) order.
        encoder_joints: joints whose position is measured (``q.<joint>`` required).
        unmeasured_joints: compliant joints declared ``encoder = false`` (taken at zero when
            their ``q.<joint>`` is absent).
        angle_joints: joints whose ``q`` is a bounded revolute angle (checked for degrees).
        contacts: contact names.
        components: wrench components (``Fx, Fz, My`` planar).
        required: the columns a log must have.
        optional: optional column groups, ``{group: columns}``; see :data:`USED_GROUPS`.
    """

    base: str
    joints: tuple[str, ...]
    encoder_joints: tuple[str, ...]
    unmeasured_joints: tuple[str, ...]
    angle_joints: tuple[str, ...]
    contacts: tuple[str, ...]
    components: tuple[str, ...]
    elements: tuple[str, ...]
    required: tuple[str, ...]
    optional: Mapping[str, tuple[str, ...]] = field(repr=False)

    @classmethod
    def for_model(cls, model: RobotModel) -> LogSchema:
        """The schema of ``model``'s logs."""
        unmeasured = tuple(e.joint for e in model.elements if not e.encoder)
        encoder = tuple(j for j in model.joint_names if j not in unmeasured)
        angles = []
        for j in model.joint_names:
            jm = model.pin.joints[model.pin.getJointId(j)]
            if jm.shortname() in ("JointModelRX", "JointModelRY", "JointModelRZ", "JointModelRevoluteUnaligned"):
                angles.append(j)
        contacts = model.contact_names
        comps = model.wrench_components
        elements = model.element_names
        if model.base == "planar":
            base_req: tuple[str, ...] = ("base.pitch",)
            base_pos: tuple[str, ...] = ("base.x", "base.z")
            true_base = ("true.base.x", "true.base.z", "true.base.pitch")
        else:
            base_req, base_pos = SPATIAL_POSE, ()
            true_base = tuple("true." + c for c in SPATIAL_POSE)
        optional = {
            "velocities": tuple(f"qd.{j}" for j in encoder),
            "accelerations": tuple(f"qdd.{j}" for j in encoder),
            "base_position": base_pos,
            "contact_flags": tuple(f"contact.{c}" for c in contacts),
            "unmeasured_positions": tuple(f"q.{j}" for j in unmeasured),
            "imu": IMU_COLUMNS[model.base],
            "motor_encoders": tuple(f"motor.{e.joint}" for e in model.elements if e.encoder),
            "measured_wrenches": tuple(f"meas.{c}.{k}" for c in contacts for k in comps),
            "measured_torques": tuple(f"meas.tau.{e}" for e in elements),
            "ground_truth": (
                *(f"true.q.{j}" for j in model.joint_names),
                *true_base,
                *(f"true.{c}.{k}" for c in contacts for k in comps),
                *(f"true.tau.{e}" for e in elements),
                *(f"true.defl.{e}" for e in elements),
                *(f"true.damp.{e}" for e in elements),
                *(f"true.fric.{e}" for e in elements),
                *(f"true.contact.{c}" for c in contacts),
                "phase",
            ),
        }
        required = ("time", *(f"q.{j}" for j in encoder), *base_req)
        return cls(model.base, model.joint_names, encoder, unmeasured, tuple(angles), contacts, comps, elements,
                   required, optional)  # fmt: skip

    @property
    def known_columns(self) -> tuple[str, ...]:
        """Every column the schema names (required first, then the optional groups)."""
        cols = list(self.required)
        for group in _OPTIONAL_GROUPS:
            cols.extend(self.optional[group])
        return tuple(cols)

    @property
    def angle_columns(self) -> tuple[str, ...]:
        """Columns holding revolute angles [rad] (checked for degrees)."""
        cols = [f"q.{j}" for j in self.angle_joints]
        cols += [f"motor.{j}" for j in self.angle_joints if f"motor.{j}" in self.optional["motor_encoders"]]
        if self.base == "planar":
            cols.append("base.pitch")
        return tuple(cols)


@dataclass
class LogInfo:
    """What :func:`validate_log` found in a log.

    Attributes:
        n_rows: number of samples.
        rate: sample rate [Hz] from the median time step.
        dt: the median time step [s].
        groups: columns found per optional group of :attr:`LogSchema.optional`.
        used: the groups :func:`castigliano.signals.prepare` will use (present in full).
        gaps: short NaN runs bridged in used columns, ``(column, first row, length)``.
        gap_rows: ``(n_rows,)`` bool, rows inside such a gap (not estimated).
        irregular: whether some time steps differ from the median by more than 10 %.
        extra_columns: columns outside the schema (carried through untouched).
        warnings: human-readable warnings.
        schema: the model's :class:`LogSchema`.
        segments: ``(start, stop)`` row ranges between holes in time (a step longer than
            :data:`SEGMENT_GAP_STEPS` median steps); one segment without holes.
        spikes: isolated outliers found in used columns, ``{column: rows}``; those rows are in
            ``gap_rows`` too (bridged like NaN, not estimated).
    """

    n_rows: int
    rate: float
    dt: float
    groups: dict[str, tuple[str, ...]]
    used: tuple[str, ...]
    gaps: list[tuple[str, int, int]]
    gap_rows: np.ndarray
    irregular: bool
    extra_columns: tuple[str, ...]
    warnings: list[str]
    schema: LogSchema = field(repr=False)
    segments: tuple[tuple[int, int], ...] = ()
    spikes: dict[str, np.ndarray] = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        if not self.segments:
            self.segments = ((0, self.n_rows),)

    @property
    def spike_rows(self) -> np.ndarray:
        """``(n_rows,)`` bool, rows where some used column had an isolated outlier (bridged)."""
        out = np.zeros(self.n_rows, dtype=bool)
        for rows in self.spikes.values():
            out[rows] = True
        return out

    @property
    def has_velocities(self) -> bool:
        return "velocities" in self.used

    @property
    def has_accelerations(self) -> bool:
        return "accelerations" in self.used

    @property
    def has_base_position(self) -> bool:
        return "base_position" in self.used

    @property
    def has_contact_flags(self) -> bool:
        return "contact_flags" in self.used

    @property
    def has_imu(self) -> bool:
        return "imu" in self.used

    @property
    def has_motor_encoders(self) -> bool:
        return bool(self.groups["motor_encoders"])

    @property
    def has_measured_wrenches(self) -> bool:
        return bool(self.groups["measured_wrenches"])

    @property
    def has_measured_torques(self) -> bool:
        return bool(self.groups["measured_torques"])

    @property
    def has_ground_truth(self) -> bool:
        return bool(self.groups["ground_truth"])


def _runs(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Starts and lengths of the runs of True in a 1-D bool array."""
    if not mask.any():
        return np.empty(0, dtype=np.int64), np.empty(0, dtype=np.int64)
    d = np.diff(np.concatenate(([0], mask.astype(np.int8), [0])))
    starts = np.flatnonzero(d == 1)
    ends = np.flatnonzero(d == -1)
    return starts, ends - starts


def _span(start: int, length: int) -> str:
    return f"row {start}" if length == 1 else f"rows {start}-{start + length - 1} ({length} rows)"


def _column_values(df: pd.DataFrame, name: str) -> np.ndarray:
    s = df[name]
    if isinstance(s, pd.DataFrame):
        raise LogError("duplicated column name", column=name)
    if s.dtype == np.float64:
        return s.to_numpy()
    return _to_float(s, name, None)


def segments_of(time: np.ndarray, step: float) -> tuple[tuple[int, int], ...]:
    """``(start, stop)`` row ranges of ``time`` between steps longer than
    :data:`SEGMENT_GAP_STEPS` ``step`` (a hole in time: the filters restart after it)."""
    cuts = np.flatnonzero(np.diff(time) > SEGMENT_GAP_STEPS * step) + 1
    bounds = [0, *cuts.tolist(), time.size]
    return tuple((int(a), int(b)) for a, b in itertools.pairwise(bounds))


#: the column groups checked for spikes (positions and their measured derivatives; the IMU's impact
#: peaks and the 0/1 contact flags are signals, not outliers)
SPIKE_PREFIXES = ("q.", "qd.", "qdd.", "motor.", "base.")


def outlier_rows(x: np.ndarray, *, half_window: int = SPIKE_HALF_WINDOW, sigmas: float = SPIKE_SIGMAS,
                 range_floor: float = SPIKE_RANGE_FLOOR) -> np.ndarray:  # fmt: skip
    """Hampel outliers of ``x`` (1-D, NaN allowed: not flagged): ``(S,)`` bool.

    ``m_i`` the median and ``s_i = 1.4826 MAD`` of the ``2 h + 1`` samples centred on ``i``
    (reflected at the ends); ``i`` is an outlier when ``|x_i - m_i| > sigmas * s_i + floor``,
    ``floor = range_floor * (P99 - P1)`` of the column, at least ``1e-3`` (the robust range is
    what a genuine motion moves; the absolute floor keeps quantised, nearly constant columns,
    whose local MAD is 0, from flagging one encoder count), and at least
    :data:`SPIKE_STEP_FACTOR` times the median ``|x_{j+1} - x_j|`` over the window (a motion
    sampled coarsely, e.g. 2 Hz at 10 Hz, turns by more than its steps' MAD at a peak)."""
    S = x.size
    out = np.zeros(S, dtype=bool)
    finite = np.isfinite(x)
    if S < 2 * half_window + 1 or finite.sum() < 2 * half_window + 1:
        return out
    y = x.copy()
    if not finite.all():
        good = np.flatnonzero(finite)
        y[~finite] = np.interp(np.flatnonzero(~finite), good, x[good])
    from castigliano._hampel import hampel_medians

    pad = np.concatenate([y[half_window:0:-1], y, y[-2 : -half_window - 2 : -1]])
    # the windows' medians, their absolute deviations' and their steps' (compiled; numpy.median's numbers)
    med, mad, step = hampel_medians(pad, half_window)
    mad = 1.4826 * mad
    lo, hi = np.percentile(y, [1.0, 99.0])
    floor = max(range_floor * (hi - lo), 1e-3)
    # a coarsely sampled motion moves much between samples: the local median step sets a floor too
    out = finite & (np.abs(y - med) > sigmas * mad + np.maximum(floor, SPIKE_STEP_FACTOR * step))
    return out


def validate_log(df: pd.DataFrame, model: RobotModel, *, max_nan_gap: int = DEFAULT_MAX_NAN_GAP) -> LogInfo:
    """Check a log table against ``model``'s schema; return what it holds.

    Args:
        df: the log (from :func:`read_log` or built in memory).
        model: the robot model the log belongs to.
        max_nan_gap: longest run of consecutive NaN samples accepted in a used column; such
            rows are listed in ``gap_rows`` (prepare bridges them by interpolation and does not
            estimate them). 0 refuses any NaN.

    Raises:
        LogError: missing required columns (all listed, with close matches), non-numeric
            values, non-increasing or repeated time, inf or long NaN runs in used columns,
            angles that look like degrees, contact flags other than 0/1, a non-unit base
            quaternion, fewer than 2 rows.
    """
    if not isinstance(df, pd.DataFrame):
        raise LogError(f"a log must be a pandas DataFrame, got {type(df).__name__}")
    if isinstance(max_nan_gap, bool) or not isinstance(max_nan_gap, int) or max_nan_gap < 0:
        raise LogError(f"max_nan_gap must be an integer >= 0, got {max_nan_gap!r}")
    schema = LogSchema.for_model(model)
    columns = _check_names(list(df.columns), "")
    present = set(columns)
    warn: list[str] = list(df.attrs.get("notes", []))  # from read_log (e.g. a cut last row dropped)

    missing = [c for c in schema.required if c not in present]
    if missing:
        outputs = [c for c in columns if c == "signal_flags" or c.split(".", 1)[0] in ESTIMATE_PREFIXES]
        candidates = [c for c in columns if c not in schema.known_columns and c not in outputs]
        parts = []
        for m in missing:
            tail = m.split(".", 1)[-1]
            close = [c for c in candidates if c == tail or c.endswith("." + tail)]
            close = close or difflib.get_close_matches(m, candidates, n=1, cutoff=0.7)
            parts.append(f"{m} (close match in the log: {close[0]!r})" if close else m)
        table = (
            "; this looks like an estimate table written by `castigliano estimate` (its columns "
            f"{', '.join(outputs[:2])}, ...), not a log"
            if outputs
            else ""
        )
        raise LogError(
            f"missing required column(s) for model {model.name!r} ({len(missing)} of {len(schema.required)}): "
            + ", ".join(parts)
            + table,
            column=missing[0],
        )
    n = len(df)
    if n == 0:
        raise LogError("empty log: no data rows")
    if n < 2:
        raise LogError("a log needs at least 2 rows to define a sample rate", row=0)

    groups = {g: tuple(c for c in cols if c in present) for g, cols in schema.optional.items()}
    used = []
    for g in USED_GROUPS:
        found, want = groups[g], schema.optional[g]
        if want and len(found) == len(want):
            used.append(g)
        elif found:
            absent = [c for c in want if c not in present]
            warn.append(f"{g}: only {len(found)} of {len(want)} columns present (missing {', '.join(absent)}); ignored")
    known = set(schema.known_columns)
    extra = tuple(c for c in columns if c not in known)
    for c in extra:
        if is_numeric_column(c):  # a typo of a schema column? (others are carried through silently)
            close = difflib.get_close_matches(c, schema.known_columns, n=1, cutoff=0.8)
            if close:
                warn.append(
                    f"column {c!r} is not in the schema of model {model.name!r} (did you mean {close[0]!r}?); "
                    "carried through"
                )

    # time
    t = _column_values(df, "time")
    bad = np.flatnonzero(~np.isfinite(t))
    if bad.size:
        raise LogError(f"time must be finite, got {t[bad[0]]}", column="time", row=int(bad[0]))
    dt = np.diff(t)
    bad = np.flatnonzero(dt <= 0)
    if bad.size:
        r = int(bad[0]) + 1
        what = "repeated" if dt[bad[0]] == 0 else "decreasing"
        raise LogError(
            f"time must be strictly increasing: {what} time {float(t[r])!r} s after {float(t[r - 1])!r} s "
            f"at row {r - 1}",
            column="time",
            row=r,
        )
    step = float(np.median(dt))
    rate = 1.0 / step
    if rate < MIN_RATE:
        raise LogError(
            f"the median time step is {step:.6g} s ({rate:.3g} Hz): time must be in seconds "
            f"(is it in milliseconds?); castigliano needs at least {MIN_RATE:g} Hz",
            column="time",
        )
    segments = segments_of(t, step)
    if len(segments) > 1:
        holes = ", ".join(f"{float(t[a - 1])!r}-{float(t[a])!r} s (before row {a})" for a, _ in segments[1:4])
        more = f" and {len(segments) - 4} more" if len(segments) > 4 else ""
        warn.append(
            f"{len(segments) - 1} hole(s) in time longer than {SEGMENT_GAP_STEPS:g} median steps: {holes}{more}; "
            f"the log is processed as {len(segments)} segments (filters restart, edge rows flagged)"
        )
    dev = (np.abs(dt - step) > _IRREGULAR * step) & (dt <= SEGMENT_GAP_STEPS * step)
    irregular = bool(dev.any())
    if irregular:
        first = int(np.flatnonzero(dev)[0])
        warn.append(
            f"irregular sampling: {int(dev.sum())} of {dt.size} time steps differ from the median "
            f"{step:.6g} s by more than {_IRREGULAR:.0%} (first after row {first}: {dt[first]:.6g} s); "
            "derivatives assume the median step"
        )

    # used numeric columns: values, inf, NaN runs
    checked = [c for c in schema.required if c != "time"]
    for g in used:
        checked.extend(schema.optional[g])
    values: dict[str, np.ndarray] = {}
    gaps: list[tuple[str, int, int]] = []
    gap_rows = np.zeros(n, dtype=bool)
    for c in checked:
        x = _column_values(df, c)
        values[c] = x
        inf = np.flatnonzero(np.isinf(x))
        if inf.size:
            raise LogError(f"infinite value {x[inf[0]]}", column=c, row=int(inf[0]))
        nan = np.isnan(x)
        if not nan.any():
            continue
        if nan.all():
            raise LogError("no value at all (every row is NaN)", column=c)
        starts, lengths = _runs(nan)
        long = np.flatnonzero(lengths > max_nan_gap)
        if long.size:
            shown = ", ".join(_span(int(starts[i]), int(lengths[i])) for i in long[:5])
            more = f" and {long.size - 5} more" if long.size > 5 else ""
            raise LogError(
                f"missing values (NaN) in {shown}{more}; at most {max_nan_gap} consecutive missing samples are bridged",
                column=c,
                row=int(starts[long[0]]),
            )
        gaps.extend((c, int(s), int(k)) for s, k in zip(starts, lengths))
        gap_rows |= nan
    spikes = _find_spikes(values, segments, max_nan_gap)
    for c, rows in spikes.items():
        gap_rows[rows] = True
        warn.append(
            f"column {c!r}: {rows.size} isolated outlier(s) (first: row {int(rows[0])}, "
            f"value {values[c][rows[0]]:.6g}) bridged like a NaN gap and not estimated"
        )
    if gaps:
        warn.append(
            f"{int(gap_rows.sum())} row(s) with short NaN gaps (first: column {gaps[0][0]!r}, "
            f"{_span(gaps[0][1], gaps[0][2])}) are bridged by interpolation and not estimated"
        )

    # angles in radians
    for c in schema.angle_columns:
        if c not in present:
            continue
        x = values[c] if c in values else _column_values(df, c)
        if c in spikes:  # isolated outliers are bridged, not read as the column's unit
            x = x.copy()
            x[spikes[c]] = np.nan
        if not np.isfinite(x).any():
            continue
        amax = float(np.nanmax(np.abs(x)))
        span = float(np.nanmax(x) - np.nanmin(x))
        if amax > _DEGREE_LIMIT or span > _TWO_PI:
            row = int(np.nanargmax(np.abs(x)))
            raise LogError(
                f"looks like degrees; convert to radians (max |value| {amax:.4g}, range {span:.4g})",
                column=c,
                row=row,
            )

    # contact flags
    for c in schema.optional["contact_flags"] if "contact_flags" in used else ():
        x = values[c]
        bad = np.flatnonzero(np.isfinite(x) & (x != 0.0) & (x != 1.0))
        if bad.size:
            raise LogError(f"contact flags must be 0 or 1, got {float(x[bad[0]])!r}", column=c, row=int(bad[0]))

    if "imu" in used:
        _check_imu(values, schema, rate, model.gravity)

    # spatial base quaternion
    if schema.base == "spatial":
        quat = np.stack([values[c] for c in SPATIAL_POSE[3:]], axis=1)
        norm = np.linalg.norm(quat, axis=1)
        bad = np.flatnonzero(np.isfinite(norm) & (np.abs(norm - 1.0) > 1e-2))
        if bad.size:
            raise LogError(
                f"base quaternion (base.qx, base.qy, base.qz, base.qw) must have unit norm, got {norm[bad[0]]:.6g}",
                column="base.qw",
                row=int(bad[0]),
            )

    return LogInfo(
        n_rows=n,
        rate=rate,
        dt=step,
        groups=groups,
        used=tuple(used),
        gaps=gaps,
        gap_rows=gap_rows,
        irregular=irregular,
        extra_columns=extra,
        warnings=warn,
        schema=schema,
        segments=segments,
        spikes=spikes,
    )


def _find_spikes(
    values: Mapping[str, np.ndarray], segments: Sequence[tuple[int, int]], max_nan_gap: int
) -> dict[str, np.ndarray]:
    """Isolated outliers per used column (:func:`outlier_rows` per segment). A run of more than
    ``max_nan_gap`` outlier rows, or outliers in more than :data:`SPIKE_MAX_FRACTION` of the rows,
    is a broken column: LogError naming the column and the rows."""
    out: dict[str, np.ndarray] = {}
    quat = SPATIAL_POSE[3:]
    flip = None
    if all(c in values for c in quat):  # q and -q are one rotation: make the signs continuous first
        qv = np.nan_to_num(np.stack([values[c] for c in quat], axis=1))
        flip = np.cumsum(np.concatenate(([False], np.einsum("ij,ij->i", qv[1:], qv[:-1]) < 0))) % 2 == 1
    for c, x in values.items():
        if not c.startswith(SPIKE_PREFIXES):
            continue
        if flip is not None and c in quat:
            x = np.where(flip, -x, x)
        bad = np.zeros(x.size, dtype=bool)
        for a, b in segments:
            bad[a:b] = outlier_rows(x[a:b])
        if not bad.any():
            continue
        starts, lengths = _runs(bad)
        n_bad = int(bad.sum())
        if n_bad > max(1.0, SPIKE_MAX_FRACTION * x.size) or (lengths > max_nan_gap).any():
            shown = ", ".join(_span(int(s), int(k)) for s, k in zip(starts[:5], lengths[:5]))
            more = f" and {starts.size - 5} more runs" if starts.size > 5 else ""
            raise LogError(
                f"{n_bad} of {x.size} rows are outliers (Hampel, {SPIKE_SIGMAS:g} robust sigmas over "
                f"{2 * SPIKE_HALF_WINDOW + 1} samples): {shown}{more}; more than isolated glitches "
                f"(runs of at most {max_nan_gap} rows, at most {SPIKE_MAX_FRACTION:.0%} of the rows) is a broken "
                "sensor or a wrong unit",
                column=c,
                row=int(starts[0]),
            )
        out[c] = np.flatnonzero(bad)
    return out


def _check_imu(values: Mapping[str, np.ndarray], schema: LogSchema, rate: float, gravity: float) -> None:
    """Units of the IMU columns.

    Accelerometer: the median over the log of the specific-force norm ``|f|`` must be within
    50 % of ``gravity`` (the trunk's mean acceleration over a gait log is small; at rest
    ``|f| = g``): a median near 1 is a log in g, refused with "in g? multiply by 9.81".
    Gyro: a run of ``|w| > GYRO_LIMIT`` (30 rad/s) longer than 50 ms (at least 3 samples) is
    refused as deg/s (an impact spike is shorter; a trunk turns at a few rad/s). Slow motions
    logged in deg/s pass here (as degrees below 6.9 do); :func:`castigliano.signals.prepare`
    compares the gyro with the derivative of the base orientation.
    """
    acc = [c for c in schema.optional["imu"] if c.startswith("imu.acc_")]
    f = np.stack([values[c] for c in acc], axis=1)
    norm = np.linalg.norm(f, axis=1)
    ok = np.isfinite(norm)
    med = float(np.median(norm[ok]))
    main = acc[int(np.argmax(np.nanmedian(np.abs(f), axis=0)))]  # the axis that carries gravity
    row = int(np.flatnonzero(ok)[np.argmin(np.abs(norm[ok] - med))])
    if 0.5 <= med <= 2.0:
        raise LogError(
            f"the accelerometer norm is {med:.4g} at its median, not ~{gravity:g} m/s^2: in g? multiply by 9.81 "
            f"({', '.join(acc)} are the specific force in m/s^2)",
            column=main,
            row=row,
        )
    if not 0.5 * gravity <= med <= 1.5 * gravity:
        raise LogError(
            f"the accelerometer norm is {med:.4g} m/s^2 at its median; a specific force (m/s^2, +{gravity:g} along "
            "the up axis at rest) has a median norm near the gravity",
            column=main,
            row=row,
        )
    n_min = max(3, math.ceil(0.05 * rate))
    for c in (c for c in schema.optional["imu"] if c.startswith("imu.gyro_")):
        x = values[c]
        starts, lengths = _runs(np.isfinite(x) & (np.abs(x) > GYRO_LIMIT))
        long = np.flatnonzero(lengths >= n_min)
        if long.size:
            i = int(long[0])
            raise LogError(
                f"|rate| above {GYRO_LIMIT:g} rad/s for {_span(int(starts[i]), int(lengths[i]))}: in deg/s? "
                "multiply by pi/180 (the gyro must be in rad/s)",
                column=c,
                row=int(starts[i]),
            )


def column(df: pd.DataFrame, name: str) -> np.ndarray:
    """Column ``name`` as a float64 array (LogError naming the first non-numeric row)."""
    if name not in df.columns:
        raise LogError("missing column", column=name)
    return _column_values(df, name)


__all__ = [
    "DEFAULT_MAX_NAN_GAP",
    "NUMERIC_PREFIXES",
    "SEGMENT_GAP_STEPS",
    "SUPPORTED_EXTENSIONS",
    "UNIT_FACTORS",
    "LogInfo",
    "LogSchema",
    "apply_units",
    "coerce_numeric",
    "column",
    "is_numeric_column",
    "outlier_rows",
    "parse_units",
    "read_log",
    "segments_of",
    "validate_log",
    "write_table",
]
