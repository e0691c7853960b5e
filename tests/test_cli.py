"""The command line, end to end."""

from __future__ import annotations

import subprocess
import sys

from typer.testing import CliRunner

from castigliano.cli import app

runner = CliRunner()


def test_tour_prints_both_configurations_and_checks() -> None:
    result = runner.invoke(app, ["tour"])
    assert result.exit_code == 0, result.output
    out = result.output
    assert "configuration 1" in out and "configuration 2" in out
    assert out.count("weight check") == 2
    assert "all converged: True" in out
    assert "2x stiffer" in out


def test_model_summary() -> None:
    result = runner.invoke(app, ["model", "exo2d"])
    assert result.exit_code == 0
    assert "planar base" in result.output and "left_knee" in result.output


def test_bad_model_is_a_clean_error(tmp_path) -> None:  # type: ignore[no-untyped-def]
    proc = subprocess.run(
        [sys.executable, "-c", "from castigliano.cli import main; main()", "model", str(tmp_path / "x.toml")],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 2
    assert "error:" in proc.stderr and "not found" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_estimate_refuses_to_overwrite_its_input_and_a_cutoff_above_nyquist(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from typer.testing import CliRunner

    import castigliano as cg
    from castigliano.cli import app
    from test_pipeline import handwritten_csv

    log = tmp_path / "mylog.csv"
    handwritten_csv(cg.load_model("exo2d"), log)
    before = log.read_bytes()
    res = CliRunner().invoke(app, ["estimate", str(log), "-o", str(log)])
    assert res.exit_code != 0 and "--force" in str(res.exception) and log.read_bytes() == before
    assert isinstance(res.exception, cg.CastiglianoError)
    res = CliRunner().invoke(app, ["estimate", str(log), "-o", str(tmp_path / "e.csv"), "--cutoff", "80"])
    assert res.exit_code != 0 and "Nyquist" in str(res.exception)  # the hand-written log is at 100 Hz
    assert isinstance(res.exception, cg.InputError) and res.exception.parameter == "cutoff"
