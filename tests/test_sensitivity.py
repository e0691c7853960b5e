"""The sensitivity study: perturbed models are rebuilt from the model file, and errors grow."""

from __future__ import annotations

import numpy as np
import pytest

import castigliano as cg
from castigliano.pipeline import estimate_log
from castigliano.sensitivity import (
    Perturbation,
    default_perturbations,
    encoder_noise,
    perturbed_model,
    run_sensitivity,
    scale_laws,
    scale_masses,
    shift_com,
)
from test_pipeline import weight_shift_log
from tolerances import EXACT


def test_mass_perturbation_rebuilds_the_model(model: cg.RobotModel) -> None:
    heavier = perturbed_model(model, scale_masses(1.1, ("payload",)))
    payload = model.spec["exo2d"]["payload"]["mass"]
    assert heavier.total_mass == pytest.approx(model.total_mass + 0.1 * payload, rel=EXACT)
    assert model.spec["exo2d"]["payload"]["mass"] == payload  # the original spec is untouched


def test_law_and_com_perturbations(model: cg.RobotModel) -> None:
    soft = perturbed_model(model, scale_laws(0.8, lambda j: j == "left_knee"))
    e = soft.element_names.index("left_knee")
    a = np.linspace(-0.2, 0.2, 7)
    assert np.allclose(soft.elements[e].law.load(a), 0.8 * model.elements[e].law.load(a), rtol=EXACT, atol=0)
    moved = perturbed_model(model, shift_com(0.02, ("thigh",)))
    assert moved.total_mass == pytest.approx(model.total_mass, rel=EXACT)


def reference_log(model: cg.RobotModel):  # type: ignore[no-untyped-def]
    """A log whose reference columns are the true model's energy estimate (an exact oracle)."""
    log = weight_shift_log(model)
    run = estimate_log(log, model, "energy")
    for c in model.contact_names:
        for comp in model.wrench_components:
            log[f"true.{c}.{comp}"] = run.table[f"energy.{c}.{comp}"]
    for j in model.element_names:
        log[f"true.tau.{j}"] = run.table[f"energy.tau.{j}"]
    return log.drop(columns=["meas.left.Fz"])


def test_errors_are_zero_for_the_true_model_and_grow_with_the_perturbation(model: cg.RobotModel) -> None:
    log = reference_log(model)
    perts = [
        Perturbation(
            "right-leg SEA stiffness", "x1.1", 0.1, edit_spec=scale_laws(1.1, lambda j: j.startswith("right"))
        ),
        Perturbation(
            "right-leg SEA stiffness", "x1.5", 0.5, edit_spec=scale_laws(1.5, lambda j: j.startswith("right"))
        ),
        Perturbation("encoder noise", "1 mrad", 1e-3, edit_log=encoder_noise(1e-3)),
    ]
    res = run_sensitivity(log, model, perts, reference="true", methods=("energy",))
    base = res.baseline
    assert base["rmse"].max() < 1e-9 * model.weight
    t = res.table[res.table["quantity"] == "right.Fx"].set_index("size")["rmse"]
    # (scaling *every* law by one factor leaves the split unchanged only for linear laws: with the
    # stiffening cubics the deflections do not scale with the loads — test_energy covers that case)
    assert 0 < t["x1.1"] < t["x1.5"]  # a stiffer right leg: error grows with the mismatch
    assert t["1 mrad"] > 0
    head = res.headline()
    assert list(head["perturbation"]) == ["none (true model)", *(p.name for p in perts)]


def test_default_study_covers_the_seeds_perturbations(model: cg.RobotModel) -> None:
    names = {p.name for p in default_perturbations(model)}
    assert {
        "leg segment masses",
        "leg COMs along x",
        "all SEA stiffness",
        "pelvis stiffness",
        "encoder noise [mrad]",
    } <= names
