"""``castigliano demo``: the seeds' two stance configurations and a slow weight shift on exo2d,
estimated by the pseudo-inverse and by minimum complementary energy, printed as tables."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from rich.console import Console
from rich.table import Table

from castigliano import exo2d
from castigliano.estimators import EnergyEstimator, PinvEstimator
from castigliano.model import RobotModel
from castigliano.modelfile import load_model
from castigliano.results import Estimate


@dataclass(frozen=True)
class Stance:
    """A static double stance of exo2d: pelvis pose and sole positions on the ground."""

    title: str
    pelvis_x: float  # [m]
    pelvis_z: float  # [m]
    pelvis_pitch: float  # [rad]
    left_sole_x: float  # [m]
    right_sole_x: float  # [m]

    def configuration(self, model: RobotModel) -> np.ndarray:
        g = exo2d.geometry(model.spec["exo2d"])
        joints = exo2d.stance_joint_angles(
            g, self.pelvis_x, self.pelvis_z, self.pelvis_pitch, self.left_sole_x, self.right_sole_x
        )
        return model.configuration(base=[self.pelvis_x, self.pelvis_z, self.pelvis_pitch], joints=joints)


CONFIG1 = Stance("configuration 1: feet side by side", 0.02, 0.90, 0.05, 0.0, 0.0)
CONFIG2 = Stance("configuration 2: right foot 0.3 m ahead", 0.03, 0.88, 0.05, -0.15, 0.15)


def weight_shift(model: RobotModel, duration: float = 4.0, rate: float = 200.0) -> tuple[np.ndarray, ...]:
    """Pelvis moving from behind the back foot's CoP to over the front foot in configuration 2.

    ``x(t) = x_c + A sin(2 pi t / T)`` with A = 0.08 m, T = duration: a slow shift (peak
    acceleration ~0.2 m/s^2). Velocities and accelerations by central differences.
    """
    g = exo2d.geometry(model.spec["exo2d"])
    t = np.arange(0.0, duration, 1.0 / rate)
    px = CONFIG2.pelvis_x + 0.08 * np.sin(2 * np.pi * t / duration)
    pz = np.full_like(t, CONFIG2.pelvis_z)
    pitch = np.full_like(t, CONFIG2.pelvis_pitch)
    ang = exo2d.stance_trajectory(g, t, px, pz, pitch, CONFIG2.left_sole_x, CONFIG2.right_sole_x)
    Q = np.stack(
        [
            model.configuration(base=[px[i], pz[i], pitch[i]], joints={n: v[i] for n, v in ang.items()})
            for i in range(t.size)
        ]
    )
    QD = np.gradient(Q, t, axis=0)
    QDD = np.gradient(QD, t, axis=0)
    return t, Q, QD, QDD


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


def run_demo(console: Console | None = None) -> None:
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
    stiff = model.with_laws({f"right_{j}": _scaled(model, f"right_{j}", 2.0) for j in ("hip", "knee", "ankle")})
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


def _scaled(model: RobotModel, joint: str, factor: float):  # type: ignore[no-untyped-def]
    """The element's cubic law with all stiffness coefficients scaled by ``factor``."""
    from castigliano.laws import CubicLaw

    law = next(e.law for e in model.elements if e.joint == joint)
    assert isinstance(law, CubicLaw)
    return CubicLaw(*(factor * k for k in law.k), deflection_range=law.deflection_range)
