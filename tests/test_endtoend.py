"""The main job end to end on a short simulated log: simulate → estimate → validate → report."""

from __future__ import annotations

import numpy as np
import pytest
from typer.testing import CliRunner

import castigliano as cg
from castigliano.cli import app
from castigliano.io import read_log
from castigliano.pipeline import scored_rows
from castigliano.validation import validate

pytest.importorskip("mujoco")
runner = CliRunner()


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):  # type: ignore[no-untyped-def]
    d = tmp_path_factory.mktemp("e2e")
    res = runner.invoke(app, ["simulate", "config2", "-o", str(d / "log.parquet"), "--duration", "2"])
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["estimate", str(d / "log.parquet"), "-m", "exo2d", "-o", str(d / "est.parquet")])
    assert res.exit_code == 0, res.output
    return d


def test_estimate_keeps_every_row_and_beats_pinv(workdir) -> None:  # type: ignore[no-untyped-def]
    log, est = read_log(workdir / "log.parquet"), read_log(workdir / "est.parquet")
    assert len(est) == len(log) and np.array_equal(est["time"], log["time"])
    weight = cg.load_model("exo2d").weight
    v = validate(est, reference="meas", weight=weight, rows=scored_rows(est))
    e_fz = max(v.metric(f"{c}.Fz", "energy", "rmse_pct_bw") for c in ("left", "right"))
    p_fz = max(v.metric(f"{c}.Fz", "pinv", "rmse_pct_bw") for c in ("left", "right"))
    assert e_fz < 2.0  # % of body weight, against the simulated force plates
    assert p_fz > 5 * e_fz  # the step stance: the minimum-norm split is wrong
    assert v.ratio("left.Fx") > 10


def test_validate_and_report_commands(workdir) -> None:  # type: ignore[no-untyped-def]
    res = runner.invoke(app, ["validate", str(workdir / "est.parquet"), "-o", str(workdir / "m.csv")])
    assert res.exit_code == 0, res.output
    assert "energy" in res.output and "left.Fz" in res.output and (workdir / "m.csv").exists()
    res = runner.invoke(app, ["report", str(workdir / "est.parquet"), "-o", str(workdir / "report")])
    assert res.exit_code == 0, res.output
    index = workdir / "report" / "index.html"
    assert index.exists() and "left.Fz" in index.read_text()
    assert list((workdir / "report").glob("*.png"))


def test_scenarios_simulate_in_parallel_processes_like_in_this_one() -> None:
    from castigliano.demo import simulate_all

    model = cg.load_model("exo2d")
    par = simulate_all(model, ["config1", "config2"], duration=0.2, workers=2)
    one = simulate_all(model, ["config2"], duration=0.2, workers=1)
    assert set(par) == {"config1", "config2"}
    assert par["config2"].log.equals(one["config2"].log)  # deterministic: the same log either way


def test_worker_processes_simulate_the_callers_model() -> None:
    from castigliano.demo import simulate_all
    from castigliano.sensitivity import perturbed_model, scale_masses

    heavy = perturbed_model(cg.load_model("exo2d"), scale_masses(1.1, ("payload",)))  # +2 kg, same file
    runs = simulate_all(heavy, ["config1", "config2"], duration=0.5, workers=2)
    log = runs["config2"].log
    fz = (log["true.left.Fz"] + log["true.right.Fz"]).to_numpy()[-200:].mean()
    assert abs(fz - heavy.weight) < 0.01 * heavy.weight  # the plates weigh the edited model (+19.6 N)
