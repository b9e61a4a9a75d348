"""The check shared by every settings and parameter class: a field is a positive finite number."""

from __future__ import annotations

import math


def is_positive(value: object) -> bool:
    """True if ``value`` is an int or float, finite and > 0."""
    return isinstance(value, int | float) and math.isfinite(value) and value > 0


def require_positive(obj: object, *names: str) -> None:
    """Raise unless every field ``names`` of ``obj`` is a positive finite number.

    Raises
    ------
    ValueError
        naming the class and the field, ``"VehicleParams.speed_m_s must be a positive finite
        number, got -1.0"``.
    """
    for name in names:
        value = getattr(obj, name)
        if not is_positive(value):
            raise ValueError(
                f"{type(obj).__name__}.{name} must be a positive finite number, got {value!r}"
            )
