"""Bad-input cases and their outcomes: the fuzz suite's corruptions and docs/reliability.md's table.

>>> python -m castigliano.reliability            # prints the bad-input table (markdown)

One case corrupts one thing of a valid exo2d log (or of the exo2d model file) and runs the log
pipeline (``estimate_log``, method ``energy``). Its outcome is

* ``clear error``: a :class:`~castigliano.errors.CastiglianoError` (the message names the column,
  row, key or file);
* ``handled``: an estimate with one row per input row in which every corrupted row is not ``ok``
  (bridged, flagged, or its segment not estimated), the others estimated;
* ``silent wrong``: an estimate in which a corrupted row is ``ok``, or rows were lost;
* ``traceback``: any other exception.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from castigliano.errors import CastiglianoError
from castigliano.model import RobotModel

#: log corruption classes (:func:`log_case`)
LOG_CORRUPTIONS = (
    "value:huge",
    "value:nan",
    "value:inf",
    "value:text",
    "value:spike",
    "value:burst",
    "units:deg",
    "units:pitch_deg",
    "units:mm",
    "units:qd_deg",
    "units:time_ms",
    "shape:drop_column",
    "shape:truncate",
    "shape:empty",
    "shape:nan_column",
    "flags:bad_value",
    "flags:text",
    "flags:off_loaded",
    "time:swap",
    "time:duplicate",
    "time:nan",
    "time:hole",
    "time:short_hole",
)
#: model-file corruption classes (:func:`model_case`)
MODEL_CORRUPTIONS = ("model:truncate", "model:number_to_text", "model:negative", "model:huge", "model:bool_text")


@dataclass
class Case:
    """One corrupted input: the log, the rows it corrupted (``None``: the whole log), and for a
    model-file case the file."""

    label: str
    kind: str
    log: pd.DataFrame
    corrupted: np.ndarray | None
    model_path: Path | None = None
    expect_rows: int | None = None


@dataclass
class Outcome:
    kind: str  # "clear error" | "handled" | "silent wrong" | "traceback"
    detail: str = ""
    extra: dict[str, object] = field(default_factory=dict)


def base_log(model: RobotModel, *, n: int = 400, rate: float = 200.0, seed: int = 0) -> pd.DataFrame:
    """A valid exo2d log: a double-stance weight shift (the feet still, from the model's own
    kinematics), encoder-like noise (2e-5 rad), contact flags and the base position; ``n`` rows
    at ``rate``."""
    from castigliano import exo2d

    g = exo2d.geometry(model.spec["exo2d"])
    t = np.arange(n) / rate
    px = 0.03 * np.sin(2 * np.pi * 0.5 * t)
    pz = 0.88 + 0.01 * np.sin(2 * np.pi * 0.7 * t)
    pitch = 0.05 + 0.02 * np.sin(2 * np.pi * t)
    ang = exo2d.stance_trajectory(g, t, px, pz, pitch, -0.1, 0.1)
    rng = np.random.default_rng(seed)
    cols: dict[str, np.ndarray] = {"time": t}
    cols.update({f"q.{k}": v + 2e-5 * rng.standard_normal(n) for k, v in ang.items()})
    cols.update({"base.pitch": pitch, "base.x": px, "base.z": pz})
    cols.update({f"contact.{c}": np.ones(n) for c in model.contact_names})
    cols.update(_motor_columns(model, t, px, pz, pitch, ang, rng))
    return pd.DataFrame(cols)


def _motor_columns(
    model: RobotModel,
    t: np.ndarray,
    px: np.ndarray,
    pz: np.ndarray,
    pitch: np.ndarray,
    ang: dict[str, np.ndarray],
    rng: np.random.Generator,
) -> dict[str, np.ndarray]:
    """``motor.<joint>`` = link angle + the spring deflection of the (noise-free) energy solution:
    what the SEAs' motor encoders read on this motion (the contact-flag checks weigh the loads)."""
    from castigliano.estimators import EnergyEstimator

    Q = np.array([model.configuration(base=[px[i], pz[i], pitch[i]], joints={k: v[i] for k, v in ang.items()})
                  for i in range(t.size)])  # fmt: skip
    dt = float(t[1] - t[0])
    QD = np.gradient(Q, dt, axis=0)
    QDD = np.gradient(QD, dt, axis=0)
    est = EnergyEstimator(model).estimate_batch(Q, QD, QDD)
    out = {}
    for k, e in enumerate(model.elements):
        if e.encoder and e.joint in ang:
            out[f"motor.{e.joint}"] = ang[e.joint] + est.deflection[:, k] + 2e-6 * rng.standard_normal(t.size)
    return out


