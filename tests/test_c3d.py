"""C3D force plates (castigliano.c3d): reading, the plate pose, time alignment, the estimate table.

Every C3D file is written here by ezc3d (tests/c3dfiles.py) from a known ground reaction; the
channels are stored as 32-bit floats, hence the FLOAT32 tolerance where a wrench is recovered
from a file.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

import castigliano as cg
from c3dfiles import Plate, channels_for, rectangle, write_c3d
from castigliano.c3d import (
    C3DPlates,
    _lagged_moments,
    align,
    attach_plates,
    read_plate_setup,
    read_plates,
)
from castigliano.errors import AlignmentError, InputError
from tolerances import EXACT, FLOAT32, rel_err

ezc3d = pytest.importorskip("ezc3d")

ANALOG_UNITS_MM = ["N", "N", "N", "Nmm", "Nmm", "Nmm"]


def _wrench(S: int, seed: int = 0, fz: float = 600.0) -> tuple[np.ndarray, np.ndarray]:
    """A random ground reaction (S, 3) [N] and moment (S, 3) [N m]: pushing up, sheared, twisted."""
    rng = np.random.default_rng(seed)
    F = np.column_stack([rng.normal(0, 40, S), rng.normal(0, 25, S), fz + rng.normal(0, 80, S)])
    M = rng.normal(0, 8, (S, 3))
    return F, M


def _two_plates(rng: np.random.Generator) -> list[Plate]:
    cal = np.eye(6) * np.array([500, 500, 1000, 400, 400, 200.0]) + rng.normal(0, 5, (6, 6))
    return [
        Plate(rectangle(0, 0, 600, 400), np.array([1.5, -2.0, -40.0])),  # TYPE 2, ORIGIN z < 0
        Plate(rectangle(650, -100, 500, 500, z=3.0), np.array([0.0, 0.0, 38.5]), type=4, cal=cal),  # z > 0: negated
    ]


@pytest.fixture(scope="module")
def two_plate_file(tmp_path_factory):  # type: ignore[no-untyped-def]
    """A TYPE 2 plate (N, N mm channels, SCALE and GEN_SCALE not 1) and a TYPE 4 plate (volts through
    CAL_MATRIX), 2000 Hz analogs, 200 Hz points, POINT:UNITS mm; a known wrench about a known point each."""
    rng = np.random.default_rng(7)
    plates = _two_plates(rng)
    S = 800
    (F1, M1), (F2, M2) = _wrench(S, 1), _wrench(S, 2, fz=450.0)
    q1, q2 = np.array([0.31, 0.17, 0.0]), np.array([0.92, 0.12, 0.003])  # [m] the moments' points
    ch = np.vstack([channels_for(plates[0], F1, M1, q1, 1e-3, 1e-3), channels_for(plates[1], F2, M2, q2, 1e-3, 1e-3)])
    path = tmp_path_factory.mktemp("c3d") / "two.c3d"
    write_c3d(path, plates, ch, analog_units=ANALOG_UNITS_MM + ["V"] * 6, scale=[0.5, 2.0, 1.5] + [1.0] * 9,
              gen_scale=0.25)  # fmt: skip
    return path, plates, ((F1, M1, q1), (F2, M2, q2))


def test_type2_and_type4_plates_recover_the_known_wrench(two_plate_file) -> None:  # type: ignore[no-untyped-def]
    path, plates, truth = two_plate_file
    rec = read_plates(path)
    assert isinstance(rec, C3DPlates) and [p.type for p in rec.plates] == [2, 4]
    assert rec.analog_rate == 2000.0 and rec.point_units == "mm" and rec.time.shape == (800,)
    assert np.allclose(np.diff(rec.time), 1 / 2000.0, rtol=0, atol=EXACT)
    assert any("ORIGIN" in n and "negated" in n for n in rec.notes)  # plate 2's ORIGIN had z > 0
    for p, (F, M, q) in zip(rec.plates, truth):
        assert rel_err(p.force_in_lab, F) < FLOAT32
        assert rel_err(p.moment_about(q), M) < FLOAT32
        assert rel_err(p.centre_in_lab, np.asarray(plates[p.index - 1].corners).mean(axis=0) * 1e-3) < EXACT
        assert np.allclose(p.normal_in_lab, [0, 0, 1], atol=EXACT)  # z-down plates in a z-up lab


def test_the_plates_agree_with_ezc3d_force_platform_module(two_plate_file) -> None:  # type: ignore[no-untyped-def]
    """ezc3d's own ForcePlatforms (the load on the plate, N mm) is an independent computation."""
    path, _, _ = two_plate_file
    rec = read_plates(path)
    theirs = ezc3d.c3d(str(path), extract_forceplat_data=True)["data"]["platform"]
    for p, q in zip(rec.plates, theirs):
        assert rel_err(p.force_in_lab, -q["force"].T) < EXACT
        assert rel_err(p.moment_about(p.centre_in_lab), -q["moment"].T * 1e-3) < EXACT
        assert rel_err(p.cop, q["center_of_pressure"].T * 1e-3) < EXACT
        assert rel_err(p.free_moment, -(q["Tz"].T @ p.normal_in_lab) * 1e-3) < EXACT


