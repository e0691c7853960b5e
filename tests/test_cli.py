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
