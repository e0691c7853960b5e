"""The real check: estimators on the bench's *true* kinematics versus the bench's true wrenches.

``Q`` from ``true.base.*`` and ``true.q.*`` (pelvis slides included), ``QD``/``QDD`` by
differentiating them (``numpy.gradient``, second-order central differences, at the log rate),
contacts from ``true.contact.*``; then :class:`~castigliano.EnergyEstimator` and
:class:`~castigliano.PinvEstimator`, compared with ``true.<contact>.*`` and ``true.tau.*``.
Nothing of the bench is tuned to the estimator: this only reads the log.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from castigliano.estimators import EnergyEstimator, PinvEstimator
from castigliano.model import RobotModel


def true_state(model: RobotModel, log: pd.DataFrame) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(Q, QD, QDD, contacts)`` from the ``true.*`` columns of a bench log."""
    t = log["time"].to_numpy()
    S = t.size
    Q = np.zeros((S, model.nq))
    Q[:, 0] = log["true.base.x"].to_numpy()
    Q[:, 1] = log["true.base.z"].to_numpy()
    Q[:, 2] = log["true.base.pitch"].to_numpy()
    for j, name in enumerate(model.pin.names[2:], start=2):
        Q[:, model.pin.joints[j].idx_q] = log[f"true.q.{name}"].to_numpy()
    QD = np.gradient(Q, t, axis=0)
    QDD = np.gradient(QD, t, axis=0)
    C = np.stack([log[f"true.contact.{c}"].to_numpy().astype(bool) for c in model.contact_names], axis=1)
    return Q, QD, QDD, C


@dataclass
class TruthCheck:
    """RMSE of the estimates against the truth over the selected samples.

    Attributes:
        scenario: scenario name.
        samples: number of samples compared.
        weight: robot weight [N].
        wrench_rmse: ``{method: {"left.Fz": rmse, ...}}`` [N | N m].
        torque_rel: ``{method: max over SEA joints of rmse(tau) / peak |true tau|}`` [-].
        torque_rmse: ``{method: {joint: rmse}}`` [N m | N].
        per_phase: ``{phase: {"energy": rmse Fz / W, "pinv": ..., "n": samples}}`` (worst contact).
        per_group: ``{group: {"n": samples, "<method>.Fz/W": worst-contact RMSE(Fz) / W [-],
            "<method>.Fx": worst-contact RMSE(Fx) [N], "<method>.tau": worst-joint RMSE of the SEA
            torques [N m]}}`` over the groups of :data:`GROUPS` (see :func:`phase_groups`).
    """

    scenario: str
    samples: int
    weight: float
    wrench_rmse: dict[str, dict[str, float]]
    torque_rel: dict[str, float]
    torque_rmse: dict[str, dict[str, float]]
    per_phase: dict[str, dict[str, float]] = field(default_factory=dict)
    per_group: dict[str, dict[str, float]] = field(default_factory=dict)

    def fz_rel(self, method: str) -> float:
        """max over contacts of RMSE(Fz) / weight [-]."""
        return max(v for k, v in self.wrench_rmse[method].items() if k.endswith(".Fz")) / self.weight

    def __str__(self) -> str:
        keys = list(self.wrench_rmse["energy"])
        ex = "energy_linear" in self.wrench_rmse  # linearized-compatibility column, when computed
        lines = [f"{self.scenario}: {self.samples} samples, weight {self.weight:.1f} N"]
        lines.append(f"{'RMSE':<12}{'energy':>12}{'pinv':>12}{'pinv/energy':>14}" + (f"{'linear':>12}" if ex else ""))
        for k in keys:
            e, p = self.wrench_rmse["energy"][k], self.wrench_rmse["pinv"][k]
            x = f"{self.wrench_rmse['energy_linear'][k]:12.3f}" if ex else ""
            lines.append(f"{k:<12}{e:12.3f}{p:12.3f}{p / max(e, 1e-12):14.1f}{x}")
        x = f"{'':14}{100 * self.fz_rel('energy_linear'):12.3f}" if ex else ""
        lines.append(f"{'Fz/W [%]':<12}{100 * self.fz_rel('energy'):12.3f}{100 * self.fz_rel('pinv'):12.3f}{x}")
        x = f"{'':14}{100 * self.torque_rel['energy_linear']:12.3f}" if ex else ""
        lines.append(
            f"{'tau/peak[%]':<12}{100 * self.torque_rel['energy']:12.3f}{100 * self.torque_rel['pinv']:12.3f}{x}"
        )
        for ph, v in self.per_phase.items():
            lines.append(
                f"  phase {ph:<18} Fz RMSE/W: energy {100 * v['energy']:.3f} %, "
                f"pinv {100 * v['pinv']:.3f} %  (n={int(v['n'])})"
            )
        if self.per_group:
            lines.append(
                f"  {'group':<24}{'n':>7}  {'Fz/W % energy':>14}{'pinv':>8}  {'Fx N energy':>12}{'pinv':>8}"
                f"  {'tau N m energy':>15}{'pinv':>8}"
            )
            for g, v in self.per_group.items():
                if not v["n"]:
                    continue
                lines.append(
                    f"  {g:<24}{int(v['n']):>7}  {100 * v['energy.Fz/W']:>14.3f}{100 * v['pinv.Fz/W']:>8.3f}"
                    f"  {v['energy.Fx']:>12.3f}{v['pinv.Fx']:>8.3f}  {v['energy.tau']:>15.3f}{v['pinv.tau']:>8.3f}"
                )
        return "\n".join(lines)