def test_cop_and_free_moment_of_a_force_at_a_known_point(tmp_path: Path) -> None:
    """A force applied at a point of the surface with a twist about the normal: the CoP is that
    point and the free moment that twist, whatever the shear and the plate's origin offset."""
    plate = Plate(rectangle(100, 200, 500, 400, z=2.0), np.array([4.0, -3.0, -45.0]))
    S = 400
    t = np.arange(S) / 2000.0
    cop = np.column_stack([0.3 + 0.1 * np.sin(3 * t), 0.35 + 0.05 * np.cos(2 * t), np.full(S, 0.002)])  # [m] lab
    F = np.column_stack([30 * np.sin(5 * t), -20 + 0 * t, 500 + 100 * np.cos(4 * t)])
    F[:20, 2] = 5.0  # below the 10 N threshold: CoP and free moment NaN
    tz = 3.0 * np.sin(7 * t)
    M0 = np.cross(cop, F) + np.column_stack([0 * t, 0 * t, tz])  # about the lab origin: the force at `cop`, the twist
    ch = channels_for(plate, F, M0, np.zeros(3), 1e-3, 1e-3)
    path = write_c3d(tmp_path / "cop.c3d", [plate], ch, analog_units=ANALOG_UNITS_MM)
    p = read_plates(path).plates[0]
    assert np.isnan(p.cop[:20]).all() and np.isnan(p.free_moment[:20]).all()
    assert rel_err(p.cop[20:], cop[20:]) < FLOAT32
    assert rel_err(p.free_moment[20:], tz[20:]) < FLOAT32
    # the standard horizontal-plate formulas about the surface centre C: x = x_C - My/Fz, y = y_C + Mx/Fz
    Mc = p.moment_about(p.centre_in_lab)
    fz = p.force_in_lab[20:, 2]
    assert rel_err(p.cop[20:, 0], p.centre_in_lab[0] - Mc[20:, 1] / fz) < EXACT
    assert rel_err(p.cop[20:, 1], p.centre_in_lab[1] + Mc[20:, 0] / fz) < EXACT


def test_metres_and_millimetres_give_the_same_plate(tmp_path: Path) -> None:
    F, M = _wrench(200, 3)
    q = np.array([0.2, 0.2, 0.0])
    mm = Plate(rectangle(0, 0, 600, 400), np.array([0.0, 0.0, -40.0]))
    m = Plate(rectangle(0, 0, 0.6, 0.4), np.array([0.0, 0.0, -0.04]))
    a = read_plates(write_c3d(tmp_path / "mm.c3d", [mm], channels_for(mm, F, M, q, 1e-3, 1e-3),
                              analog_units=ANALOG_UNITS_MM)).plates[0]  # fmt: skip
    b = read_plates(write_c3d(tmp_path / "m.c3d", [m], channels_for(m, F, M, q, 1.0, 1.0), point_units="m",
                              analog_units=["N"] * 3 + ["N.m"] * 3)).plates[0]  # fmt: skip
    assert rel_err(a.moment_about(q), M) < FLOAT32 and rel_err(b.moment_about(q), M) < FLOAT32
    assert rel_err(a.cop, b.cop) < FLOAT32 and rel_err(a.corners_in_lab, b.corners_in_lab) < FLOAT32
    # no POINT:UNITS: told from the plate's size, and said
    c = read_plates(write_c3d(tmp_path / "none.c3d", [mm], channels_for(mm, F, M, q, 1e-3, 1e-3), point_units=None,
                              analog_units=ANALOG_UNITS_MM))  # fmt: skip
    assert any("POINT:UNITS missing" in n for n in c.notes) and rel_err(c.plates[0].cop, a.cop) < EXACT
    # units that contradict the plate's size are refused
    bad = write_c3d(tmp_path / "bad.c3d", [mm], channels_for(mm, F, M, q, 1e-3, 1e-3), point_units="m",
                    analog_units=ANALOG_UNITS_MM)  # fmt: skip
    with pytest.raises(InputError, match="600 m wide") as e:
        read_plates(bad)
    assert e.value.parameter == "POINT:UNITS"


def test_the_load_convention_is_checked(tmp_path: Path) -> None:
    plate = Plate(rectangle(0, 0, 600, 400), np.array([0.0, 0.0, -40.0]))
    F, M = _wrench(200, 4)
    q = np.array([0.3, 0.2, 0.0])
    path = write_c3d(tmp_path / "r.c3d", [plate], -channels_for(plate, F, M, q, 1e-3, 1e-3),
                     analog_units=ANALOG_UNITS_MM)  # fmt: skip  (the reaction stored, not the applied load)
    with pytest.raises(InputError, match="load='reaction'") as e:
        read_plates(path)
    assert e.value.parameter == "load"
    assert rel_err(read_plates(path, load="reaction").plates[0].force_in_lab, F) < FLOAT32


def _good(tmp_path: Path, **kw):  # type: ignore[no-untyped-def]
    plate = kw.pop("plate", Plate(rectangle(0, 0, 600, 400), np.array([0.0, 0.0, -40.0])))
    F, M = _wrench(200, 5)
    ch = channels_for(plate, F, M, np.array([0.3, 0.2, 0.0]), 1e-3, 1e-3)
    return write_c3d(tmp_path / "f.c3d", [plate], ch, analog_units=ANALOG_UNITS_MM, **kw)


