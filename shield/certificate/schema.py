"""The JSON checks of a certificate: each error names the first bad field."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "MAX_AGENTS",
    "MAX_DIRECTIONS",
    "field_error",
    "finite_matrix",
    "is_finite_number",
    "is_number",
    "need_field",
]

MAX_DIRECTIONS = 10_000
"""The most directions a run may use and a certificate may hold (``rebar verify --directions``):
the polygon of a step is O(K log K) work, the MILPs K per step; a certificate asking for more is
refused before any work."""
MAX_AGENTS = 256
"""The most agents a run may verify and a certificate may hold (N (N - 1) / 2 pairs: 32,640)."""


def field_error(message: str) -> ValueError:
    """The error of a bad certificate field (``"certificate: <message>"``)."""
    return ValueError(f"certificate: {message}")


def need_field(obj: Any, key: str, where: str, types: type | tuple[type, ...]) -> Any:
    """``obj[key]``, which must exist and have one of ``types`` (a bool is not a number);
    ``where`` prefixes the field's name in the error."""
    if not isinstance(obj, dict) or key not in obj:
        raise field_error(f"missing field {where}{key!r}")
    value = obj[key]
    kinds = types if isinstance(types, tuple) else (types,)
    if not isinstance(value, kinds) or (isinstance(value, bool) and bool not in kinds):
        names = " or ".join(t.__name__ for t in kinds)
        raise field_error(f"field {where}{key!r} should be {names}, got {type(value).__name__}")
    return value


def finite_matrix(value: Any, where: str, cols: int) -> NDArray[np.float64]:
    """``value`` as a finite float64 ``(K, cols)`` array, or the error naming ``where``."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise field_error(f"field {where} is not a numeric array") from None
    if arr.ndim != 2 or arr.shape[1] != cols:
        raise field_error(f"field {where} should have shape (K, {cols}), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise field_error(f"field {where} contains NaN or infinite values")
    return arr


def is_number(value: Any) -> bool:
    """An int or float that is not a bool."""
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def is_finite_number(value: Any) -> bool:
    """:func:`is_number` and finite as a float64 (JSON's integers are unbounded: ``1e400``
    written as an integer has no float, and is not finite)."""
    if not is_number(value):
        return False
    try:
        return math.isfinite(float(value))
    except OverflowError:
        return False
