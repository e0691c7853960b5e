"""Result dataclasses of the estimators.

An :class:`Estimate` holds one sample or, with a leading sample axis on every array, a batch;
``estimate[i]`` is the single-sample view of sample ``i``.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from enum import IntFlag
from typing import TYPE_CHECKING

import numpy as np

from castigliano import _flags as F

if TYPE_CHECKING:
    from castigliano.model import RobotModel


class Status(IntFlag):
    """Per-sample status flags (combine with ``|``)."""

    CONVERGED = F.CONVERGED  #: energy minimum found: compatibility residual <= tol
    DETERMINATE = F.DETERMINATE  #: no null space (one contact, or none): solved directly
    NO_CONTACT = F.NO_CONTACT  #: no active contact: all loads come from the dynamics
    RANK_DEFICIENT = F.RANK_DEFICIENT  #: some split directions load no spring (min-norm there)
    BASE_UNBALANCED = F.BASE_UNBALANCED  #: the contacts cannot balance the base rows
    MAX_ITER = F.MAX_ITER  #: Newton stopped at the iteration cap before tol
    LINE_SEARCH_FAILED = F.LINE_SEARCH_FAILED  #: no descent found (should not happen)
    OUT_OF_RANGE = F.OUT_OF_RANGE  #: a deflection left its law's declared range
    COP_OUTSIDE_SOLE = F.COP_OUTSIDE_SOLE  #: a centre of pressure lies outside its sole
    TENSILE_CONTACT = F.TENSILE_CONTACT  #: an active contact pulls on the ground (Fz < 0)
    BAD_INPUT = F.BAD_INPUT  #: the dynamics terms were not finite: no estimate (NaN)
    MEASUREMENT_MISMATCH = F.MEASUREMENT_MISMATCH  #: fused: measured deflections disagree with the model (chi2)
    IMPLAUSIBLE_WRENCH = F.IMPLAUSIBLE_WRENCH  #: a contact force above 20 body weights (or not finite)
    CONTACT_MISMATCH = F.CONTACT_MISMATCH  #: the contact flags contradict the evidence (pipeline, contacts="check")
    COP_BEYOND_MARGIN = F.COP_BEYOND_MARGIN  #: a centre of pressure outside its sole by more than 10 % of its size
    WEIGHT_MISMATCH = F.WEIGHT_MISMATCH  #: a quasi-static row whose total vertical force is not the weight
    CONSTRAINED = F.CONSTRAINED  #: a contact inequality (Fz >= 0, friction, CoP in the sole) is active

    @classmethod
    def failures(cls) -> Status:
        """Flags that mean the numbers should not be trusted (``ok`` is false): the solve failed, the
        input was bad, or the result is not physical — a deflection outside its law's declared range,
        a contact pulling on the ground, a contact force above 20 body weights, contact flags that
        contradict the evidence, a centre of pressure beyond the sole's margin, a quasi-static row
        that does not carry the weight."""
        return (
            cls.BASE_UNBALANCED
            | cls.MAX_ITER
            | cls.LINE_SEARCH_FAILED
            | cls.BAD_INPUT
            | cls.OUT_OF_RANGE
            | cls.TENSILE_CONTACT
            | cls.IMPLAUSIBLE_WRENCH
            | cls.CONTACT_MISMATCH
            | cls.COP_BEYOND_MARGIN
            | cls.WEIGHT_MISMATCH
        )

    @classmethod
    def describe(cls, value: int) -> str:
        names = [f.name for f in cls if f.name and int(value) & int(f)]
        return "|".join(names) if names else "NONE"


@dataclass(frozen=True)
class ContactWrench:
    """One contact's wrench of one sample, in world axes.

    Attributes:
        force_in_world: ``(3,)`` [N] force on the robot at the contact point.
        moment_in_world: ``(3,)`` [N m] moment about the contact point.
        point_in_world: ``(3,)`` [m] the contact point.
        cop_in_world: ``(3,)`` [m] centre of pressure on the horizontal plane through the point
            (NaN when unloaded).
    """

    name: str
    force_in_world: np.ndarray
    moment_in_world: np.ndarray
    point_in_world: np.ndarray
    cop_in_world: np.ndarray
    active: bool
    cop_inside_sole: bool


@dataclass(frozen=True, slots=True)
class EstimateLabels:
    """The names of an estimator's results, shared by all its :class:`Estimate` objects."""

    method: str  #: ``"energy"``, ``"energy_exact"`` (exact geometry), ``"pinv"`` or ``"nlp"``
    contact_names: tuple[str, ...]
    wrench_components: tuple[str, ...]  #: e.g. ``("Fx", "Fz", "My")`` planar
    joint_names: tuple[str, ...]  #: joints after the base, model order
    element_names: tuple[str, ...]  #: compliant elements, model order

    @classmethod
    def for_model(cls, model: RobotModel, method: str) -> EstimateLabels:
        return cls(
            method=method,
            contact_names=tuple(model.contact_names),
            wrench_components=tuple(model.wrench_components),
            joint_names=tuple(model.joint_names),
            element_names=tuple(model.element_names),
        )