@pytest.mark.parametrize(
    ("kw", "parameter", "text"),
    [
        ({"used": 0}, "FORCE_PLATFORM:USED", "no force plates"),
        ({"omit": ["CORNERS"]}, "FORCE_PLATFORM:CORNERS", "FORCE_PLATFORM:CORNERS (is empty|has)"),
        ({"omit": ["ORIGIN"]}, "FORCE_PLATFORM:ORIGIN", "FORCE_PLATFORM:ORIGIN (is empty|has)"),
        ({"omit": ["CHANNEL"]}, "FORCE_PLATFORM:CHANNEL", "FORCE_PLATFORM:CHANNEL (is empty|has)"),
        ({"omit": ["TYPE"]}, "FORCE_PLATFORM:TYPE", "FORCE_PLATFORM:TYPE (is empty|has)"),
        ({"used": 2}, "FORCE_PLATFORM:TYPE", "needs 2"),
        ({"plate": Plate(rectangle(0, 0, 600, 400), np.zeros(3), type=3)}, "FORCE_PLATFORM:TYPE", "TYPE 3"),
        ({"plate": Plate(rectangle(0, 0, 600, 400), np.zeros(3), channels=[1, 2, 3, 4, 5, 9])},
         "FORCE_PLATFORM:CHANNEL", "channel 9"),
        ({"plate": Plate(rectangle(0, 0, 600, 400), np.zeros(3), type=4, cal=np.eye(6)), "omit": ["CAL_MATRIX"]},
         "FORCE_PLATFORM:CAL_MATRIX", "CAL_MATRIX is empty"),
        ({"plate": Plate(np.zeros((4, 3)), np.zeros(3))}, "POINT:UNITS", "0 m wide"),
    ],
)
def test_bad_files_are_named(tmp_path: Path, kw: dict, parameter: str, text: str) -> None:
    path = _good(tmp_path, **kw)
    with pytest.raises(InputError, match=text) as e:
        read_plates(path)
    assert e.value.parameter == parameter and str(path) in str(e.value)


def test_a_file_without_plates_or_not_a_c3d(tmp_path: Path) -> None:
    c = ezc3d.c3d()  # markers only: no FORCE_PLATFORM group
    c["parameters"]["POINT"]["RATE"]["value"] = [100]
    c["parameters"]["POINT"]["LABELS"]["value"] = ("m",)
    c["data"]["points"] = np.ones((4, 1, 10))
    c.write(str(tmp_path / "markers.c3d"))
    with pytest.raises(InputError, match="no force plates") as e:
        read_plates(tmp_path / "markers.c3d")
    assert e.value.parameter == "FORCE_PLATFORM:USED"
    (tmp_path / "text.c3d").write_text("time,q\n0,1\n")
    with pytest.raises(InputError, match="not a readable C3D") as e:
        read_plates(tmp_path / "text.c3d")
    assert e.value.parameter == "c3d"
    with pytest.raises(InputError, match="no such file"):
        read_plates(tmp_path / "missing.c3d")


