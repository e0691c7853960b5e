"""Compliance laws: exact inverse, derivatives by finite differences, energies, bad laws."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import castigliano as cg
from tolerances import EXACT, FD, rel_err

LAWS = {
    "linear": cg.LinearLaw(500.0, preload=3.0),
    "cubic": cg.CubicLaw(0.0, 350.0, 0.0, 12000.0, (-0.3, 0.3)),
    "cubic_asym": cg.CubicLaw(2.0, 400.0, 300.0, 8000.0, (-0.25, 0.35)),
    "tabulated": cg.TabulatedLaw(
        [-0.3, -0.2, -0.05, 0.0, 0.04, 0.15, 0.3], [-150.0, -80.0, -15.0, 0.0, 14.0, 70.0, 190.0]
    ),
}


@pytest.fixture(params=sorted(LAWS))
def law(request: pytest.FixtureRequest) -> cg.ComplianceLaw:
    return LAWS[request.param]


def test_inverse_is_exact(law: cg.ComplianceLaw) -> None:
    a = np.linspace(-0.5, 0.5, 401)  # also beyond the declared ranges (linear continuation)
    loads = law.load(a)
    assert rel_err(law.deflection(loads), a) < EXACT
    assert np.max(np.abs(law.load(law.deflection(loads)) - loads)) < EXACT * np.max(np.abs(loads))


def test_stiffness_is_derivative_of_load(law: cg.ComplianceLaw) -> None:
    a = np.linspace(-0.45, 0.45, 97) + 1e-3  # off the knots
    h = 1e-6
    fd = (law.load(a + h) - law.load(a - h)) / (2 * h)
    assert rel_err(law.stiffness(a), fd) < FD


def test_strain_energy_derivative_is_load(law: cg.ComplianceLaw) -> None:
    a = np.linspace(-0.45, 0.45, 97) + 1e-3
    h = 1e-6
    fd = (law.strain_energy(a + h) - law.strain_energy(a - h)) / (2 * h)
    assert rel_err(fd, law.load(a)) < FD


def test_complementary_energy_derivative_is_deflection(law: cg.ComplianceLaw) -> None:
    loads = np.linspace(-180.0, 180.0, 97) + 0.37
    h = 1e-4
    fd = (law.complementary_energy(loads + h) - law.complementary_energy(loads - h)) / (2 * h)
    assert rel_err(fd, law.deflection(loads)) < FD


def test_compliance_is_derivative_of_deflection(law: cg.ComplianceLaw) -> None:
    loads = np.linspace(-180.0, 180.0, 61) + 0.37
    h = 1e-3
    fd = (law.deflection(loads + h) - law.deflection(loads - h)) / (2 * h)
    assert rel_err(law.compliance(loads), fd) < FD


def test_energies_vanish_unloaded_and_legendre_identity(law: cg.ComplianceLaw) -> None:
    a0 = law.unloaded_deflection
    assert abs(float(law.load(a0))) < EXACT * 100
    assert abs(float(law.strain_energy(a0))) < EXACT
    assert abs(float(law.complementary_energy(0.0))) < EXACT
    loads = np.linspace(-150, 150, 31)
    a = law.deflection(loads)
    # Psi(l) + U(a) = l a, both non-negative
    assert rel_err(law.complementary_energy(loads) + law.strain_energy(a), loads * a) < EXACT * 10
    assert np.all(law.complementary_energy(loads) >= -EXACT)
    assert np.all(law.strain_energy(a) >= -EXACT)


def test_complementary_energy_is_convex(law: cg.ComplianceLaw) -> None:
    loads = np.linspace(-200, 200, 401)
    psi = law.complementary_energy(loads)
    assert np.all(np.diff(psi, 2) > 0)


def test_cubic_matches_polynomial() -> None:
    k = (1.5, 420.0, -250.0, 9000.0)
    law = cg.CubicLaw(*k, deflection_range=(-0.3, 0.3))
    a = np.linspace(-0.3, 0.3, 101)
    poly = k[0] + k[1] * a + k[2] * a**2 + k[3] * a**3
    assert rel_err(law.load(a), poly) < EXACT
    # strain energy from the unloaded deflection, integrated analytically
    F = lambda x: k[0] * x + k[1] * x**2 / 2 + k[2] * x**3 / 3 + k[3] * x**4 / 4  # noqa: E731
    a0 = law.unloaded_deflection
    assert rel_err(law.strain_energy(a), F(a) - F(a0)) < 1e-10


def test_cubic_extends_linearly_beyond_range() -> None:
    law = cg.CubicLaw(0.0, 300.0, 0.0, 10000.0, (-0.2, 0.2))
    s_hi = 300.0 + 3 * 10000.0 * 0.2**2
    assert float(law.stiffness(0.5)) == pytest.approx(s_hi, rel=EXACT)
    assert float(law.load(0.5)) == pytest.approx(float(law.load(0.2)) + s_hi * 0.3, rel=EXACT)


def test_tabulated_passes_through_points_and_is_monotone() -> None:
    law = LAWS["tabulated"]
    a, y = law.points
    assert rel_err(law.load(a), y) < EXACT
    fine = np.linspace(a[0], a[-1], 2001)
    assert np.all(np.diff(law.load(fine)) > 0)


def test_linear_law_closed_forms() -> None:
    law = cg.LinearLaw(800.0, preload=-4.0)
    loads = np.array([-100.0, 0.0, 35.0])
    assert rel_err(law.deflection(loads), (loads + 4.0) / 800.0) < EXACT
    assert rel_err(law.complementary_energy(loads), loads**2 / 1600.0 + loads * 4.0 / 800.0) < EXACT


def test_vectorized_shapes() -> None:
    law = LAWS["cubic"]
    x = np.zeros((3, 4, 2))
    assert law.load(x).shape == (3, 4, 2)
    assert isinstance(law.unloaded_deflection, float)


def test_pack_keeps_each_law() -> None:
    from castigliano import _piecewise as pw

    laws = list(LAWS.values())
    table = cg.laws.LawTable.pack(laws)
    a = np.linspace(-0.4, 0.4, 9)
    for e, law in enumerate(laws):
        packed = pw.vec_load(table.knots, table.coef, table.load_at_knots, table.n_pieces, table.anchor_offset, e, a)
        assert rel_err(packed, law.load(a)) < EXACT


# ---- bad laws ---------------------------------------------------------------------------


def test_non_monotone_cubic_is_refused() -> None:
    # f' = 300 - 3*20000 a^2 vanishes at |a| = 0.0707 < 0.3
    with pytest.raises(cg.NonMonotoneLawError) as info:
        cg.CubicLaw(0.0, 300.0, 0.0, -20000.0, (-0.3, 0.3), parameter="compliance.knee")
    assert info.value.stiffness <= 0
    assert "compliance.knee" in str(info.value)
    # the same law is fine on a narrow range
    cg.CubicLaw(0.0, 300.0, 0.0, -20000.0, (-0.05, 0.05))


def test_fold_inside_range_is_found() -> None:
    # f' = 100 + 2*(-3000) a + 3*20000 a^2 has its minimum 100 - 9e6/6e4 = -50 at a = 0.05
    with pytest.raises(cg.NonMonotoneLawError) as info:
        cg.CubicLaw(0.0, 100.0, -3000.0, 20000.0, (-0.2, 0.2))
    assert info.value.deflection == pytest.approx(0.05)


@pytest.mark.parametrize(
    ("args", "match"),
    [
        ((0.0, 300.0, 0.0, 1e4, (0.2, -0.2)), "min < max"),
        ((0.0, float("nan"), 0.0, 1e4, (-0.2, 0.2)), "finite"),
        ((0.0, 300.0, 0.0, 1e4, (-0.2,)), "range"),
    ],
)
def test_bad_cubic_arguments(args: tuple, match: str) -> None:
    with pytest.raises(cg.LawError, match=match):
        cg.CubicLaw(*args[:4], deflection_range=args[4])


def test_bad_linear_and_table() -> None:
    with pytest.raises(cg.LawError, match="> 0"):
        cg.LinearLaw(-5.0)
    with pytest.raises(cg.NonMonotoneLawError, match="rows 1 and 2"):
        cg.TabulatedLaw([0.0, 0.1, 0.1, 0.2], [0.0, 1.0, 2.0, 3.0])
    with pytest.raises(cg.NonMonotoneLawError, match="loads"):
        cg.TabulatedLaw([0.0, 0.1, 0.2], [0.0, 2.0, 1.0])
    with pytest.raises(cg.LawError, match="at least 2"):
        cg.TabulatedLaw([0.0], [0.0])
    with pytest.raises(cg.LawError, match="NaN"):
        cg.TabulatedLaw([0.0, np.nan], [0.0, 1.0])
    with pytest.raises(cg.LawError, match="2 deflections but 3"):
        cg.TabulatedLaw([0.0, 1.0], [0.0, 1.0, 2.0])


# ---- property-based ---------------------------------------------------------------------

monotone_cubics = st.tuples(
    st.floats(-20, 20),
    st.floats(50, 2000),
    st.floats(-3000, 3000),
    st.floats(0, 50000),
).filter(lambda k: 4 * k[2] ** 2 - 12 * k[1] * k[3] < -1e-6 * k[1] ** 2 or (k[3] == 0 and abs(k[2]) < k[1] / 0.8))


@settings(max_examples=150, deadline=None)
@given(k=monotone_cubics, load=st.floats(-400, 400))
def test_cubic_inverse_property(k: tuple[float, float, float, float], load: float) -> None:
    try:
        law = cg.CubicLaw(*k, deflection_range=(-0.4, 0.4))
    except cg.NonMonotoneLawError:
        return  # a legitimate refusal (fold inside the range)
    a = float(law.deflection(load))
    assert abs(float(law.load(a)) - load) <= 1e-12 * max(1.0, abs(load)) * 10
    # the Legendre identity holds at any load
    assert float(law.complementary_energy(load)) + float(law.strain_energy(a)) == pytest.approx(load * a, abs=1e-9)


@settings(max_examples=100, deadline=None)
@given(
    steps=st.lists(st.tuples(st.floats(1e-3, 0.2), st.floats(1.0, 500.0)), min_size=1, max_size=12),
    start=st.floats(-0.3, 0.0),
)
def test_tabulated_property(steps: list[tuple[float, float]], start: float) -> None:
    a = np.concatenate([[start], start + np.cumsum([s[0] for s in steps])])
    y = np.concatenate([[-50.0], -50.0 + np.cumsum([s[0] * s[1] for s in steps])])
    law = cg.TabulatedLaw(a, y)
    fine = np.linspace(a[0] - 0.1, a[-1] + 0.1, 301)
    loads = law.load(fine)
    assert np.all(np.diff(loads) > 0)
    assert rel_err(law.deflection(loads), fine) < 1e-10
