"""The odometry comparison command (castigliano.bench.odometry) on a short simulated log."""

from __future__ import annotations

import pytest

import castigliano as cg

pytest.importorskip("mujoco")


def test_odometry_comparison_runs_on_a_short_bench_log(tmp_path, capsys) -> None:  # type: ignore[no-untyped-def]
    from castigliano.bench import simulate
    from castigliano.bench.odometry import VARIANTS, compare, main
    from castigliano.io import write_table

    model = cg.load_model("exo2d")
    log = simulate(model, "config2", duration=2.0).log
    t = compare(log, model)
    assert list(t["variant"]) == list(VARIANTS)
    assert (t["Fz raw"] >= t["Fz in band"]).all()  # the plates' content above the cutoff only adds
    assert t.loc[t["variant"] == "fused + deflections", "passes"].iloc[0] >= 2
    path = write_table(log, tmp_path / "log.parquet")
    assert main([str(path)]) == 0
    assert "rms above 6 Hz" in capsys.readouterr().out