def test_without_ezc3d_the_extra_is_named(monkeypatch, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    import sys

    from castigliano.errors import MissingExtraError

    monkeypatch.setitem(sys.modules, "ezc3d", None)  # import ezc3d raises ImportError
    with pytest.raises(MissingExtraError, match=r"pip install 'castigliano\[c3d\]'"):
        read_plates(tmp_path / "trial.c3d")


# -- FORCE_PLATFORM:ZERO: the baseline -------------------------------------------------------------------


#: a constant offset per channel (channel units: N, N mm for the TYPE 2 plate; V for the TYPE 4 one)
CHANNEL_OFFSET = np.array([4.0, -3.0, 25.0, 900.0, -1500.0, 300.0, 0.02, -0.01, 0.05, 0.004, -0.006, 0.002])


def _zero_files(tmp_path: Path, zero: tuple[int, ...] | None, *, unloaded_frames: int = 20):  # type: ignore[no-untyped-def]
    """The two plates (TYPE 2 and TYPE 4) unloaded over their first ``unloaded_frames`` point frames
    (10 analog samples each), then loaded: the clean file (ZERO = (0, 0)) and the same channels plus
    :data:`CHANNEL_OFFSET` with ``ZERO = zero``."""
    plates = _two_plates(np.random.default_rng(11))
    S, k = 800, 10 * unloaded_frames
    (F1, M1), (F2, M2) = _wrench(S, 21), _wrench(S, 22, fz=450.0)
    for F, M in ((F1, M1), (F2, M2)):
        F[:k] = 0.0
        M[:k] = 0.0
    ch = np.vstack([channels_for(plates[0], F1, M1, np.array([0.31, 0.17, 0.0]), 1e-3, 1e-3),
                    channels_for(plates[1], F2, M2, np.array([0.92, 0.12, 0.003]), 1e-3, 1e-3)])  # fmt: skip
    units = ANALOG_UNITS_MM + ["V"] * 6
    clean = write_c3d(tmp_path / "clean.c3d", plates, ch, analog_units=units)
    offset = write_c3d(tmp_path / "offset.c3d", plates, ch + CHANNEL_OFFSET[:, None], analog_units=units, zero=zero)
    return clean, offset, plates


def _same_plates(a: C3DPlates, b: C3DPlates, tol: float) -> None:
    for p, q in zip(a.plates, b.plates, strict=True):
        assert rel_err(p.force_in_lab, q.force_in_lab) < tol and rel_err(p.moment_at_origin, q.moment_at_origin) < tol
        loaded = np.isfinite(q.cop[:, 0])
        assert np.array_equal(np.isfinite(p.cop[:, 0]), loaded) and loaded.sum() > 500
        assert rel_err(p.cop[loaded], q.cop[loaded]) < tol
        assert rel_err(p.free_moment[loaded], q.free_moment[loaded]) < tol


@pytest.mark.parametrize("zero", [(1, 10), (0, 10), (5, 20)])
def test_the_zero_baseline_removes_a_constant_channel_offset(tmp_path: Path, zero: tuple[int, int]) -> None:
    """A constant offset on every channel (before the calibration matrix for the TYPE 4 plate) and
    ZERO over unloaded frames: the wrenches are the offset-free file's; the baseline removed is the
    offset's wrench, said per plate in the notes."""
    clean, offset, plates = _zero_files(tmp_path, zero)
    ref, got = read_plates(clean), read_plates(offset)
    assert ref.zero_frames is None and got.zero_frames == (max(zero[0], 1), zero[1])
    _same_plates(got, ref, FLOAT32)
    for p, plate in zip(got.plates, plates):
        off = CHANNEL_OFFSET[6 * (p.index - 1) : 6 * p.index]
        if plate.type == 4:
            off = plate.cal @ off
        R = p.rotation_lab_plate
        assert rel_err(p.baseline_force_in_lab, -R @ off[:3]) < FLOAT32  # the reaction's share of the offset
        assert rel_err(p.baseline_moment_at_origin, -R @ off[3:] * 1e-3) < FLOAT32  # N mm and N·mm (POINT:UNITS)
        note = next(n for n in got.notes if n.startswith(f"force plate {p.index}: baseline"))
        assert f"frames {max(zero[0], 1)}-{zero[1]}" in note and f"|F| {np.linalg.norm(off[:3]):.2f} N" in note
    # without the correction, the offset stays: as ezc3d computes it (it does not apply ZERO)
    raw = read_plates(offset, zero=False)
    assert raw.zero_frames is None and any("not applied (zero=False)" in n for n in raw.notes)
    assert rel_err(raw.plates[0].force_in_lab[:100], np.tile(-raw.plates[0].rotation_lab_plate @ CHANNEL_OFFSET[:3],
                                                             (100, 1))) < FLOAT32  # fmt: skip
    theirs = ezc3d.c3d(str(offset), extract_forceplat_data=True)["data"]["platform"]
    for p, q in zip(raw.plates, theirs):
        assert rel_err(p.force_in_lab, -q["force"].T) < EXACT
        assert rel_err(p.moment_about(p.centre_in_lab), -q["moment"].T * 1e-3) < EXACT


def test_zero_0_0_or_absent_changes_nothing(tmp_path: Path) -> None:
    clean, offset, _ = _zero_files(tmp_path, (0, 0))
    got, raw = read_plates(offset), read_plates(offset, zero=False)
    assert got.zero_frames is None and any("(0, 0): no baseline" in n for n in got.notes)
    for p, q in zip(got.plates, raw.plates):
        assert np.array_equal(p.force_in_lab, q.force_in_lab) and not np.any(p.baseline_force_in_lab)
    assert rel_err(got.plates[0].force_in_lab, read_plates(clean).plates[0].force_in_lab) > 1e-3  # the offset kept
    (tmp_path / "default").mkdir()
    _, default, _ = _zero_files(tmp_path / "default", None)  # no ZERO given: ezc3d writes its placeholder (1, 0)
    assert list(ezc3d.c3d(str(default))["parameters"]["FORCE_PLATFORM"]["ZERO"]["value"]) == [1, 0]
    none = read_plates(default)
    assert none.zero_frames is None and any("(1, 0) ends at frame 0" in n for n in none.notes)
    assert np.array_equal(none.plates[1].force_in_lab, raw.plates[1].force_in_lab)


@pytest.mark.parametrize(
    ("zero", "text"),
    [((10, 5), "starts after it ends"), ((1, 81), "ends after the file's last frame \\(80\\)"),
     ((-1, 10), "negative"), ((1, 10, 20), "two integer frame numbers"), ((3,), "two integer")],
)
def test_a_bad_zero_range_is_refused(tmp_path: Path, zero: tuple[int, ...], text: str) -> None:
    _, offset, _ = _zero_files(tmp_path, zero)
    with pytest.raises(InputError, match=text) as e:
        read_plates(offset)
    assert e.value.parameter == "FORCE_PLATFORM:ZERO" and str(offset) in str(e.value) and "--no-zero" in str(e.value)
    assert read_plates(offset, zero=False).zero_frames is None  # the way out the message names


def test_cli_plates_says_the_baseline_and_no_zero_turns_it_off(tmp_path: Path) -> None:
    from castigliano.cli import app
    from castigliano.io import write_table

    est, c3d, toml, truth, offset = _bench(tmp_path, robot_rate=500.0)
    write_table(est, tmp_path / "est.parquet")
    e3d = ezc3d.c3d(str(c3d))  # the trial with an offset on the left plate's Fz channel and ZERO over unloaded frames
    e3d["data"]["analogs"][0, 2, :] += 30.0
    e3d["data"]["analogs"][0, :, :200] = 0.0  # frames 1-20 unloaded: the channels are 0 there ...
    e3d["data"]["analogs"][0, 2, :200] = 30.0  # ... but for the offset
    e3d["parameters"]["FORCE_PLATFORM"]["ZERO"]["value"] = np.array([1, 20])
    e3d.write(str(tmp_path / "zero.c3d"))
    args = ["plates", str(tmp_path / "zero.c3d"), "-e", str(tmp_path / "est.parquet"), "-p", str(toml),
            "--offset", str(offset)]  # fmt: skip
    res = CliRunner().invoke(app, [*args, "-o", str(tmp_path / "a.parquet")])
    assert res.exit_code == 0, res.output
    said = re.search(r"force plate 1: baseline of FORCE_PLATFORM:ZERO frames 1-20 subtracted: force \(([-+]0\.00), "
                     r"([-+]0\.00), \+30\.00\) N, \|F\| 30\.00 N", res.output)  # the reaction of +30 N on Fz
    assert said and "force plate 2: baseline" in res.output
    res = CliRunner().invoke(app, [*args, "--no-zero", "-o", str(tmp_path / "b.parquet")])
    assert res.exit_code == 0, res.output
    assert "FORCE_PLATFORM:ZERO = (1, 20) not applied (zero=False)" in res.output
    a, b = pd.read_parquet(tmp_path / "a.parquet"), pd.read_parquet(tmp_path / "b.parquet")
    inside = a["meas.left.Fz"].notna().to_numpy() & (a["time"].to_numpy() > offset + 0.2)  # the rows after frame 20
    assert rel_err(b["meas.left.Fz"][inside] - a["meas.left.Fz"][inside], np.full(inside.sum(), 30.0)) < FLOAT32
    assert rel_err(a["meas.left.Fz"][inside], truth["left"]["Fz"][inside]) < FLOAT32
    from castigliano.io import read_log

    kept = read_log(tmp_path / "a.parquet").attrs["c3d"]  # and kept in the table's attributes
    assert kept["zero_frames"] == [1, 20] and rel_err(kept["baseline_force_in_lab_n"]["1"], [0, 0, 30.0]) < FLOAT32


def test_a_loaded_zero_range_is_refused(tmp_path: Path) -> None:
    """ZERO over frames where the subject stands on the plates: subtracting it would make the plates
    pull once unloaded (a silent wrong answer): refused, naming the parameter."""
    plates = [Plate(rectangle(0, 0, 600, 400), np.array([0.0, 0.0, -40.0]))]
    S = 800
    F, M = _wrench(S, 23)
    F[400:] = 0.0  # loaded over the first half (ZERO's frames), then the foot is lifted
    M[400:] = 0.0
    ch = channels_for(plates[0], F, M, np.array([0.3, 0.2, 0.0]), 1e-3, 1e-3)
    path = write_c3d(tmp_path / "loaded.c3d", plates, ch, analog_units=ANALOG_UNITS_MM, zero=(1, 10))
    with pytest.raises(InputError, match="the plate was loaded during those frames") as e:
        read_plates(path)
    assert e.value.parameter == "FORCE_PLATFORM:ZERO" and "frames 1-10" in str(e.value)
    assert rel_err(read_plates(path, zero=False).plates[0].force_in_lab, F) < FLOAT32


@settings(max_examples=200, deadline=None)
@given(st.lists(st.one_of(st.integers(-5, 100), st.floats(allow_nan=True), st.text(max_size=2)), max_size=4),
       st.integers(0, 90))  # fmt: skip
def test_zero_parameter_parser_only_raises_input_errors(values: list, n_frames: int) -> None:  # type: ignore[type-arg]
    from castigliano.c3d import _zero_range

    params = {"FORCE_PLATFORM": {"ZERO": {"value": np.array(values, dtype=object)}}}
    notes: list[str] = []
    try:
        frames, samples = _zero_range(params, n_frames, 10 * n_frames, "f.c3d", True, notes)
    except InputError as e:
        assert e.parameter == "FORCE_PLATFORM:ZERO"
        return
    if frames is None:
        assert samples is None and notes
    else:
        a, b = frames
        assert 1 <= a <= b <= n_frames and samples == (10 * (a - 1), 10 * b)


# -- the plate setup and the transform ---------------------------------------------------------------------


def test_plate_setup_defaults_overrides_and_errors(tmp_path: Path) -> None:
    f = tmp_path / "plates.toml"
    f.write_text(
        '[lab_to_world]\nrpy = [0.0, 0.0, 1.5707963267948966]\ntranslation = [1.0, 2.0, 0.0]\n'
        '[[plate]]\nindex = 1\ncontact = "left"\n'
        '[[plate]]\nindex = 2\ncontact = "right"\ntranslation = [0.0, 0.0, -0.01]\n'
    )
    s = read_plate_setup(f)
    assert s.contacts == ["left", "right"] and s.load == "applied"
    a, b = s.plates
    assert rel_err(a.rotation_world_lab, np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]])) < EXACT
    assert rel_err(a.translation_world_lab, [1, 2, 0]) < EXACT and rel_err(b.translation_world_lab, [0, 0, -0.01]) < EXACT
    assert rel_err(b.rotation_world_lab, a.rotation_world_lab) < EXACT
    bad = [
        ({"plate": [{"index": 1, "contact": "l", "rotation": [[1, 0, 0], [0, 1, 0], [0, 0, 2]]}]}, "plate[1].rotation"),
        ({"plate": [{"index": 1, "contact": "l", "rotation": [[1, 0, 0], [0, -1, 0], [0, 0, 1]]}]}, "plate[1].rotation"),
        ({"plate": [{"index": 1, "contact": "l", "rpy": [0, 0, 0], "rotation": np.eye(3).tolist()}]}, "plate[1].rpy"),
        ({"plate": [{"index": 1, "contact": "l"}, {"index": 1, "contact": "r"}]}, "plate[2].index"),
        ({"plate": [{"index": 0, "contact": "l"}]}, "plate[1].index"),
        ({"plate": [{"index": 1}]}, "plate[1].contact"),
        ({"plate": [{"index": 1, "contact": "l", "translate": [0, 0, 0]}]}, "plate[1].translate"),
        ({"plate": [{"index": 1, "contact": "l", "translation": [0, 0]}]}, "plate[1].translation"),
        ({"plates": []}, "plates"),
        ({}, "plate"),
        ({"load": "pushed", "plate": [{"index": 1, "contact": "l"}]}, "load"),
    ]
    for spec, parameter in bad:
        with pytest.raises(InputError) as e:
            read_plate_setup(spec)
        assert e.value.parameter == parameter, (spec, e.value)
    (tmp_path / "broken.toml").write_text("[[plate]\nindex = 1")
    with pytest.raises(InputError, match="not a TOML file"):
        read_plate_setup(tmp_path / "broken.toml")


