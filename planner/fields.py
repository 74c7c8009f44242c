"""Checks of decoded TOML/JSON values, shared by problem files and tool specs: every error
names the field (``ProblemError.field``) and says what is wrong with it."""

from __future__ import annotations

import math
from typing import Any

import numpy as np


class ProblemError(ValueError):
    """A problem that cannot be planned; the message names the field."""

    def __init__(self, field_name: str, message: str):
        super().__init__(f"{field_name}: {message}" if field_name else message)
        self.field = field_name
        self.reason = message


def number(value: Any, where: str, positive: bool = False, bound: float | None = None) -> float:
    """A finite number (> 0 with ``positive``; |value| <= ``bound`` if given)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ProblemError(where, f"must be a number, got {type(value).__name__}")
    value = float(value)
    if not math.isfinite(value):
        raise ProblemError(where, "must be finite (got NaN or infinity)")
    if positive and value <= 0:
        raise ProblemError(where, f"must be positive, got {value}")
    if bound is not None and abs(value) > bound:
        raise ProblemError(where, f"must be between {-bound:g} and {bound:g}, got {value}")
    return value


def vector(value: Any, n: int, where: str, bound: float | None = None) -> np.ndarray:
    """A list of n finite numbers."""
    if not isinstance(value, (list, tuple)):
        raise ProblemError(where, f"must be a list of {n} numbers")
    if len(value) != n:
        raise ProblemError(where, f"must have {n} numbers, got {len(value)}")
    return np.array([number(v, f"{where}[{i}]", bound=bound) for i, v in enumerate(value)], dtype=float)


def check_keys(table: Any, allowed: set[str], required: set[str], where: str) -> None:
    """A table with only the allowed keys and every required one."""
    if not isinstance(table, dict):
        raise ProblemError(where, "must be a table")
    for key in table:
        if key not in allowed:
            raise ProblemError(f"{where}.{key}" if where else key,
                               f"unknown field (allowed: {', '.join(sorted(allowed))})")
    for key in sorted(required):
        if key not in table:
            raise ProblemError(f"{where}.{key}" if where else key, "missing required field")
