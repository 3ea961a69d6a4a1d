"""Argument checks shared by the modules: one message format for every count argument."""
from __future__ import annotations


def check_count(name: str, value: object) -> None:
    """Raises ``ValueError`` unless ``value`` is an integer >= 1 (a bool is not a count)."""
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name} must be an integer >= 1, got {value!r}.")