_values = st.recursive(
    st.none() | st.booleans() | st.integers(-3, 3) | st.floats(allow_nan=True) | st.text(max_size=4),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4),
    max_leaves=12,
)
_keys = st.sampled_from(["load", "moment_unit", "lab_to_world", "plate", "index", "contact", "rotation", "rpy",
                         "translation", "other"])  # fmt: skip


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(spec=st.dictionaries(_keys, _values | st.lists(st.dictionaries(_keys, _values, max_size=5), max_size=3),
                            max_size=5))  # fmt: skip
def test_plate_setup_parser_only_raises_input_errors(spec: dict) -> None:
    """Whatever the TOML holds, the parser answers with a setup or an InputError naming an entry."""
    try:
        s = read_plate_setup(spec)
    except InputError as e:
        assert e.parameter
        return
    for p in s.plates:
        assert p.index >= 1 and p.contact
        assert np.abs(p.rotation_world_lab.T @ p.rotation_world_lab - np.eye(3)).max() < 1e-6


@settings(max_examples=60, deadline=None)
@given(rpy=st.lists(st.floats(-math.pi, math.pi), min_size=3, max_size=3))
def test_rpy_is_rep103_fixed_axis(rpy: list[float]) -> None:
    R = read_plate_setup({"lab_to_world": {"rpy": rpy}, "plate": [{"index": 1, "contact": "c"}]}).plates[0]
    r, p, y = rpy
    cz, sz, cy, sy, cx, sx = math.cos(y), math.sin(y), math.cos(p), math.sin(p), math.cos(r), math.sin(r)
    expect = np.array([[cz * cy, cz * sy * sx - sz * cx, cz * sy * cx + sz * sx],
                       [sz * cy, sz * sy * sx + cz * cx, sz * sy * cx - cz * sx],
                       [-sy, cy * sx, cy * cx]])  # fmt: skip
    assert np.abs(R.rotation_world_lab - expect).max() < EXACT


