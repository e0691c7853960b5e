"""Typed, validated access to model-file tables; errors name the dotted parameter path."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from castigliano.errors import ModelError

_MISSING = object()


def table(parent: Mapping[str, Any], key: str, path: str) -> Mapping[str, Any]:
    """Sub-table ``parent[key]``; a :class:`ModelError` naming ``path.key`` when absent."""
    where = f"{path}.{key}" if path else key
    value = parent.get(key, _MISSING)
    if value is _MISSING:
        raise ModelError("missing table", parameter=where)
    if not isinstance(value, Mapping):
        raise ModelError(f"must be a table, got {type(value).__name__}", parameter=where, value=value)
    return value


def number(
    parent: Mapping[str, Any],
    key: str,
    path: str,
    *,
    default: Any = _MISSING,
    positive: bool = False,
    nonnegative: bool = False,
) -> float:
    """A finite float ``parent[key]`` with optional sign checks."""
    where = f"{path}.{key}" if path else key
    value = parent.get(key, default)
    if value is _MISSING:
        raise ModelError("missing parameter", parameter=where)
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ModelError(f"must be a number, got {value!r}", parameter=where, value=value)
    v = float(value)
    if not math.isfinite(v):
        raise ModelError(f"must be finite, got {v}", parameter=where, value=v)
    if positive and not v > 0:
        raise ModelError(f"must be > 0, got {v}", parameter=where, value=v)
    if nonnegative and v < 0:
        raise ModelError(f"must be >= 0, got {v}", parameter=where, value=v)
    return v


def vector(
    parent: Mapping[str, Any],
    key: str,
    path: str,
    n: int | None,
    *,
    default: Any = _MISSING,
    positive: bool = False,
) -> np.ndarray:
    """A finite float vector of length ``n`` (any length when ``n`` is None)."""
    where = f"{path}.{key}" if path else key
    value = parent.get(key, default)
    if value is _MISSING:
        raise ModelError("missing parameter", parameter=where)
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ModelError(f"must be a list of numbers, got {value!r}", parameter=where, value=value) from None
    if arr.ndim != 1 or (n is not None and arr.size != n):
        want = f"{n} numbers" if n is not None else "a flat list of numbers"
        raise ModelError(f"must be {want}, got {value!r}", parameter=where, value=value)
    if not np.all(np.isfinite(arr)):
        raise ModelError(f"must be finite, got {value!r}", parameter=where, value=value)
    if positive and not np.all(arr > 0):
        raise ModelError(f"all entries must be > 0, got {value!r}", parameter=where, value=value)
    return arr


def string(parent: Mapping[str, Any], key: str, path: str, *, default: Any = _MISSING) -> str:
    where = f"{path}.{key}" if path else key
    value = parent.get(key, default)
    if value is _MISSING:
        raise ModelError("missing parameter", parameter=where)
    if not isinstance(value, str):
        raise ModelError(f"must be a string, got {value!r}", parameter=where, value=value)
    return value


def boolean(parent: Mapping[str, Any], key: str, path: str, *, default: Any = _MISSING) -> bool:
    """A TOML boolean (``true``/``false``); a string such as ``"false"`` is refused (``bool("false")``
    would read it as true)."""
    where = f"{path}.{key}" if path else key
    value = parent.get(key, default)
    if value is _MISSING:
        raise ModelError("missing parameter", parameter=where)
    if not isinstance(value, bool):
        raise ModelError(
            f"must be true or false (a TOML boolean, no quotes), got {value!r}", parameter=where, value=value
        )
    return value


def check_keys(parent: Mapping[str, Any], allowed: set[str], path: str) -> None:
    """Refuse unknown keys (typos would otherwise be silently ignored)."""
    unknown = sorted(set(parent) - allowed)
    if unknown:
        raise ModelError(
            f"unknown key(s) {', '.join(unknown)}; allowed: {', '.join(sorted(allowed))}",
            parameter=path or None,
            value=unknown,
        )