def _q_columns(df: pd.DataFrame) -> list[str]:
    return [c for c in df.columns if c.startswith("q.")]


def log_case(base: pd.DataFrame, kind: str, rng: np.random.Generator) -> Case:
    """A copy of ``base`` with one corruption of class ``kind`` (:data:`LOG_CORRUPTIONS`) drawn by ``rng``."""
    df = base.copy()
    n = len(df)
    inner = int(rng.integers(20, n - 20))
    value_cols = [*_q_columns(df), "base.pitch", "base.x", "base.z"]
    col = str(rng.choice(value_cols))
    rows: np.ndarray | None = np.array([inner])
    label = f"{kind} {col} row {inner}"
    group, what = kind.split(":")
    if kind == "value:huge":
        df.loc[inner, col] = float(rng.choice([1e12, -1e9, 3e15]))
    elif kind == "value:nan":
        df.loc[inner, col] = np.nan
    elif kind == "value:inf":
        df.loc[inner, col] = float(rng.choice([np.inf, -np.inf]))
    elif kind == "value:text":
        df[col] = df[col].astype(object)
        df.loc[inner, col] = str(rng.choice(["abc", "1,5", "--", "0x1f"]))
    elif kind == "value:spike":  # one sample off by a glitch much larger than the motion
        df.loc[inner, col] += float(rng.choice([-1.0, 1.0])) * float(rng.uniform(0.5, 3.0))
    elif kind == "value:burst":  # a broken sensor: many outliers in one column
        k = int(rng.integers(max(6, n // 20), n // 2))
        rows = np.sort(rng.choice(np.arange(n), size=k, replace=False))
        df.loc[rows, col] = df.loc[rows, col] + rng.normal(0.0, 5.0, size=k)
        label = f"{kind} {col} ({k} rows)"
    elif group == "units":
        rows = None
        if what == "deg":
            col = str(rng.choice(_q_columns(df)))
            df[col] = np.degrees(df[col])
        elif what == "pitch_deg":
            col = "base.pitch"
            df[col] = np.degrees(df[col])
        elif what == "mm":
            col = str(rng.choice(["base.x", "base.z"]))
            df[col] = df[col] * 1000.0
        elif what == "qd_deg":  # measured velocities in deg/s (the right ones first)
            rate = 1.0 / float(np.median(np.diff(df["time"])))
            for c in _q_columns(df):
                df["qd." + c[2:]] = np.gradient(df[c].to_numpy(), 1.0 / rate)
            col = "qd." + str(rng.choice(_q_columns(df)))[2:]
            df[col] = np.degrees(df[col])
        elif what == "time_ms":
            col = "time"
            df[col] = df[col] * 1000.0
        label = f"{kind} {col}"
    elif kind == "shape:drop_column":
        col = str(rng.choice(["time", *_q_columns(df), "base.pitch"]))
        df = df.drop(columns=[col])
        rows, label = None, f"{kind} {col}"
    elif kind == "shape:truncate":
        k = int(rng.integers(1, 8))
        df = df.iloc[:k].copy()  # valid rows, too few of them: refused, or every row in the edge zone
        rows, label = np.array([], dtype=np.int64), f"{kind} to {k} rows"
    elif kind == "shape:empty":
        df = df.iloc[:0].copy()
        rows, label = None, kind
    elif kind == "shape:nan_column":
        df[col] = np.nan
        rows, label = None, f"{kind} {col}"
    elif kind == "flags:bad_value":
        col = str(rng.choice([c for c in df.columns if c.startswith("contact.")]))
        df.loc[inner, col] = float(rng.choice([2.0, -1.0, 0.5, 7.0]))
        label = f"{kind} {col} row {inner}"
    elif kind == "flags:text":
        col = str(rng.choice([c for c in df.columns if c.startswith("contact.")]))
        df[col] = df[col].astype(object)
        df.loc[inner, col] = "yes"
        label = f"{kind} {col} row {inner}"
    elif kind == "flags:off_loaded":  # a loaded foot flagged off for 0.3 s: its load would go to the other foot
        col = str(rng.choice([c for c in df.columns if c.startswith("contact.")]))
        rate = 1.0 / float(np.median(np.diff(df["time"])))
        k = round(0.3 * rate)
        start = int(rng.integers(20, n - 20 - k))
        rows = np.arange(start, start + k)
        df.loc[rows, col] = 0.0
        label = f"{kind} {col} rows {start}-{start + k - 1}"
    elif kind == "time:swap":
        t = df["time"].to_numpy().copy()
        t[inner], t[inner + 1] = t[inner + 1], t[inner]
        df["time"] = t
        label = f"{kind} rows {inner}, {inner + 1}"
    elif kind == "time:duplicate":
        df.loc[inner, "time"] = df.loc[inner - 1, "time"]
        label = f"{kind} row {inner}"
    elif kind == "time:nan":
        df.loc[inner, "time"] = np.nan
        label = f"{kind} row {inner}"
    elif kind in ("time:hole", "time:short_hole"):  # rows lost: the rest is valid data
        k = int(rng.integers(10, 60)) if kind == "time:hole" else int(rng.integers(1, 4))
        df = df.drop(index=range(inner, min(inner + k, n - 5))).reset_index(drop=True)
        rows, label = np.array([], dtype=np.int64), f"{kind} of {k} rows at row {inner}"
    else:
        raise ValueError(f"unknown corruption {kind!r}")
    return Case(label, kind, df, rows)


def _model_text() -> str:
    return (Path(__file__).parent / "models" / "exo2d.toml").read_text(encoding="utf-8")


_NUMBER = re.compile(r"(?<![\w.])-?\d+(\.\d+)?([eE][-+]?\d+)?(?![\w.])")


def model_case(base: pd.DataFrame, kind: str, rng: np.random.Generator, path: Path) -> Case:
    """The exo2d model file with one corruption of class ``kind`` (:data:`MODEL_CORRUPTIONS`)
    written to ``path``; the log is ``base`` (its rows are not corrupted: only the outcome's
    kind, error or estimate with every row, is checked)."""
    text = _model_text()
    numbers = list(_NUMBER.finditer(text))
    m = numbers[int(rng.integers(0, len(numbers)))]
    if kind == "model:truncate":
        cut = int(rng.integers(1, len(text) - 1))
        new, label = text[:cut], f"{kind} at byte {cut}"
    elif kind == "model:number_to_text":
        new, label = text[: m.start()] + '"ten"' + text[m.end() :], f"{kind} {m.group()!r} at {m.start()}"
    elif kind == "model:negative":
        new, label = text[: m.start()] + f"-{abs(float(m.group()))!r}" + text[m.end() :], f"{kind} {m.group()!r}"
    elif kind == "model:huge":
        new, label = text[: m.start()] + "1e300" + text[m.end() :], f"{kind} {m.group()!r} at {m.start()}"
    elif kind == "model:bool_text":
        new = re.sub(r"=\s*(true|false)\b", lambda b: f'= "{b.group(1)}"', text, count=1)
        if new == text:
            new = text + '\n[options]\nencoder = "false"\n'
        label = kind
    else:
        raise ValueError(f"unknown corruption {kind!r}")
    path.write_text(new, encoding="utf-8")
    return Case(label, kind, base.copy(), np.array([], dtype=np.int64), model_path=path)


def run_case(model: RobotModel, case: Case, *, method: str = "energy") -> Outcome:
    """Run the log pipeline on a case and classify the outcome (see the module docstring)."""
    from castigliano.pipeline import estimate_log

    try:
        m = model
        if case.model_path is not None:
            from castigliano.modelfile import load_model

            m = load_model(case.model_path)
        run = estimate_log(case.log, m, method)
    except CastiglianoError as exc:
        return Outcome("clear error", str(exc).splitlines()[0][:160])
    except Exception as exc:
        return Outcome("traceback", f"{type(exc).__name__}: {exc}"[:300])
    table = run.table
    if len(table) != len(case.log):
        return Outcome("silent wrong", f"{len(table)} output rows for {len(case.log)} input rows")
    ok = table[f"{method}.ok"].to_numpy()
    rows = np.arange(len(table)) if case.corrupted is None else case.corrupted
    bad_ok = rows[ok[rows]] if rows.size else rows
    if bad_ok.size:
        shown = f"{bad_ok[:5].tolist()} ok ({_status_text(table, method, bad_ok)})"
        return Outcome("silent wrong", f"corrupted row(s) {shown}")
    if case.kind == "shape:truncate" and not (table["signal_flags"].to_numpy() & 4).all():
        return Outcome("silent wrong", "a log shorter than the filters' edge zones has rows not flagged EDGE")
    if case.kind.startswith("time:") and "hole" in case.kind and len(run.signals.info.segments) > 1:
        flags = table["signal_flags"].to_numpy()
        cut = run.signals.info.segments[1][0]
        if not (flags[cut - 1] & 4 and flags[cut] & 4):
            return Outcome("silent wrong", f"rows around the hole at row {cut} are not EDGE")
    return Outcome("handled", f"{int(ok.sum())} of {len(ok)} rows ok")


def _status_text(table: pd.DataFrame, method: str, rows: np.ndarray) -> str:
    from castigliano.results import Status

    return Status.describe(int(table[f"{method}.status"].to_numpy()[rows[0]]))


def table_cases(base: pd.DataFrame, tmp: Path, *, per_kind: int = 4, seed: int = 0) -> list[Case]:
    """``per_kind`` cases of every class (log and model file), drawn from ``seed``."""
    rng = np.random.default_rng(seed)
    cases = [log_case(base, k, rng) for k in LOG_CORRUPTIONS for _ in range(per_kind)]
    for k in MODEL_CORRUPTIONS:
        for i in range(per_kind):
            cases.append(model_case(base, k, rng, tmp / f"{k.split(':')[1]}-{i}.toml"))
    return cases


KINDS = ("clear error", "handled", "silent wrong", "traceback")


def outcome_table(model: RobotModel, cases: list[Case], progress: Callable[[int], None] | None = None) -> str:
    """The markdown table of outcomes by corruption class."""
    counts: dict[str, dict[str, int]] = {}
    for i, case in enumerate(cases):
        out = run_case(model, case)
        counts.setdefault(case.kind, dict.fromkeys(KINDS, 0))[out.kind] += 1
        if progress:
            progress(i)
    lines = ["| class | cases | " + " | ".join(KINDS) + " |", "|---|---|" + "---|" * len(KINDS)]
    total = dict.fromkeys(KINDS, 0)
    for kind, c in counts.items():
        lines.append(f"| `{kind}` | {sum(c.values())} | " + " | ".join(str(c[k]) for k in KINDS) + " |")
        for k in KINDS:
            total[k] += c[k]
    lines.append(f"| **all** | {sum(total.values())} | " + " | ".join(f"**{total[k]}**" for k in KINDS) + " |")
    return "\n".join(lines)


def main() -> None:  # pragma: no cover - the docs' table
    import tempfile
    import time

    from castigliano.modelfile import load_model

    model = load_model("exo2d")
    base = base_log(model)
    with tempfile.TemporaryDirectory() as tmp:
        cases = table_cases(base, Path(tmp))
        t0 = time.perf_counter()
        text = outcome_table(model, cases)
    print(text)
    print(f"\n{len(cases)} cases in {time.perf_counter() - t0:.1f} s (python -m castigliano.reliability)")


if __name__ == "__main__":  # pragma: no cover
    main()