def test_the_plate_in_the_world_frame(two_plate_file) -> None:  # type: ignore[no-untyped-def]
    path, _, _ = two_plate_file
    p = read_plates(path).plates[0]
    pose = read_plate_setup({"lab_to_world": {"rpy": [0.0, 0.0, math.pi], "translation": [2.0, 0.5, 0.01]},
                             "plate": [{"index": 1, "contact": "left"}]}).plates[0]  # fmt: skip
    w = p.in_world(pose)
    R, t = pose.rotation_world_lab, pose.translation_world_lab
    assert rel_err(w.force_in_world[:, :2], -p.force_in_lab[:, :2]) < EXACT  # a half turn about z
    assert rel_err(w.force_in_world[:, 2], p.force_in_lab[:, 2]) < EXACT
    assert rel_err(w.cop_in_world, p.cop @ R.T + t) < EXACT and rel_err(w.free_moment, p.free_moment) < EXACT
    # the moment about a world point is the rotated moment about the same physical point
    q_lab = np.array([0.4, 0.1, 0.0])
    M_w = w.moment_at_origin + np.cross(w.origin_in_world - (R @ q_lab + t), w.force_in_world)
    assert rel_err(M_w, p.moment_about(q_lab) @ R.T) < EXACT


# -- time alignment ------------------------------------------------------------------------------------------


def test_lagged_moments_equal_the_direct_sums() -> None:
    rng = np.random.default_rng(0)
    ru, pu = rng.normal(size=(40, 2)), rng.normal(size=(55, 2)) + 3.0
    s, n, cov, var_r, var_p = _lagged_moments(ru, pu)
    for lag in (-30, -7, 0, 5, 30, 50):
        i = int(np.flatnonzero(s == lag)[0])
        k = np.arange(max(0, -lag), min(40, 55 - lag))
        x, y = ru[k], pu[k + lag]
        direct = [((x - x.mean(0)) * (y - y.mean(0))).sum(), ((x - x.mean(0)) ** 2).sum(), ((y - y.mean(0)) ** 2).sum()]
        assert n[i] == len(k) and rel_err([cov[i], var_r[i], var_p[i]], direct) < EXACT


def _smooth(t: np.ndarray, seed: int, fc: float = 2.0) -> np.ndarray:
    """A smooth aperiodic unit signal (white noise low-passed at fc), defined on -1 .. 40 s."""
    from scipy.signal import butter, sosfiltfilt

    g = np.arange(-1.0, 40.0, 1e-3)
    x = sosfiltfilt(butter(2, fc, fs=1000.0, output="sos"), np.random.default_rng(seed).normal(size=g.size))
    return np.interp(t, g, x / x.std())


def _weight_shift(t: np.ndarray, weight: float = 480.0) -> tuple[np.ndarray, np.ndarray]:
    """Left and right Fz [N] of a weight shift with some bobbing (the total moves by ~3 % BW)."""
    total = weight * (1 + 0.03 * _smooth(t, 11))
    share = 0.5 + 0.25 * np.tanh(_smooth(t, 12, fc=0.4))
    return total * share, total * (1 - share)


@pytest.mark.parametrize("robot_rate", [1000.0, 500.0])
def test_alignment_recovers_a_known_offset_within_one_sample(robot_rate: float) -> None:
    rng = np.random.default_rng(int(robot_rate))
    offset = 3.2345678  # [s] t_robot = t_c3d + offset, not on either grid
    tr = np.arange(0.0, 20.0, 1 / robot_rate)
    tp = np.arange(0.0, 15.0, 1 / 2000.0)
    ref = sum(_weight_shift(tr)) + rng.normal(0, 1.0, tr.size)  # the estimate's total Fz
    plate = sum(_weight_shift(tp + offset)) + rng.normal(0, 2.0, tp.size)  # the plates' (2 N noise)
    a = align(tr, ref, tp, plate)
    err = (a.offset - offset) * robot_rate  # [samples]
    assert abs(err) < 1.0 and abs(err) < 4 * a.uncertainty * robot_rate
    assert a.correlation > 0.99 and a.uncertainty > 0 and a.second_correlation < a.correlation
    # each contact jointly: the same offset
    left, right = _weight_shift(tr)
    pl, pr = _weight_shift(tp + offset)
    b = align(tr, np.column_stack([left, right]), tp, np.column_stack([pl, pr]), signal="contacts")
    assert abs(b.offset - offset) * robot_rate < 1.0


