"""Exception hierarchy.

Every error castigliano raises on purpose derives from :class:`CastiglianoError` and carries
the offending data as attributes, so that callers can react programmatically and users read a
message that names the parameter, joint, contact or sample at fault.
"""

from __future__ import annotations

from typing import Any


class CastiglianoError(Exception):
    """Root of all castigliano errors."""


class ModelError(CastiglianoError):
    """A model file or model description is invalid.

    Attributes:
        parameter: dotted path of the offending entry, e.g. ``"compliance.hip_left.k"``.
        value: the offending value (or ``None``).
    """

    def __init__(self, message: str, *, parameter: str | None = None, value: Any = None):
        self.parameter = parameter
        self.value = value
        where = f"[{parameter}] " if parameter else ""
        super().__init__(f"{where}{message}")


class UnknownNameError(ModelError):
    """A joint, frame, contact or body name does not exist in the model.

    Attributes:
        name: the unknown name.
        kind: what it was supposed to be (``"joint"``, ``"frame"``, ``"contact"``...).
        known: the names that do exist.
    """

    def __init__(self, name: str, kind: str, known: list[str], *, parameter: str | None = None):
        self.name = name
        self.kind = kind
        self.known = list(known)
        shown = ", ".join(self.known[:20]) + (" ..." if len(self.known) > 20 else "")
        super().__init__(
            f"unknown {kind} {name!r}; known {kind}s: {shown or '(none)'}",
            parameter=parameter,
            value=name,
        )


class LawError(ModelError):
    """A compliance law is ill-defined (bad coefficients, bad table, bad range)."""


class NonMonotoneLawError(LawError):
    """A constitutive law is not strictly increasing over its declared range.

    Its complementary energy would not be convex there and the estimate would not be unique.

    Attributes:
        deflection: a deflection [rad or m] where the stiffness is not positive.
        stiffness: the stiffness found there [N m/rad or N/m].
    """

    def __init__(self, message: str, *, parameter: str | None, deflection: float, stiffness: float):
        self.deflection = float(deflection)
        self.stiffness = float(stiffness)
        super().__init__(
            f"{message}: stiffness {stiffness:.6g} <= 0 at deflection {deflection:.6g}",
            parameter=parameter,
            value=(deflection, stiffness),
        )


class InputError(CastiglianoError):
    """A state or signal passed to castigliano is invalid (shape, NaN/inf, unknown name).

    Attributes:
        parameter: the argument at fault (``"q"``, ``"qdd"``, ``"contacts"``...).
        sample: index of the first offending sample, if the input is a batch.
        index: index of the first offending component within the sample, if known.
    """

    def __init__(
        self,
        message: str,
        *,
        parameter: str | None = None,
        sample: int | None = None,
        index: int | None = None,
    ):
        self.parameter = parameter
        self.sample = sample
        self.index = index
        where = []
        if parameter:
            where.append(parameter)
        if sample is not None:
            where.append(f"sample {sample}")
        if index is not None:
            where.append(f"component {index}")
        prefix = f"[{', '.join(where)}] " if where else ""
        super().__init__(f"{prefix}{message}")


class LogError(InputError):
    """A log table does not follow the documented schema (docs/log-format.md).

    Attributes:
        column: the offending column, if one is at fault.
        row: the first offending row (0-based data row, header not counted), if known.
        path: the file the log came from, if any.
    """

    def __init__(
        self,
        message: str,
        *,
        column: str | None = None,
        row: int | None = None,
        path: str | None = None,
    ):
        self.column = column
        self.row = row
        self.path = path
        self.detail = message  # the message without the location prefix
        where = []
        if path:
            where.append(str(path))
        if column:
            where.append(f"column {column!r}")
        if row is not None:
            where.append(f"row {row}")
        self.parameter = column
        self.sample = row
        self.index = None
        prefix = f"[{', '.join(where)}] " if where else ""
        CastiglianoError.__init__(self, f"{prefix}{message}")


class AlignmentError(InputError):
    """Two recordings cannot be aligned in time with confidence (docs/lab-data.md): the best
    cross-correlation is too weak, ambiguous or at the edge of the searched offsets.

    Attributes:
        correlation: the peak normalized correlation found (NaN if none).
        offset: the offset at that peak [s] (NaN if none).
    """

    def __init__(self, message: str, *, correlation: float = float("nan"), offset: float = float("nan")):
        self.correlation = float(correlation)
        self.offset = float(offset)
        super().__init__(message, parameter="offset")


class BenchError(CastiglianoError):
    """The simulated bench failed (the robot fell, a foot slipped off its plate, a bad scenario).

    Attributes:
        scenario: the scenario being simulated.
        time: simulated time of the failure [s], if known.
    """

    def __init__(self, message: str, *, scenario: str | None = None, time: float | None = None):
        self.scenario = scenario
        self.time = time
        where = [w for w in (scenario, f"t={time:.3f} s" if time is not None else None) if w]
        prefix = f"[{', '.join(where)}] " if where else ""
        super().__init__(f"{prefix}{message}")


class SingularPoseError(CastiglianoError):
    """The contacts cannot balance the floating base at this pose (rank-deficient base rows).

    Attributes:
        sample: index of the offending sample (0 for a single state).
        rank: numerical rank of the base rows of the contact Jacobian.
        required: number of base rows.
    """

    def __init__(self, message: str, *, sample: int, rank: int, required: int):
        self.sample = sample
        self.rank = rank
        self.required = required
        super().__init__(f"[sample {sample}] {message} (rank {rank} < {required})")


class SolverError(CastiglianoError):
    """An optional backend solver failed; the backend's own exception is chained."""


class MissingExtraError(CastiglianoError):
    """An optional dependency is not installed.

    Attributes:
        package: the missing import.
        extra: the castigliano extra that installs it.
    """

    def __init__(self, package: str, extra: str):
        self.package = package
        self.extra = extra
        super().__init__(
            f"this feature needs the optional package {package!r}; install it with: pip install 'castigliano[{extra}]'"
        )