#: the groups of :func:`phase_groups`, in print order.
GROUPS = ("double (settled)", "unloading/loading", "single stance", "contact change +/-50 ms")


def phase_groups(log: pd.DataFrame, contacts: tuple[str, ...], window: float = 0.05) -> dict[str, np.ndarray]:
    """Boolean masks over the log rows: samples within ``window`` [s] of a change of any
    ``true.contact.<c>`` (after the settle) form ``"contact change +/-50 ms"``; the other groups
    are the ``phase`` labels without those samples: ``double``, ``unloading_*``/``loading_*``
    and ``single_*``."""
    t = log["time"].to_numpy()
    ph = log["phase"].to_numpy().astype(str)
    settled = ph != "settle"
    near = np.zeros(t.size, dtype=bool)
    for c in contacts:
        flag = log[f"true.contact.{c}"].to_numpy().astype(int)
        for k in np.flatnonzero(np.diff(flag) != 0) + 1:
            if settled[k]:
                near |= np.abs(t - t[k]) <= window + 1e-9
    near &= settled
    trans = np.char.startswith(ph, "unloading_") | np.char.startswith(ph, "loading_")
    return {
        GROUPS[0]: (ph == "double") & ~near,
        GROUPS[1]: trans & ~near,
        GROUPS[2]: np.char.startswith(ph, "single_") & ~near,
        GROUPS[3]: near,
    }


def _rmse(estimate: object, truth: pd.Series, sel: np.ndarray) -> float:
    return float(np.sqrt(np.mean((np.asarray(estimate)[sel] - truth.to_numpy()[sel]) ** 2)))


def truth_check(
    model: RobotModel, log: pd.DataFrame, *, scenario: str = "", skip_settle: bool = True, linear: bool = False
) -> TruthCheck:
    """Estimate from the true kinematics of a bench log and compare with the true wrenches
    (``energy``: exact geometry, the default; ``linear``: also with the linearized compatibility,
    method ``energy_linear``)."""
    Q, QD, QDD, C = true_state(model, log)
    keep = np.ones(len(log), dtype=bool)
    if skip_settle and "phase" in log:
        keep &= log["phase"].to_numpy() != "settle"
    keep &= C.any(axis=1)
    keep[[0, -1]] = False  # one-sided differences at the ends
    idx = np.flatnonzero(keep)
    est = {
        "energy": EnergyEstimator(model).estimate_batch(Q[idx], QD[idx], QDD[idx], contacts=C[idx]),
        "pinv": PinvEstimator(model).estimate_batch(Q[idx], QD[idx], QDD[idx], contacts=C[idx]),
    }
    if linear:
        el = EnergyEstimator(model, geometry="linear")
        est["energy_linear"] = el.estimate_batch(Q[idx], QD[idx], QDD[idx], contacts=C[idx])
    sub = log.iloc[idx]
    wr: dict[str, dict[str, float]] = {}
    tq: dict[str, dict[str, float]] = {}
    trel: dict[str, float] = {}
    seas = [e.joint for e in model.elements if e.encoder]
    for m, e in est.items():
        wr[m] = {}
        for c in model.contact_names:
            for comp in model.wrench_components:
                err = np.asarray(e.component(c, comp)) - sub[f"true.{c}.{comp}"].to_numpy()
                wr[m][f"{c}.{comp}"] = float(np.sqrt(np.mean(err**2)))
        tq[m] = {}
        rel = 0.0
        for j in seas:
            tr = sub[f"true.tau.{j}"].to_numpy()
            err = np.asarray(e.torque(j)) - tr
            tq[m][j] = float(np.sqrt(np.mean(err**2)))
            rel = max(rel, tq[m][j] / max(float(np.max(np.abs(tr))), 1e-12))
        trel[m] = rel
    per_phase: dict[str, dict[str, float]] = {}
    if "phase" in log:
        ph = sub["phase"].to_numpy()
        W = model.weight
        for p in pd.unique(ph):
            sel = ph == p
            row = {"n": float(sel.sum())}
            for m, e in est.items():
                errs = [
                    (np.asarray(e.component(c, "Fz"))[sel] - sub[f"true.{c}.Fz"].to_numpy()[sel])
                    for c in model.contact_names
                ]
                row[m] = max(float(np.sqrt(np.mean(x**2))) for x in errs) / W
            per_phase[str(p)] = row
    per_group: dict[str, dict[str, float]] = {}
    if "phase" in log:
        masks = phase_groups(log, model.contact_names)
        for gname, mask in masks.items():
            sel = mask[idx]
            row = {"n": float(sel.sum())}
            for m, e in est.items():
                if not sel.any():
                    row.update({f"{m}.Fz/W": math.nan, f"{m}.Fx": math.nan, f"{m}.tau": math.nan})
                    continue

                row[f"{m}.Fz/W"] = (
                    max(_rmse(e.component(c, "Fz"), sub[f"true.{c}.Fz"], sel) for c in model.contact_names)
                    / model.weight
                )
                row[f"{m}.Fx"] = max(_rmse(e.component(c, "Fx"), sub[f"true.{c}.Fx"], sel) for c in model.contact_names)
                row[f"{m}.tau"] = max(_rmse(e.torque(j), sub[f"true.tau.{j}"], sel) for j in seas)
            per_group[gname] = row
    return TruthCheck(scenario, int(idx.size), model.weight, wr, trel, tq, per_phase, per_group)