def test_alignment_refuses_weak_ambiguous_and_edge_peaks() -> None:
    rng = np.random.default_rng(3)
    tr = np.arange(0.0, 20.0, 1e-3)
    tp = np.arange(0.0, 15.0, 5e-4)
    with pytest.raises(AlignmentError, match="too weakly") as e:  # unrelated recordings
        align(tr, 480 + 10 * _smooth(tr, 1), tp, 480 + 10 * _smooth(tp, 2))
    assert e.value.correlation < 0.9 and e.value.parameter == "offset"
    with pytest.raises(AlignmentError, match="too weakly"):  # a still stance: noise only
        align(tr, 480 + rng.normal(0, 1, tr.size), tp, 480 + rng.normal(0, 2, tp.size))
    # a periodic bobbing: every period fits as well
    sine = lambda t: 480 + 15 * np.sin(2 * np.pi * 0.8 * t) + rng.normal(0, 1, t.size)  # noqa: E731
    with pytest.raises(AlignmentError, match="ambiguous"):
        align(tr, sine(tr), tp, sine(tp + 2.1))
    a = align(tr, sine(tr), tp, sine(tp + 2.1), max_offset=0.4, offset_guess=2.0)  # narrowed: unique
    assert abs(a.offset - 2.1) < 1e-3
    with pytest.raises(AlignmentError, match="edge"):
        align(tr, sum(_weight_shift(tr)), tp, sum(_weight_shift(tp + 3.0)), max_offset=0.5, offset_guess=1.0)


# -- into the estimate table and through the CLI --------------------------------------------------------------


def _bench(tmp_path: Path, robot_rate: float = 1000.0, ppm: float = 0.0, declared_shift=(0.0, 0.0, 0.0)):  # type: ignore[no-untyped-def]
    """A planar estimate table (two feet on two plates, a weight shift) and the C3D of its plates, the
    lab turned by a half turn about z and shifted from the world; returns the table, the paths, the
    true wrenches at the contact points (world axes) and the true offset t_robot = t_c3d + offset.
    ``ppm``: the plates' clock runs slow by this much; ``declared_shift`` [m]: an error of the setup's
    translation."""
    fx = {"left": lambda t: 15 * np.sin(0.7 * t), "right": lambda t: 15 * np.sin(0.7 * t + 1.0)}
    my = {"left": lambda t: 4 * np.sin(0.5 * t) + 2.0, "right": lambda t: 4 * np.sin(0.5 * t + 1.0) - 1.0}
    point = {"left": lambda t: np.column_stack([0.02 * np.sin(t), 0 * t, 0.01 + 0.001 * np.cos(t)]),
             "right": lambda t: np.column_stack([0.3 + 0.01 * np.cos(t), 0 * t, 0.01 + 0 * t])}  # fmt: skip
    fz = {"left": lambda t: _weight_shift(t)[0], "right": lambda t: _weight_shift(t)[1]}
    tr = np.arange(0.0, 12.0, 1 / robot_rate)
    noise = np.random.default_rng(1)
    table: dict = {"time": tr}
    truth = {}
    for c in ("left", "right"):
        truth[c] = {"Fx": fx[c](tr), "Fz": fz[c](tr), "My": my[c](tr)}
        table |= {f"point.{c}.x": point[c](tr)[:, 0], f"point.{c}.z": point[c](tr)[:, 2]}
        table |= {f"energy.{c}.Fx": truth[c]["Fx"] + 0.5, f"energy.{c}.My": truth[c]["My"],
                  f"energy.{c}.Fz": truth[c]["Fz"] + noise.normal(0, 1, tr.size)}  # fmt: skip
        table[f"energy.{c}.cop_x"] = table[f"point.{c}.x"] - table[f"energy.{c}.My"] / table[f"energy.{c}.Fz"]
        table[f"meas.{c}.Fz"] = np.zeros(tr.size)  # the robot's own reference, to be replaced
    table["energy.ok"] = np.ones(tr.size, dtype=bool)
    table["energy.status"] = np.zeros(tr.size, dtype=np.int64)
    est = pd.DataFrame(table)
    est.attrs["weight"] = 480.0
    # the lab: x_world = R x_lab + t (a half turn about z); 280 x 400 mm plates, surfaces at world z = 0.01
    R, t = np.diag([-1.0, -1.0, 1.0]), np.array([1.0, 0.2, 0.01])
    plates = [Plate(rectangle(860, 0, 280, 400), np.array([0.0, 0.0, -40.0])),
              Plate(rectangle(560, 0, 280, 400), np.array([2.0, 1.0, -38.0]), type=4,
                    cal=np.diag([500, 500, 1000, 300, 300, 150.0]))]  # fmt: skip
    offset = -0.6215  # the file's clock starts at 0 at robot time -0.6215 s (on the 2 kHz grid)
    ti = offset + np.arange(26000) / 2000.0 * (1 + 1e-6 * ppm)  # the samples in robot time: beyond the table
    chans = []
    for plate, c in zip(plates, ("left", "right")):
        Fw = np.column_stack([fx[c](ti), 0 * ti, fz[c](ti)])
        Mw = np.column_stack([0 * ti, my[c](ti), 0 * ti])  # about the contact point
        chans.append(channels_for(plate, Fw @ R, Mw @ R, (point[c](ti) - t) @ R, 1e-3, 1e-3))
    write_c3d(tmp_path / "trial.c3d", plates, np.vstack(chans), analog_units=ANALOG_UNITS_MM + ["V"] * 6)
    (tmp_path / "plates.toml").write_text(
        f'[lab_to_world]\nrotation = [[-1, 0, 0], [0, -1, 0], [0, 0, 1]]\ntranslation = {(t + declared_shift).tolist()}\n'
        '[[plate]]\nindex = 1\ncontact = "left"\n[[plate]]\nindex = 2\ncontact = "right"\n'
    )
    return est, tmp_path / "trial.c3d", tmp_path / "plates.toml", truth, offset


