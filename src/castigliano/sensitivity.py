"""Sensitivity study: how the estimation error grows when the model is deliberately wrong.

The log (typically simulated with the true model) is estimated again with perturbed models —
segment masses, centres of mass, SEA and pelvis stiffnesses — and with extra encoder noise, and
each run is validated against the same reference columns. Model perturbations edit a copy of
the parsed model file (the single source of truth) and rebuild the model, so every parameter
is perturbed the way a user would get it wrong in the file.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd

from castigliano.errors import InputError
from castigliano.model import RobotModel
from castigliano.modelfile import model_from_spec

SpecEdit = Callable[[dict[str, Any]], None]
LogEdit = Callable[[pd.DataFrame, np.random.Generator], pd.DataFrame]


@dataclass(frozen=True)
class Perturbation:
    """One deliberately wrong assumption.

    Attributes:
        name: what is wrong (``"SEA stiffness"``).
        size: how wrong, as shown in tables (``"x0.8"``).
        value: the same as a number for plots (relative change, COM shift [m], or noise [mrad]).
        edit_spec: in-place edit of a copy of the model file (a model perturbation), or
        edit_log: a function returning a perturbed copy of the log (a sensor perturbation).
    """

    name: str
    size: str
    value: float
    edit_spec: SpecEdit | None = None
    edit_log: LogEdit | None = None

    def model(self, model: RobotModel) -> RobotModel:
        if self.edit_spec is None:
            return model
        return perturbed_model(model, self.edit_spec)

    def log(self, log: pd.DataFrame, rng: np.random.Generator) -> pd.DataFrame:
        return log if self.edit_log is None else self.edit_log(log, rng)


def perturbed_model(model: RobotModel, edit: SpecEdit) -> RobotModel:
    """The model rebuilt from an edited copy of its model file."""
    if not model.spec:
        raise InputError("the model has no model-file spec to perturb", parameter="model")
    spec = copy.deepcopy(dict(model.spec))
    edit(spec)
    base_dir = model.source.parent if model.source is not None else None
    return model_from_spec(spec, base_dir=base_dir, source=model.source)


# -- spec edits -----------------------------------------------------------------------------------
def _segments(spec: dict[str, Any], names: Sequence[str]) -> list[dict[str, Any]]:
    ex = spec.get("exo2d")
    if not isinstance(ex, dict):
        raise InputError("mass and centre-of-mass perturbations need an [exo2d] model", parameter="model")
    return [ex[n] for n in names if n in ex]


def scale_masses(factor: float, segments: Sequence[str]) -> SpecEdit:
    def edit(spec: dict[str, Any]) -> None:
        for seg in _segments(spec, segments):
            seg["mass"] = seg["mass"] * factor
            if "inertia" in seg:
                seg["inertia"] = [i * factor for i in seg["inertia"]]

    return edit


def shift_com(dx: float, segments: Sequence[str]) -> SpecEdit:
    def edit(spec: dict[str, Any]) -> None:
        for seg in _segments(spec, segments):
            c = list(seg.get("com", [0.0, 0.0, 0.0]))
            c[0] += dx
            seg["com"] = c

    return edit


def scale_laws(factor: float, joints: Callable[[str], bool]) -> SpecEdit:
    """Scale the load of the laws of the selected joints (all coefficients / table loads)."""

    def edit(spec: dict[str, Any]) -> None:
        for c in spec.get("compliance", []):
            if not joints(str(c.get("joint", ""))):
                continue
            if "k" in c:
                c["k"] = [k * factor for k in c["k"]]
            if "stiffness" in c:
                c["stiffness"] = c["stiffness"] * factor
            if "preload" in c:
                c["preload"] = c["preload"] * factor
            if "load" in c:
                c["load"] = [v * factor for v in c["load"]]

    return edit


def encoder_noise(sigma: float) -> LogEdit:
    """Add white Gaussian noise of ``sigma`` [rad] to every link-side encoder column ``q.*``."""

    def edit(log: pd.DataFrame, rng: np.random.Generator) -> pd.DataFrame:
        out = log.copy()
        for c in out.columns:
            if c.startswith("q."):
                out[c] = out[c].to_numpy() + rng.normal(0.0, sigma, len(out))
        return out

    return edit


def default_perturbations(model: RobotModel) -> list[Perturbation]:
    """The seeds' study, for an exo2d-built model (masses and COMs need the ``[exo2d]`` tables)."""
    sea = {e.joint for e in model.elements if e.encoder}
    passive = {e.joint for e in model.elements if not e.encoder}
    legs = ("thigh", "shank", "foot", "hip_bracket", "slider")
    trunk = ("pelvis", "payload")
    out: list[Perturbation] = []
    if "exo2d" in model.spec:
        for f in (0.9, 1.1):
            out.append(Perturbation("leg segment masses", f"{f - 1:+.0%}", f - 1, edit_spec=scale_masses(f, legs)))
        for f in (0.9, 1.1):
            out.append(Perturbation("trunk + payload mass", f"{f - 1:+.0%}", f - 1, edit_spec=scale_masses(f, trunk)))
        for dx in (-0.02, 0.02):
            out.append(Perturbation("leg COMs along x", f"{dx * 100:+.0f} cm", dx, edit_spec=shift_com(dx, legs)))
            out.append(Perturbation("trunk COM along x", f"{dx * 100:+.0f} cm", dx, edit_spec=shift_com(dx, trunk)))
    for f in (0.8, 1.2):
        out.append(Perturbation("all SEA stiffness", f"x{f:g}", f - 1, edit_spec=scale_laws(f, sea.__contains__)))
        right = {j for j in sea if j.startswith("right")}
        if right:
            out.append(
                Perturbation("right-leg SEA stiffness", f"x{f:g}", f - 1, edit_spec=scale_laws(f, right.__contains__))
            )
    if passive:
        for f in (0.5, 2.0):
            out.append(
                Perturbation("pelvis stiffness", f"x{f:g}", f - 1, edit_spec=scale_laws(f, passive.__contains__))
            )
    for s in (0.2e-3, 0.5e-3, 1e-3, 2e-3):
        out.append(Perturbation("encoder noise [mrad]", f"{s * 1e3:g} mrad", s * 1e3, edit_log=encoder_noise(s)))
    return out


