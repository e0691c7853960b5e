"""The real check: estimators on the bench's *true* kinematics versus the bench's true wrenches.

``Q`` from ``true.base.*`` and ``true.q.*`` (pelvis slides included), ``QD``/``QDD`` by
differentiating them (``numpy.gradient``, second-order central differences, at the log rate),
contacts from ``true.contact.*``; then :class:`~castigliano.EnergyEstimator` and
:class:`~castigliano.PinvEstimator`, compared with ``true.<contact>.*`` and ``true.tau.*``.
Nothing of the bench is tuned to the estimator: this only reads the log.
"""

from __future__ import annotations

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
        per_phase: ``{phase: {"energy": rmse Fz / W, "pinv": ...}}`` (all contacts pooled).
    """

    scenario: str
    samples: int
    weight: float
    wrench_rmse: dict[str, dict[str, float]]
    torque_rel: dict[str, float]
    torque_rmse: dict[str, dict[str, float]]
    per_phase: dict[str, dict[str, float]] = field(default_factory=dict)

    def fz_rel(self, method: str) -> float:
        """max over contacts of RMSE(Fz) / weight [-]."""
        return max(v for k, v in self.wrench_rmse[method].items() if k.endswith(".Fz")) / self.weight

    def __str__(self) -> str:
        keys = list(self.wrench_rmse["energy"])
        lines = [f"{self.scenario}: {self.samples} samples, weight {self.weight:.1f} N"]
        lines.append(f"{'RMSE':<12}{'energy':>12}{'pinv':>12}{'pinv/energy':>14}")
        for k in keys:
            e, p = self.wrench_rmse["energy"][k], self.wrench_rmse["pinv"][k]
            lines.append(f"{k:<12}{e:12.3f}{p:12.3f}{p / max(e, 1e-12):14.1f}")
        lines.append(f"{'Fz/W [%]':<12}{100 * self.fz_rel('energy'):12.3f}{100 * self.fz_rel('pinv'):12.3f}")
        lines.append(f"{'tau/peak[%]':<12}{100 * self.torque_rel['energy']:12.3f}{100 * self.torque_rel['pinv']:12.3f}")
        for ph, v in self.per_phase.items():
            lines.append(
                f"  phase {ph:<18} Fz RMSE/W: energy {100 * v['energy']:.3f} %, "
                f"pinv {100 * v['pinv']:.3f} %  (n={int(v['n'])})"
            )
        return "\n".join(lines)


def truth_check(model: RobotModel, log: pd.DataFrame, *, scenario: str = "", skip_settle: bool = True) -> TruthCheck:
    """Estimate from the true kinematics of a bench log and compare with the true wrenches."""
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
    return TruthCheck(scenario, int(idx.size), model.weight, wr, trel, tq, per_phase)