def test_plates_into_the_estimate_table_at_the_contact_points(tmp_path: Path) -> None:
    est, c3d, toml, truth, offset = _bench(tmp_path)
    plates, setup = read_plates(c3d), read_plate_setup(toml)
    run = attach_plates(est, plates, setup, offset=offset)  # declared: robot rows on every other plate sample
    t = run.table
    for c in ("left", "right"):
        for comp in ("Fx", "Fz", "My"):
            assert rel_err(t[f"meas.{c}.{comp}"], truth[c][comp]) < FLOAT32, (c, comp)
        assert rel_err(t[f"meas.{c}.cop_x"], t[f"point.{c}.x"] - truth[c]["My"] / truth[c]["Fz"]) < FLOAT32
    assert any("replaced" in n and "meas.left.Fz" in n for n in run.notes)
    assert run.table.attrs["c3d"]["offset_s"] == offset and run.alignment.declared
    # searched: the offset within one sample, and the columns then agree with the declared run
    found = attach_plates(est, plates, setup)
    assert abs(found.alignment.offset - offset) < 1e-3 and found.alignment.correlation > 0.99
    assert found.alignment.reference == "energy"


def test_plates_refuses_unknown_contacts_plates_and_old_tables(tmp_path: Path) -> None:
    est, c3d, toml, _, offset = _bench(tmp_path)
    plates = read_plates(c3d)
    with pytest.raises(InputError, match="unknown contact 'hand'") as e:
        attach_plates(est, plates, read_plate_setup({"plate": [{"index": 1, "contact": "hand"}]}), offset=offset)
    assert e.value.parameter == "plate.contact"
    with pytest.raises(InputError, match="plate 3 of the setup") as e:
        attach_plates(est, plates, read_plate_setup({"plate": [{"index": 3, "contact": "left"}]}), offset=offset)
    with pytest.raises(cg.LogError, match="no contact points") as e:
        attach_plates(est.drop(columns=[c for c in est.columns if c.startswith("point.")]), plates,
                      read_plate_setup(toml), offset=offset)  # fmt: skip
    with pytest.raises(AlignmentError, match="covers none"):
        attach_plates(est, plates, read_plate_setup(toml), offset=100.0)


def test_cli_plates_then_validate(tmp_path: Path) -> None:
    from castigliano.cli import app
    from castigliano.io import write_table

    est, c3d, toml, _, offset = _bench(tmp_path, robot_rate=500.0)
    write_table(est, tmp_path / "est.parquet")
    runner = CliRunner()
    out = tmp_path / "est-plates.parquet"
    res = runner.invoke(app, ["plates", str(c3d), "-e", str(tmp_path / "est.parquet"), "-p", str(toml), "-o", str(out)])
    assert res.exit_code == 0, res.output
    found = float(re.search(r"offset ([-+][0-9.]+) s", res.output).group(1))
    assert abs(found - offset) < 1 / 500.0 and "peak correlation" in res.output and out.exists()
    assert "FORCE_PLATFORM:ZERO = (0, 0): no baseline subtracted" in res.output  # the baseline is said
    res = runner.invoke(app, ["validate", str(out)])
    assert res.exit_code == 0, res.output
    assert "left.Fz" in res.output and "energy" in res.output
    # the output may not overwrite the estimate table
    res = runner.invoke(app, ["plates", str(c3d), "-e", str(tmp_path / "est.parquet"), "-p", str(toml), "-o",
                              str(tmp_path / "est.parquet")])  # fmt: skip
    assert res.exit_code != 0 and isinstance(res.exception, InputError)


def test_registration_moves_a_misplaced_lab_onto_the_contact_points(tmp_path: Path) -> None:
    """A setup whose translation is 4 cm off in x and 2.5 cm in z (a world the user could not know):
    register moves the plates back, after which the wrenches are the true ones again."""
    est, c3d, toml, truth, offset = _bench(tmp_path, declared_shift=(0.04, 0.0, 0.025))
    plates, setup = read_plates(c3d), read_plate_setup(toml)
    off = attach_plates(est, plates, setup, offset=offset)
    assert any("surface is" in n for n in off.notes)  # the 2.5 cm is noticed
    assert rel_err(off.table["meas.left.My"], truth["left"]["My"]) > 0.5  # 4 cm x 250 N
    run = attach_plates(est, plates, setup, offset=offset, register=True)
    assert np.abs(run.registration - [-0.04, 0.0, -0.025]).max() < 1e-3  # [m]: the estimate's CoPs carry 1 N noise
    assert rel_err(run.table["meas.left.My"], truth["left"]["My"]) < 0.01
    assert any("registered" in n for n in run.notes) and run.table.attrs["c3d"]["registration_m"][0] < 0


def test_a_drifting_clock_is_noticed(tmp_path: Path) -> None:
    est, c3d, toml, _, _ = _bench(tmp_path, ppm=300.0)
    run = attach_plates(est, read_plates(c3d), read_plate_setup(toml))
    assert run.drift is not None and run.drift[4] and any("drift" in n for n in run.notes)
    t1, o1, t2, o2, _ = run.drift
    assert abs((o2 - o1) / (t2 - t1) - 300e-6) < 100e-6  # the offset grows by 300 ppm of the time
    (tmp_path / "still").mkdir()
    est, c3d, toml, _, _ = _bench(tmp_path / "still")
    run = attach_plates(est, read_plates(c3d), read_plate_setup(toml))
    assert run.drift is not None and not run.drift[4] and not any("drift" in n for n in run.notes)