@dataclass
class SensitivityResult:
    """Metrics of every perturbed run (``table``) and of the unperturbed baseline."""

    table: pd.DataFrame
    baseline: pd.DataFrame
    notes: list[str] = field(default_factory=list)

    def headline(self, quantities: Sequence[str] | None = None) -> pd.DataFrame:
        """One row per perturbation, after the unperturbed baseline (``none (true model)``): the
        energy method's worst per-foot Fz error [% BW] (``total.Fz`` left out: the split cannot
        change it) and its worst SEA torque error [% of that joint's peak]."""
        base = self.baseline.assign(perturbation="none (true model)", size="")
        t = pd.concat([base, self.table], ignore_index=True)
        t = t[t["method"] == "energy"]
        q = t["quantity"]
        fz = t[q.str.endswith(".Fz") & ~q.str.startswith("total.")]
        tau = t[q.str.startswith("tau.")]
        g = ["perturbation", "size"]
        out = fz.groupby(g, sort=False)["rmse_pct_bw"].max().rename("Fz RMSE max [% BW]").to_frame()
        out["torque RMSE max [% peak]"] = tau.groupby(g, sort=False)["rmse_pct_peak"].max()
        return out.reset_index()


def run_sensitivity(
    log: pd.DataFrame,
    model: RobotModel,
    perturbations: Sequence[Perturbation] | None = None,
    *,
    reference: str = "meas",
    methods: Sequence[str] = ("energy", "pinv"),
    seed: int = 0,
    rows: np.ndarray | None = None,
    progress: Callable[[str], None] | None = None,
) -> SensitivityResult:
    """Estimate ``log`` with each perturbation and validate against ``reference`` columns.

    ``rows``: optional boolean mask of the rows scored; default :func:`~castigliano.pipeline.scored_rows`
    of each run (no settling, no filter edge zone).
    """
    from castigliano.pipeline import estimate_log, scored_rows
    from castigliano.validation import validate

    perts = list(perturbations) if perturbations is not None else default_perturbations(model)
    rng = np.random.default_rng(seed)
    weight = model.weight  # the true weight: a wrong mass must show as an error

    def score(m: RobotModel, lg: pd.DataFrame) -> pd.DataFrame:
        run = estimate_log(lg, m, methods)
        keep = scored_rows(run.table) if rows is None else rows
        return validate(run.table, reference=reference, weight=weight, rows=keep).table

    base = score(model, log)
    frames = []
    for i, p in enumerate(perts):
        if progress:
            progress(f"{p.name} {p.size} ({i + 1}/{len(perts)})")
        t = score(p.model(model), p.log(log, rng)).copy()
        t.insert(0, "size", p.size)
        t.insert(0, "perturbation", p.name)
        t.insert(2, "value", p.value)
        frames.append(t)
    table = pd.concat(frames, ignore_index=True) if frames else base.iloc[0:0]
    return SensitivityResult(table=table, baseline=base)