@dataclass(kw_only=True, slots=True)
class Estimate:
    """Estimated contact wrenches, joint torques and spring states (constructed by keyword).

    Array fields have a leading sample axis ``(S, ...)`` for a batch.

    Attributes:
        labels: the names below, shared by the estimator's results; also read as
            ``method``, ``contact_names``, ``wrench_components``, ``joint_names``,
            ``element_names`` (see :class:`EstimateLabels`).
        wrench: ``(..., k, d)`` contact wrenches [N, N m], world axes, at each contact point;
            components named by ``wrench_components`` (``Fx, Fz, My`` planar).
        contact_point: ``(..., k, 3)`` contact points in the world [m].
        cop: ``(..., k, 3)`` centres of pressure in the world [m] (NaN when unloaded/inactive).
        cop_inside_sole: ``(..., k)`` whether each CoP lies inside its sole polygon.
        active: ``(..., k)`` contacts that were in contact.
        joint_torque: ``(..., n_j)`` joint generalized forces [N m | N], joint order of the model.
        spring_load: ``(..., m)`` load of each compliant element [N m | N].
        deflection: ``(..., m)`` deflection of each compliant element [rad | m].
        complementary_energy: ``(..., m)`` complementary energy of each element [J].
        compatibility_residual: ``(...)`` relative residual of the compatibility equations.
        equilibrium_residual: ``(...)`` norm of the unbalanced base rows [N, N m].
        iterations: ``(...)`` Newton iterations.
        null_space_dim: ``(...)`` statically indeterminate directions (3 planar, 6 spatial in
            double stance; 0 in single stance).
        unresolved_dim: ``(...)`` of those, directions no spring resolves.
        status: ``(...)`` :class:`Status` flags.
        wrench_std: ``(..., k, d)`` posterior standard deviation of each wrench component [N, N m]
            (the fused estimator, docs/design.md §5; NaN for the others).
        spring_load_std: ``(..., m)`` posterior standard deviation of each spring load [N m | N]
            (fused; NaN otherwise).
        chi2: ``(...)`` the measured deflections' chi-square at the solution (fused; NaN otherwise);
            ``chi2 / chi2_dof`` is the normalized innovation, ~1 when model and sensors agree.
        chi2_dof: ``(...)`` its degrees of freedom: the number of measured deflections.
    """

    labels: EstimateLabels
    wrench: np.ndarray
    contact_point: np.ndarray
    cop: np.ndarray
    cop_inside_sole: np.ndarray
    active: np.ndarray
    joint_torque: np.ndarray
    spring_load: np.ndarray
    deflection: np.ndarray
    complementary_energy: np.ndarray
    compatibility_residual: np.ndarray
    equilibrium_residual: np.ndarray
    iterations: np.ndarray
    null_space_dim: np.ndarray
    unresolved_dim: np.ndarray
    status: np.ndarray
    wrench_std: np.ndarray
    spring_load_std: np.ndarray
    chi2: np.ndarray
    chi2_dof: np.ndarray

    # -- labels ------------------------------------------------------------------------------
    @property
    def method(self) -> str:
        return self.labels.method

    @property
    def contact_names(self) -> tuple[str, ...]:
        return self.labels.contact_names

    @property
    def wrench_components(self) -> tuple[str, ...]:
        return self.labels.wrench_components

    @property
    def joint_names(self) -> tuple[str, ...]:
        return self.labels.joint_names

    @property
    def element_names(self) -> tuple[str, ...]:
        return self.labels.element_names

    # -- shape -------------------------------------------------------------------------------
    @property
    def is_batch(self) -> bool:
        return self.joint_torque.ndim == 2

    def __bool__(self) -> bool:
        return True

    def __len__(self) -> int:
        if not self.is_batch:
            raise TypeError("a single-sample Estimate has no length")
        return int(self.joint_torque.shape[0])

    def __getitem__(self, i: int) -> Estimate:
        if not self.is_batch:
            raise TypeError("a single-sample Estimate cannot be indexed")
        return Estimate(labels=self.labels, **{name: getattr(self, name)[i] for name in _ARRAY_FIELDS})

    def copy(self) -> Estimate:
        """A deep copy of the arrays (those of a :class:`~castigliano.estimators.base.Stream`
        result are overwritten by its next step); the labels are shared."""
        return Estimate(labels=self.labels, **{name: getattr(self, name).copy() for name in _ARRAY_FIELDS})

    # -- derived -----------------------------------------------------------------------------
    @property
    def energy(self) -> np.ndarray | float:
        """Total complementary energy stored in the springs [J]."""
        e = self.complementary_energy.sum(axis=-1)
        return float(e) if np.ndim(e) == 0 else e

    @property
    def ok(self) -> np.ndarray | bool:
        """No failure flag (see :meth:`Status.failures`)."""
        res = (self.status & int(Status.failures())) == 0
        return bool(res) if np.ndim(res) == 0 else res

    def _contact(self, name: str) -> int:
        try:
            return self.contact_names.index(name)
        except ValueError:
            from castigliano.errors import UnknownNameError

            raise UnknownNameError(name, "contact", list(self.contact_names)) from None

    def component(self, contact: str, component: str) -> np.ndarray | float:
        """One wrench component, e.g. ``est.component("left", "Fz")`` [N | N m]."""
        c = self._contact(contact)
        try:
            d = self.wrench_components.index(component)
        except ValueError:
            from castigliano.errors import UnknownNameError

            raise UnknownNameError(component, "wrench component", list(self.wrench_components)) from None
        v = self.wrench[..., c, d]
        return float(v) if np.ndim(v) == 0 else v

    def torque(self, joint: str) -> np.ndarray | float:
        """Generalized force of one joint [N m | N]."""
        try:
            j = self.joint_names.index(joint)
        except ValueError:
            from castigliano.errors import UnknownNameError

            raise UnknownNameError(joint, "joint", list(self.joint_names)) from None
        v = self.joint_torque[..., j]
        return float(v) if np.ndim(v) == 0 else v

    def contact(self, name: str) -> ContactWrench:
        """The wrench of one contact (single sample) as 3-vectors in world axes."""
        if self.is_batch:
            raise TypeError("use estimate[i].contact(name) on a batch")
        c = self._contact(name)
        f = np.zeros(3)
        mo = np.zeros(3)
        for d, comp in enumerate(self.wrench_components):
            axis = "xyz".index(comp[1].lower())
            (f if comp[0] == "F" else mo)[axis] = self.wrench[c, d]
        return ContactWrench(
            name,
            f,
            mo,
            self.contact_point[c].copy(),
            self.cop[c].copy(),
            bool(self.active[c]),
            bool(self.cop_inside_sole[c]),
        )

    def status_text(self) -> str | list[str]:
        """Status flag names (per sample for a batch)."""
        if self.is_batch:
            return [Status.describe(int(s)) for s in self.status]
        return Status.describe(int(self.status))


_ARRAY_FIELDS = tuple(f.name for f in fields(Estimate) if f.name != "labels")
