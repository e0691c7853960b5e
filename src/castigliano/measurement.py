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
from numba import njit

from castigliano._near_inverse import deflection_near
from castigliano._piecewise import eval_piece, piece_of_deflection
from castigliano.model import RobotModel

#: relative uncertainty of a declared damping coefficient [-]
DAMPING_SIGMA = 0.25
#: relative uncertainty of a declared Coulomb friction level while sliding [-]
FRICTION_SIGMA = 0.25


def has_losses(model: RobotModel) -> bool:
    """Whether any element declares damping or friction (else the measurements need no correction)."""
    return any(e.damping > 0 or e.friction > 0 or e.viscous > 0 for e in model.elements)


def loss_table(model: RobotModel) -> np.ndarray:
    """``(4, m)``, rows ``damping, friction, friction_velocity, viscous`` of each element (the
    compiled :func:`equivalent_into` reads it; the fused kernel's ``measurement_model`` carries
    it as its last rows)."""
    return np.array(
        [[e.damping, e.friction, e.friction_velocity, e.viscous] for e in model.elements], dtype=float
    ).reshape(len(model.elements), 4).T.copy()


@njit(cache=True, inline="always")
def equivalent_one(laws, losses, e, ae, rate, velocity):  # pragma: no cover - compiled
    """``(a_eq, extra variance)`` of element ``e`` measured at ``ae``, with its deflection rate
    and joint velocity (NaN: that term ignored); the module docstring's equivalent deflection.
    ``losses (4, m)``: :func:`loss_table`."""
    knots, coef, load_at_knots, _, n_pieces, anchor_offset = laws
    c, fc, vs, b = losses[0, e], losses[1, e], losses[2, e], losses[3, e]
    if not np.isfinite(ae) or (c == 0.0 and fc == 0.0 and b == 0.0):
        return ae, 0.0
    load = eval_piece(  # f(ae), as law_load has it (inline: no compiled call)
        knots, coef, load_at_knots, n_pieces, anchor_offset, e, piece_of_deflection(knots, n_pieces, e, ae), ae
    )[0]
    var = 0.0
    if c > 0.0 and np.isfinite(rate):
        d = c * rate
        load += d
        var += (DAMPING_SIGMA * d) ** 2
    if np.isfinite(velocity):
        v = velocity
        if b > 0.0:
            load -= b * v
            var += (DAMPING_SIGMA * b * v) ** 2
        if fc > 0.0:
            th = np.tanh(v / vs)
            load -= fc * th
            sq = th * th
            var += (1.0 - sq) * fc * fc / 3.0 + sq * (FRICTION_SIGMA * fc) ** 2
    # the equivalent deflection is near the measured one (the losses are a small part of the load)
    aq, kq = deflection_near(knots, coef, load_at_knots, n_pieces, anchor_offset, e, load, ae)
    k = eval_piece(knots, coef, load_at_knots, n_pieces, anchor_offset, e, kq, aq)[1]
    return aq, var / (k * k)


@njit(cache=True)
def equivalent_into(laws, losses, a, rate, velocity, out_a, out_var):  # pragma: no cover - compiled
    """The compiled core of :func:`equivalent_deflection` on ``(S, m)`` arrays; ``rate`` or
    ``velocity`` with 0 rows: ignored. NaN deflections stay NaN (extra variance 0)."""
    S, m = a.shape
    has_rate = rate.shape[0] > 0
    has_vel = velocity.shape[0] > 0
    for i in range(S):
        for e in range(m):
            r = rate[i, e] if has_rate else np.nan
            v = velocity[i, e] if has_vel else np.nan
            out_a[i, e], out_var[i, e] = equivalent_one(laws, losses, e, a[i, e], r, v)


def loss_load(model: RobotModel, deflection_rate: np.ndarray | None, joint_velocity: np.ndarray | None) -> np.ndarray:
    """``(S, m)`` the losses' part of each SEA joint's load, ``c ȧ − F tanh(q̇ / v) − b q̇``
    [N m | N] (the joint load less the spring's: module docstring); 0 where a term's input is
    ``None`` or NaN."""
    arrays = [x for x in (deflection_rate, joint_velocity) if x is not None]
    if not arrays:
        return np.zeros((0, len(model.elements)))
    out = np.zeros(np.shape(arrays[0]))
    for k, e in enumerate(model.elements):
        if deflection_rate is not None and e.damping > 0:
            out[:, k] += e.damping * np.nan_to_num(deflection_rate[:, k])
        if joint_velocity is not None:
            v = np.nan_to_num(joint_velocity[:, k])
            out[:, k] -= e.friction * np.tanh(v / e.friction_velocity) + e.viscous * v
    return out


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
    a = np.ascontiguousarray(deflection, dtype=float)
    none = np.empty((0, a.shape[1]))
    out_a, out_var = np.empty_like(a), np.empty_like(a)
    equivalent_into(
        model.laws.kernel_args(),
        loss_table(model),
        a,
        none if deflection_rate is None else np.ascontiguousarray(deflection_rate, dtype=float),
        none if joint_velocity is None else np.ascontiguousarray(joint_velocity, dtype=float),
        out_a,
        out_var,
    )
    return out_a, out_var


__all__ = [
    "DAMPING_SIGMA",
    "FRICTION_SIGMA",
    "equivalent_deflection",
    "equivalent_into",
    "equivalent_one",
    "has_losses",
    "loss_load",
    "loss_table",
]
