"""``castigliano tour``: the seeds' two stance configurations and a slow weight shift on exo2d,
estimated by the pseudo-inverse and by minimum complementary energy, printed as tables."""

from __future__ import annotations

import numpy as np
from rich.console import Console
from rich.table import Table

from castigliano.estimators import EnergyEstimator, PinvEstimator
from castigliano.exo2d import CONFIG1, CONFIG2, scaled_law, weight_shift
from castigliano.model import RobotModel
from castigliano.modelfile import load_model
from castigliano.results import Estimate


def _wrench_table(title: str, model: RobotModel, pinv: Estimate, energy: Estimate) -> Table:
    tab = Table(title=title, title_justify="left")
    tab.add_column("contact")
    tab.add_column("quantity")
    tab.add_column("pinv", justify="right")
    tab.add_column("energy", justify="right")
    units = {"Fx": "N", "Fy": "N", "Fz": "N", "Mx": "N m", "My": "N m", "Mz": "N m"}
    for c in model.contact_names:
        for comp in model.wrench_components:
            tab.add_row(
                c, f"{comp} [{units[comp]}]", f"{pinv.component(c, comp):9.2f}", f"{energy.component(c, comp):9.2f}"
            )
        i = model.contact_names.index(c)
        tab.add_row(c, "CoP x [m]", f"{pinv.cop[i, 0]:9.3f}", f"{energy.cop[i, 0]:9.3f}", end_section=True)
    return tab


def _torque_table(model: RobotModel, pinv: Estimate, energy: Estimate) -> Table:
    tab = Table(title="joint torques (SEA springs) and pelvis spring forces", title_justify="left")
    tab.add_column("element")
    tab.add_column("pinv", justify="right")
    tab.add_column("energy", justify="right")
    tab.add_column("deflection (energy)", justify="right")
    for e, el in enumerate(model.elements):
        unit, dunit, dscale = ("N m", "deg", np.degrees(1.0)) if el.kind == "rotational" else ("N", "mm", 1000.0)
        tab.add_row(
            f"{el.joint} [{unit}]",
            f"{pinv.spring_load[e]:9.2f}",
            f"{energy.spring_load[e]:9.2f}",
            f"{energy.deflection[e] * dscale:8.3f} {dunit}",
        )
    return tab


def run_tour(console: Console | None = None) -> None:
    """Print the tour (``castigliano tour``) to ``console`` (default: a new ``Console``)."""
    console = console or Console()
    model = load_model("exo2d")
    console.print(f"[bold]castigliano tour[/bold] — {model.describe().splitlines()[0]}")
    pinv = PinvEstimator(model)
    energy = EnergyEstimator(model)
    zero = np.zeros(model.nv)
    for stance in (CONFIG1, CONFIG2):
        q = stance.configuration(model)
        ep = pinv.estimate(q, zero, zero)
        ee = energy.estimate(q, zero, zero)
        console.print()
        console.print(_wrench_table(stance.title, model, ep, ee))
        console.print(_torque_table(model, ep, ee))
        fz = sum(ee.component(c, "Fz") for c in model.contact_names)
        console.print(
            f"weight check: sum Fz = {fz:.3f} N, weight = {model.weight:.3f} N (difference {fz - model.weight:+.2e} N)"
        )
        console.print(
            f"energy stored: {ee.energy:.4f} J (minimum) vs {ep.energy:.4f} J with the pinv split; "
            f"Newton {int(ee.iterations)} iterations, compatibility residual {float(ee.compatibility_residual):.1e}, "
            f"status {ee.status_text()}"
        )

    # the stiffer leg carries more of the internal load
    stiff = model.with_laws({f"right_{j}": scaled_law(model, f"right_{j}", 2.0) for j in ("hip", "knee", "ankle")})
    q = CONFIG1.configuration(model)
    e_same = energy.estimate(q, zero, zero)
    e_stiff = EnergyEstimator(stiff).estimate(q, zero, zero)
    console.print()
    tab = Table(title="configuration 1 with the right leg's SEAs 2x stiffer", title_justify="left")
    for col in ("estimate", "Fz left [N]", "Fz right [N]", "Fx left [N]", "Fx right [N]"):
        tab.add_column(col, justify="right")
    for name, est in (("energy, equal legs", e_same), ("energy, right leg 2x stiffer", e_stiff)):
        tab.add_row(name, *(f"{est.component(c, k):8.2f}" for k in ("Fz", "Fx") for c in ("left", "right")))
    console.print(tab)

    # slow weight shift
    t, Q, QD, QDD = weight_shift(model)
    bp = pinv.estimate_batch(Q, QD, QDD)
    be = energy.estimate_batch(Q, QD, QDD)
    console.print()
    tab = Table(title="slow weight shift in configuration 2 (pelvis x +/- 8 cm over 4 s)", title_justify="left")
    for col in (
        "t [s]",
        "pelvis x [m]",
        "Fz left pinv",
        "Fz left energy",
        "Fz right pinv",
        "Fz right energy",
        "Fx left energy",
        "energy [J]",
    ):
        tab.add_column(col, justify="right")
    for i in np.linspace(0, t.size - 1, 9).astype(int):
        tab.add_row(
            f"{t[i]:.2f}",
            f"{Q[i, 0]:+.3f}",
            f"{bp.wrench[i, 0, 1]:.1f}",
            f"{be.wrench[i, 0, 1]:.1f}",
            f"{bp.wrench[i, 1, 1]:.1f}",
            f"{be.wrench[i, 1, 1]:.1f}",
            f"{be.wrench[i, 0, 0]:+.1f}",
            f"{be.complementary_energy[i].sum():.3f}",
        )
    console.print(tab)
    ok = np.all(be.ok)
    console.print(
        f"{len(t)} samples: all converged: {ok}; max Newton iterations {int(be.iterations.max())}; "
        f"max compatibility residual {be.compatibility_residual.max():.1e}; "
        "max |total Fz (energy) - total Fz (pinv)| "
        f"{np.abs(be.wrench[:, :, 1].sum(axis=1) - bp.wrench[:, :, 1].sum(axis=1)).max():.1e} N"
    )
