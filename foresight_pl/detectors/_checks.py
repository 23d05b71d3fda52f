"""Constructor argument checks shared by the built-in heads."""

from __future__ import annotations

from foresight_pl.errors import ConfigError


def positive_int(head: str, name: str, value: object) -> int:
    """`value` as a positive int, or a ConfigError naming the head and argument."""
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ConfigError(f"detector head {head!r}: {name} must be a positive integer, found {value!r}")
    return value


def probability(head: str, name: str, value: object) -> float:
    """`value` as a float in [0, 1), or a ConfigError naming the head and argument."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0.0 <= float(value) < 1.0:
        raise ConfigError(f"detector head {head!r}: {name} must be in [0, 1), found {value!r}")
    return float(value)
