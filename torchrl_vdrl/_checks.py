"""Argument checks shared by the modules: one message format for every count and every positive size."""
from __future__ import annotations

import math


def check_count(name: str, value: object) -> None:
    """Raises ``ValueError`` unless ``value`` is an integer >= 1 (a bool is not a count)."""
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name} must be an integer >= 1, got {value!r}.")


def check_positive_finite(name: str, value: object, unit: str) -> None:
    """Raises ``ValueError`` unless ``value`` is a finite real number > 0 (a bool is not one); ``unit`` follows the
    requirement in the message, e.g. ``"(raw return units) or None"``."""
    if isinstance(value, bool) or not (isinstance(value, (int, float)) and 0 < value < math.inf):
        raise ValueError(f"{name} must be a finite number > 0 {unit}, got {value!r}.")
