"""What a series elastic actuator's two encoders measure: the joint load, with its damper and friction.

Sign convention (docs/design.md (F2)). The generalized force at an SEA joint — the load ``l_e``
of the estimators, the joint row of ``M q̈ + h = Sᵀ τ + Jᵀ w`` — is

    l_e = f_e(a_e) + c_e ȧ_e − F_e tanh(q̇_e / v_e) − b_e q̇_e                          [N m | N]

with ``a_e = motor − q`` the spring deflection [rad | m], ``f_e`` its law, ``c_e`` the damping in
parallel with the spring (model-file key ``damping``), ``F_e`` the Coulomb friction of the joint's
bearing, opposing the link's motion ``q̇_e`` relative to its parent (``friction``), smoothed over
``v_e`` (``friction_velocity``), and its viscous friction ``b_e`` (``viscous``). The fused solve
compares deflections, so a measured load is carried as its **equivalent deflection**
``a_eq = f⁻¹(l_meas)`` — the deflection a spring alone would need to carry it — with the variance
of the damper and friction terms turned into a deflection by the local stiffness,
``σ_l² / f'(a_eq)²``:

* dampers: ``(DAMPING_SIGMA c ȧ)² + (DAMPING_SIGMA b q̇)²`` — a damping coefficient is rarely
  known better than a quarter;
* friction: with ``s = tanh²(q̇ / v)``, ``(1 − s) F² / 3 + s (FRICTION_SIGMA F)²`` — at rest the
  bearing holds anything in ``[−F, F]`` (uniform: variance ``F²/3``), sliding it is ``±F`` known
  to a quarter.

With ``damping = friction = viscous = 0`` (the defaults) ``a_eq`` is the measured deflection and the extra
variance is 0: the fused estimator is unchanged.
"""

from __future__ import annotations

import numpy as np

from castigliano.model import RobotModel

#: relative uncertainty of a declared damping coefficient [-]
DAMPING_SIGMA = 0.25
#: relative uncertainty of a declared Coulomb friction level while sliding [-]
FRICTION_SIGMA = 0.25


def has_losses(model: RobotModel) -> bool:
    """Whether any element declares damping or friction (else the measurements need no correction)."""
    return any(e.damping > 0 or e.friction > 0 or e.viscous > 0 for e in model.elements)


def equivalent_deflection(
    model: RobotModel,
    deflection: np.ndarray,
    deflection_rate: np.ndarray | None,
    joint_velocity: np.ndarray | None,
) -> tuple[np.ndarray, np.ndarray]:
    """Equivalent deflections and their extra variance, ``(S, m)`` each, from measured deflections.

    Args:
        deflection: ``(S, m)`` measured ``a = motor − q`` [rad | m] in ``model.element_names``
            order, NaN where not measured.
        deflection_rate: ``(S, m)`` ``ȧ`` [rad/s | m/s] (``None``: the dampers are ignored).
        joint_velocity: ``(S, m)`` ``q̇`` of each element's joint [rad/s | m/s] (``None``: friction
            ignored).

    Returns:
        ``a_eq`` [rad | m] and the variance [rad² | m²] to add to the encoders' (module docstring).
    """
    a = np.asarray(deflection, dtype=float)
    extra = np.zeros_like(a)
    if not has_losses(model):
        return a, extra
    load = np.empty_like(a)
    load_var = np.zeros_like(a)
    for k, e in enumerate(model.elements):
        load[:, k] = e.law.load(a[:, k])
        if e.damping > 0 and deflection_rate is not None:
            damper = e.damping * np.nan_to_num(deflection_rate[:, k])
            load[:, k] += damper
            load_var[:, k] += (DAMPING_SIGMA * damper) ** 2
        if e.viscous > 0 and joint_velocity is not None:
            bearing = e.viscous * joint_velocity[:, k]
            load[:, k] -= bearing
            load_var[:, k] += (DAMPING_SIGMA * bearing) ** 2
        if e.friction > 0 and joint_velocity is not None:
            th = np.tanh(joint_velocity[:, k] / e.friction_velocity)
            load[:, k] -= e.friction * th
            s = th * th
            load_var[:, k] += (1.0 - s) * e.friction**2 / 3.0 + s * (FRICTION_SIGMA * e.friction) ** 2
    a_eq = np.empty_like(a)
    for k, e in enumerate(model.elements):
        if e.damping == 0 and e.friction == 0 and e.viscous == 0:
            a_eq[:, k] = a[:, k]
            continue
        a_eq[:, k] = e.law.deflection(load[:, k])
        extra[:, k] = load_var[:, k] / e.law.stiffness(a_eq[:, k]) ** 2
    nan = np.isnan(a)
    a_eq[nan] = np.nan
    extra[nan] = 0.0
    return a_eq, extra


__all__ = ["DAMPING_SIGMA", "FRICTION_SIGMA", "equivalent_deflection", "has_losses"]
