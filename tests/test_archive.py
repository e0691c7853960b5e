"""Many logs (castigliano.archive, ``castigliano estimate LOG... -o DIR``): one estimate_file task per
file, in this process, on local worker processes and on a local Dask cluster; a broken file is
recorded and skipped; everything refusable is refused before any work."""

from __future__ import annotations

import sys
from pathlib import Path

import pandas as pd
import pytest
from typer.testing import CliRunner

import castigliano as cg
from castigliano import archive
from castigliano.cli import app
from castigliano.io import read_log, write_table
from castigliano.pipeline import estimate_file
from test_pipeline import handwritten_csv

BROKEN = "time,q.left_hip\n0.0,abc\n"  # a non-numeric joint angle: read_log's LogError


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A folder of three logs: a.csv (120 rows), b.parquet (80 rows), broken.csv."""
    d = tmp_path_factory.mktemp("archive") / "logs"
    d.mkdir()
    model = cg.load_model("exo2d")
    handwritten_csv(model, d / "a.csv")
    handwritten_csv(model, d / "b.csv", rows=80)
    write_table(read_log(d / "b.csv"), d / "b.parquet")
    (d / "b.csv").unlink()
    (d / "broken.csv").write_text(BROKEN)
    return d


@pytest.fixture(scope="module")
def reference(logs: Path) -> dict[str, pd.DataFrame]:
    """The single-file estimate_file outputs (the CLI's defaults: energy and pinv)."""
    model = cg.load_model("exo2d")
    out = logs.parent / "single"
    return {
        name: read_log(estimate_file(logs / name, out / f"{name}-single{ext}", model, "all").output)
        for name, ext in (("a.csv", ".csv"), ("b.parquet", ".parquet"))
    }


def check_outputs(out: Path, reference: dict[str, pd.DataFrame]) -> None:
    assert sorted(p.name for p in out.iterdir()) == ["a-est.csv", "b-est.parquet", "summary.csv"]
    pd.testing.assert_frame_equal(read_log(out / "a-est.csv"), reference["a.csv"], check_exact=True)
    pd.testing.assert_frame_equal(read_log(out / "b-est.parquet"), reference["b.parquet"], check_exact=True)
    summary = pd.read_csv(out / "summary.csv")
    assert summary["file"].tolist() == ["a.csv", "b.parquet", "broken.csv"]
    assert summary["rows"].iloc[:2].tolist() == [120, 80] and summary["energy ok"].iloc[:2].tolist() == [120, 80]
    assert summary[["rows", "energy ok", "pinv ok"]].iloc[2].isna().all()  # the failed file: no rows
    assert summary["error"].fillna("").tolist() == ["", "", "LogError"]
    assert "non-numeric value 'abc'" in summary["message"].iloc[2] and "broken.csv" in summary["message"].iloc[2]


def test_folder_in_process_equals_single_file_and_records_the_failure(logs, reference, tmp_path) -> None:  # type: ignore[no-untyped-def]
    calls: list[tuple[int, int]] = []
    res = archive.estimate_files(
        [logs], tmp_path / "out", "exo2d", "all", workers=1, progress=lambda *a: calls.append(a)
    )
    assert calls == [(1, 3), (2, 3), (3, 3)]
    assert [Path(f.log).name for f in res.files] == ["a.csv", "b.parquet", "broken.csv"]
    assert [f.ok for f in res.files] == [True, True, False] and res.rows == 200
    (bad,) = res.failures
    assert bad.error == "LogError" and "'abc'" in bad.message and bad.traceback == ""  # bad input, not a bug
    assert [r.rows_ok for r in res.results] == [{"energy": 120, "pinv": 120}, {"energy": 80, "pinv": 80}]
    assert res.executor == "in this process" and res.summary_path == str(tmp_path / "out" / "summary.csv")
    check_outputs(tmp_path / "out", reference)
    text = res.summary()
    assert "3 files: 2 estimated (200 rows), 1 failed" in text and "failed: broken.csv: LogError" in text


def test_cli_folder_on_local_processes_exits_1_after_the_others(logs, reference, tmp_path) -> None:  # type: ignore[no-untyped-def]
    out = tmp_path / "out"
    res = CliRunner().invoke(app, ["estimate", str(logs), "-o", str(out), "--workers", "2"])
    assert res.exit_code == 1, res.output
    assert "on 2 local processes" in res.output and "failed: broken.csv: LogError" in res.output
    check_outputs(out, reference)


def test_cli_on_a_local_dask_cluster(logs, reference, tmp_path) -> None:  # type: ignore[no-untyped-def]
    import dask.distributed as distributed  # in the dev extra: make test runs this on a real cluster

    out = tmp_path / "out"
    # the CLI's own path: a scheduler address; a worker process, so tasks and results are pickled
    with distributed.LocalCluster(
        n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None
    ) as cluster:  # fmt: skip
        files = [str(logs / n) for n in ("a.csv", "b.parquet", "broken.csv")]
        res = CliRunner().invoke(app, ["estimate", *files, "-o", str(out), "--scheduler", cluster.scheduler_address])
    assert res.exit_code == 1, res.output
    assert "on the Dask scheduler tcp://" in res.output and "failed: broken.csv: LogError" in res.output
    check_outputs(out, reference)


def test_missing_dask_names_the_extra_before_any_work(monkeypatch, tmp_path) -> None:  # type: ignore[no-untyped-def]
    monkeypatch.setitem(sys.modules, "dask.distributed", None)  # import dask.distributed -> ImportError
    with pytest.raises(cg.MissingExtraError, match=r"pip install 'castigliano\[dask\]'") as exc:
        archive.estimate_files([tmp_path / "none.csv"], tmp_path / "out", "exo2d", scheduler="tcp://127.0.0.1:1")
    assert exc.value.extra == "dask"
    assert not (tmp_path / "out").exists()
    res = CliRunner().invoke(app, ["estimate", str(tmp_path), "-o", str(tmp_path / "o"), "--scheduler", "tcp://x:1"])
    assert isinstance(res.exception, cg.MissingExtraError)


def test_refused_before_any_work(tmp_path) -> None:  # type: ignore[no-untyped-def]
    model = cg.load_model("exo2d")
    d = tmp_path / "logs"
    d.mkdir()
    out = tmp_path / "out"

    def refused(inputs, output=out, **kw):  # type: ignore[no-untyped-def]
        with pytest.raises(cg.InputError) as exc:
            archive.estimate_files(inputs, output, model, workers=1, **kw)
        assert not out.exists()  # nothing created, nothing estimated
        return exc.value

    assert refused([d]).parameter == "inputs"  # an empty folder
    handwritten_csv(model, d / "a.csv", rows=20)
    write_table(read_log(d / "a.csv"), d / "a.parquet")
    # a.csv and a.parquet -> a-est.csv twice
    err = refused([d], fmt="csv")
    assert err.parameter == "output" and "a-est.csv" in str(err)
    assert refused([d], fmt="xlsx").parameter == "format"
    (tmp_path / "file").write_text("")
    assert "is a file" in str(refused([d], output=tmp_path / "file"))
    assert "named like a log file" in str(refused([d], output=tmp_path / "est.csv"))
    assert isinstance(refused([d / "missing.csv"]), cg.LogError)
    assert isinstance(refused([tmp_path / "file"]), cg.LogError)  # no log extension
    assert refused([d], methods="nope").parameter == "method"
    # an explicitly given input named like an output in the output folder is not overwritten
    (d / "a-est.csv").write_bytes((d / "a.csv").read_bytes())
    err = refused([d / "a.csv", d / "a-est.csv"], output=d)
    assert "would overwrite the input log" in str(err) and "--force" in str(err)
    # a folder skips the files named like outputs: a rerun into the input folder does not estimate its estimates
    (d / "summary.csv").write_text("file\n")
    files, notes = archive.expand_inputs([d, d / "a.csv"])  # the same file twice counts once
    assert [f.name for f in files] == ["a.csv", "a.parquet"] and "skipped 2 files" in notes[0]
    assert [p.name for p in archive.plan_outputs(files, out)] == ["a-est.csv", "a-est.parquet"]


def test_cli_one_log_keeps_its_single_file_behaviour(tmp_path) -> None:  # type: ignore[no-untyped-def]
    model = cg.load_model("exo2d")
    log = tmp_path / "mylog.csv"
    handwritten_csv(model, log, rows=40)
    res = CliRunner().invoke(app, ["estimate", str(log), "-o", str(tmp_path / "est.parquet")])
    assert res.exit_code == 0, res.output
    assert "wrote 40 rows to" in res.output and not (tmp_path / "summary.csv").exists()
    assert len(read_log(tmp_path / "est.parquet")) == 40
    res = CliRunner().invoke(app, ["estimate", str(log), "-o", str(tmp_path / "e.csv"), "--workers", "2"])
    assert isinstance(res.exception, cg.InputError) and res.exception.parameter == "workers"
    # one log into an existing folder: the many-logs path (its naming and summary)
    (tmp_path / "out").mkdir()
    res = CliRunner().invoke(app, ["estimate", str(log), "-o", str(tmp_path / "out"), "--workers", "1"])
    assert res.exit_code == 0, res.output
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["mylog-est.csv", "summary.csv"]
