"""The chunked pipeline (castigliano.chunked): a long log in windows gives the one-shot result.

The log: two steps of exo2d (exact kinematics, true contact flags) mirrored end to end, at 100 Hz,
with NaN gaps and a hole in time; the blocks are cut at awkward rows (a prime block length, a cut
on a handover row, a cut one row after a NaN gap, a cut at the hole).
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from castigliano.chunked import Window, estimate_file_chunked, halo_rows, plan_windows
from castigliano.io import LogWindows
from castigliano.pipeline import estimate_file
from castigliano.signals import SignalOptions, prepare
from test_signals import walk_log
from tolerances import EXACT, SOLVER, rel_err

RATE = 100.0


@pytest.fixture(scope="module")
def long_log(model, tmp_path_factory):  # type: ignore[no-untyped-def]
    df, (t, base, J, C, _) = walk_log(model, rate=RATE)
    df["contact.left"], df["contact.right"] = C[:, 0].astype(float), C[:, 1].astype(float)
    for k, j in enumerate(model.element_names):  # motor encoders: some deflection of each SEA
        if f"q.{j}" in df.columns:
            df[f"motor.{j}"] = df[f"q.{j}"] + 0.01 * np.sin(2 * np.pi * (0.5 + 0.1 * k) * t)
    parts = [df if k % 2 == 0 else df.iloc[::-1] for k in range(16)]  # 32 s, continuous (mirrored)
    big = pd.concat([p.iloc[1:] if k else p for k, p in enumerate(parts)], ignore_index=True)
    big["time"] = np.arange(len(big)) / RATE
    big.loc[1500:, "time"] += 0.5  # a hole in time: two segments
    big.loc[[700, 701, 2410], "q.left_knee"] = np.nan  # short NaN gaps, bridged
    path = tmp_path_factory.mktemp("chunked") / "long.parquet"
    big.to_parquet(path, index=False)
    return path, big


def _cuts_of_interest(big: pd.DataFrame) -> list[int]:
    flags = big[["contact.left", "contact.right"]].to_numpy()
    changes = np.flatnonzero(np.any(flags[1:] != flags[:-1], axis=1)) + 1
    return [int(changes[3]), 702, 1500]


def test_windows_tile_the_log():
    ws = plan_windows(1000, 137, 50)
    assert ws[0] == Window(0, 0, 137, 187) and ws[-1].keep_stop == 1000 and ws[-1].stop == 1000
    kept = np.concatenate([np.arange(w.keep_start, w.keep_stop) for w in ws])
    assert np.array_equal(kept, np.arange(1000))


def test_windows_read_the_file_in_order(long_log):
    path, big = long_log
    r = LogWindows(path, batch_rows=100)
    assert r.n_rows == len(big)
    for a, b in ((0, 400), (300, 900), (850, 851), (2000, len(big))):
        got = r.read(a, b)
        assert got["q.left_hip"].to_numpy() == pytest.approx(big["q.left_hip"].to_numpy()[a:b], nan_ok=True)
    with pytest.raises(ValueError):
        r.read(0, 10)  # released


def test_a_window_with_the_carried_odometry_has_the_whole_logs_signals(model, long_log):
    """The signal stage of a window (the whole log's rate, its holes in time, the carried anchor
    position and anchors) equals the one-shot signals on the kept rows to round-off."""
    from castigliano.chunked import _carry, _Odometry, _window_info
    from castigliano.io import segments_of, validate_log

    path, big = long_log
    opts = SignalOptions()
    info = validate_log(big, model)
    whole = prepare(big, model, opts, info=info)
    h = halo_rows(RATE, opts)
    t = big["time"].to_numpy()
    segs = segments_of(t, info.dt)
    for k0 in _cuts_of_interest(big)[:2]:
        w = Window(max(0, k0 - h), k0, min(len(big), k0 + 300), min(len(big), k0 + 300 + h))
        odo = _Odometry(whole.anchors.anchor.astype(np.int8), [], [])
        odo.position, odo.position_row = whole.anchors.position[k0 - 1], k0 - 1
        df = big.iloc[w.start : w.stop].reset_index(drop=True)
        winfo = _window_info(df, model, opts, w, info.rate, info.dt, segs, info.irregular)
        sig = prepare(df, model, opts, info=winfo, carry=_carry(odo, w, segs))
        kept = slice(w.keep_start - w.start, w.keep_stop - w.start)
        rows = slice(w.keep_start, w.keep_stop)
        for name in ("Q", "QD"):
            assert rel_err(getattr(sig, name)[kept], getattr(whole, name)[rows]) < EXACT, name
        assert np.array_equal(sig.contacts[kept], whole.contacts[rows])
        assert np.array_equal(sig.flags[kept], whole.flags[rows])


def _tolerance(column: str) -> float:
    """Round-off for every column but the fused estimator's and the contact-mode posterior's: the
    fixed point's solve runs in chains aligned on the log's rows (pipeline.CHAIN_S), so a row solves
    from the same start in any block. The fused estimator's answer depends on where its running
    statistics and its energy warm starts begin (one second before the block), the posterior on
    the HMM's sweeps over blocks: both to the solver's tolerance."""
    return SOLVER if column.startswith("fused.") or column.endswith(".p") else EXACT


def _scale(column: str, x: np.ndarray) -> float:
    """The magnitude round-off is relative to. A ``state.*`` column is a configuration, closed from the
    legs' lengths [m] and angles [rad] (~1): the fixed point's pelvis slide (~1e-4 m) is the difference
    of positions of ~1 m and carries their ulps (measured 2e-16 m, i.e. 1.5e-12 of its own size)."""
    peak = float(np.max(np.abs(x)))
    return max(peak, 1.0) if column.startswith("state.") else peak


@pytest.mark.parametrize("contacts", ["trust", "check"])
def test_chunked_estimates_equal_the_one_shot(model, long_log, tmp_path, contacts):
    """Blocks of 347 rows (and cuts on a handover, after a NaN gap, at the hole): the same table as
    the one-shot pipeline, the deflection fixed point and the fused estimator (its running
    statistics) included, to round-off (see _tolerance)."""
    path, big = long_log
    meths = "energy,pinv,fused"
    fo = {"dynamics_window": 20.0}  # the fused memory in samples (the halo covers 30 of them): a short test log
    one = estimate_file(path, tmp_path / "one.parquet", model, meths, contacts=contacts, chunk=False,
                        estimator_options=fo)  # fmt: skip
    a = pd.read_parquet(one.output)
    for block in (347, 1500):
        res = estimate_file_chunked(path, tmp_path / f"chk{block}.parquet", model, meths, contacts=contacts,
                                    block_rows=block, estimator_options=fo)  # fmt: skip
        b = pd.read_parquet(res.output)
        assert list(b.columns) == list(a.columns) and len(b) == len(a)
        for c in a.columns:
            x, y = a[c].to_numpy(), b[c].to_numpy()
            if x.dtype.kind == "f":
                assert np.array_equal(np.isnan(x), np.isnan(y)), c
                fin = np.isfinite(x)
                if fin.any():
                    err = float(np.max(np.abs(y[fin] - x[fin]))) / max(_scale(c, x[fin]), 1e-300)
                    assert err < _tolerance(c), (c, err)
            else:
                assert np.array_equal(x, y), c
        assert res.rows_ok == one.rows_ok
        assert any(c.endswith(".p") for c in a.columns) == (contacts == "check")
    assert any("odometry fixed point" in n for n in one.notes)


def test_chunked_reads_csv_and_names_bad_rows(model, long_log, tmp_path):
    from castigliano.errors import LogError

    _, big = long_log
    csv = tmp_path / "long.csv"
    big.iloc[:1200].to_csv(csv, index=False)
    res = estimate_file_chunked(csv, tmp_path / "est.csv", model, "energy", block_rows=400, contacts="trust")
    one = estimate_file(csv, tmp_path / "one.csv", model, "energy", contacts="trust", chunk=False)
    back, ref = pd.read_csv(res.output), pd.read_csv(one.output)
    assert len(back) == 1200 and res.rows_ok == one.rows_ok
    x, y = back["energy.left.Fz"].to_numpy(), ref["energy.left.Fz"].to_numpy()
    assert np.array_equal(np.isnan(x), np.isnan(y)) and rel_err(x[np.isfinite(y)], y[np.isfinite(y)]) < SOLVER
    bad = big.iloc[:1200].copy()
    bad.loc[900, "time"] = bad.loc[899, "time"]  # repeated time, in the third block
    bad.to_parquet(tmp_path / "bad.parquet", index=False)
    with pytest.raises(LogError) as exc:
        estimate_file_chunked(tmp_path / "bad.parquet", tmp_path / "x.parquet", model, "energy", block_rows=400)
    assert exc.value.row == 900 and exc.value.column == "time"


def test_the_cli_estimates_in_blocks_when_asked(model, long_log, tmp_path):
    """``castigliano estimate --chunked`` on a log far below the automatic threshold: the one-shot
    table, and the summary says how it was cut."""
    from typer.testing import CliRunner

    from castigliano.cli import app

    path, _ = long_log
    runner = CliRunner()
    r1 = runner.invoke(
        app, ["estimate", str(path), "-o", str(tmp_path / "a.parquet"), "--method", "pinv", "--one-shot"]
    )
    r2 = runner.invoke(app, ["estimate", str(path), "-o", str(tmp_path / "b.parquet"), "--method", "pinv", "--chunked"])
    assert r1.exit_code == 0 and r2.exit_code == 0, r2.output
    assert "chunked:" in r2.output and "chunked:" not in r1.output
    a, b = pd.read_parquet(tmp_path / "a.parquet"), pd.read_parquet(tmp_path / "b.parquet")
    assert list(a.columns) == list(b.columns)
    x, y = b["pinv.left.Fz"].to_numpy(), a["pinv.left.Fz"].to_numpy()
    fin = np.isfinite(y)
    assert np.array_equal(fin, np.isfinite(x)) and rel_err(x[fin], y[fin]) < SOLVER


def test_check_without_flags_is_refused_in_blocks(model, long_log, tmp_path):
    """Without contact flags ``check`` runs as ``detect`` (one shot): the chunked path says so."""
    from castigliano.errors import InputError

    _, big = long_log
    bare = big.drop(columns=["contact.left", "contact.right"]).iloc[:900]
    bare.to_parquet(tmp_path / "bare.parquet", index=False)
    with pytest.raises(InputError) as exc:
        estimate_file_chunked(tmp_path / "bare.parquet", tmp_path / "x.parquet", model, "pinv", block_rows=300)
    assert exc.value.parameter == "contacts" and "detect" in str(exc.value)


def test_the_last_pass_kept_is_the_final_solve(model, long_log, tmp_path, monkeypatch):
    """A fixed point that converges in its second pass: the driver's columns kept from that pass
    (chunked._Stored) are the table the final sweep makes when it solves the rows again."""
    import castigliano.chunked as ch

    path, big = long_log
    small = tmp_path / "small.parquet"
    big.iloc[:1400].to_parquet(small, index=False)
    probe = estimate_file_chunked(small, tmp_path / "p.parquet", model, "energy", contacts="trust", block_rows=400,
                                  tol=0.0, max_passes=2)  # fmt: skip
    note = next(n for n in probe.notes if "odometry fixed point" in n)
    c1, c2 = (float(x) for x in note.split("rows: ")[1].split(";")[0].split(", "))
    assert c2 < c1
    tol = 0.5 * (c1 + c2)  # converged in pass 2
    kept = estimate_file_chunked(small, tmp_path / "k.parquet", model, "energy,pinv", contacts="trust",
                                 block_rows=400, tol=tol)  # fmt: skip
    monkeypatch.setattr(ch._Stored, "MARGIN", 0.0)  # nothing kept: the final sweep solves again
    again = estimate_file_chunked(small, tmp_path / "a.parquet", model, "energy,pinv", contacts="trust",
                                  block_rows=400, tol=tol)  # fmt: skip
    assert any("converged in 2 passes" in n for n in kept.notes)
    a, b = pd.read_parquet(kept.output), pd.read_parquet(again.output)
    assert list(a.columns) == list(b.columns)
    for c in a.columns:
        x, y = a[c].to_numpy(), b[c].to_numpy()
        assert np.array_equal(x, y, equal_nan=x.dtype.kind == "f"), c


def test_independent_chains_solve_as_separate_batches(model):
    """``estimate_batch(chains=)``: each chain is solved as a batch of its own rows (its first row
    cold), whatever the number of threads; one chain is the plain batch."""
    import numba

    from castigliano.errors import InputError
    from castigliano.estimators import EnergyEstimator, FusedEstimator
    from conftest import random_stances

    Q, QD, QDD = random_stances(model, 60, seed=3)
    C = np.ones((60, 2), dtype=bool)
    C[25:31, 1] = False  # a contact change inside a chain
    est = EnergyEstimator(model)
    whole = est.estimate_batch(Q, QD, QDD, contacts=C)
    one = est.estimate_batch(Q, QD, QDD, contacts=C, chains=[])
    assert np.array_equal(one.wrench, whole.wrench) and np.array_equal(one.status, whole.status)
    cuts = [0, 17, 40]
    threads = numba.get_num_threads()
    try:
        results = []
        for n in sorted({1, threads}):
            numba.set_num_threads(n)
            results.append(est.estimate_batch(Q, QD, QDD, contacts=C, chains=cuts))
    finally:
        numba.set_num_threads(threads)
    for r in results[1:]:
        assert np.array_equal(r.wrench, results[0].wrench) and np.array_equal(r.deflection, results[0].deflection)
    for a, b in zip(cuts, [*cuts[1:], 60], strict=True):
        alone = est.estimate_batch(Q[a:b], QD[a:b], QDD[a:b], contacts=C[a:b])
        assert np.array_equal(results[0].wrench[a:b], alone.wrench)
        assert np.array_equal(results[0].iterations[a:b], alone.iterations)
    with pytest.raises(InputError) as exc:
        est.estimate_batch(Q, QD, QDD, contacts=C, chains=[0, 30, 20])
    assert exc.value.parameter == "chains"
    assert not FusedEstimator(model).supports_chains


def test_the_contact_checks_sweeps_carry_across_their_blocks(model, long_log, tmp_path, monkeypatch):
    """The check's forward and backward sweeps over its files (``_ModesState.finish``) in blocks of
    701 rows give the table of one block: the HMM's state is carried, the same operations row by row."""
    import castigliano.chunked as chunked

    path, _ = long_log
    kw = {"contacts": "check", "block_rows": 1500}
    one = pd.read_parquet(estimate_file_chunked(path, tmp_path / "a.parquet", model, "energy", **kw).output)
    monkeypatch.setattr(chunked, "_SWEEP_ROWS", 701)
    many = pd.read_parquet(estimate_file_chunked(path, tmp_path / "b.parquet", model, "energy", **kw).output)
    assert len(one) > 3 * 701 and list(one.columns) == list(many.columns)
    for c in one.columns:
        x, y = one[c].to_numpy(), many[c].to_numpy()
        if x.dtype.kind == "f":
            assert np.array_equal(np.isnan(x), np.isnan(y)), c
            fin = np.isfinite(x)
            assert not fin.any() or rel_err(y[fin], x[fin]) < EXACT, c
        else:
            assert np.array_equal(x, y), c
