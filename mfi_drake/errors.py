"""Configuration errors and the validation helpers every config dataclass uses.

An invalid input is a :class:`ConfigError` naming the dotted field and the rule it breaks,
raised before anything runs; the CLI prints it on one line and exits with status 2.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

#: The exit codes of every ``mfi-drake`` command: success; a run or a check that failed;
#: invalid input (refused before anything ran); a run outside what a Panda can do
#: (``simulate``) or, for ``certify``, a run on which no check applies.
EXIT_OK, EXIT_FAIL, EXIT_USAGE, EXIT_UNSAFE = 0, 1, 2, 3
EXIT_NOT_APPLICABLE = 3


def json_safe(value):
    """``value`` with numpy types as Python ones and NaN/inf as None (strict JSON)."""
    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    if isinstance(value, np.ndarray):
        return json_safe(value.tolist())
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


class ConfigError(ValueError):
    """An invalid configuration value: ``field`` is the dotted path, ``rule`` what it breaks."""

    def __init__(self, field: str, rule: str):
        self.field = field
        self.rule = rule
        super().__init__(f"{field}: {rule}")


def require(condition: bool, field: str, rule: str) -> None:
    """Raises ConfigError(field, rule) unless ``condition`` holds."""
    if not condition:
        raise ConfigError(field, rule)


def shown(x: float) -> str:
    """A number as given: the shortest text that reads back as the same float (``1.0000001``,
    ``1e-09``), without a trailing ``.0`` (``3``)."""
    text = repr(float(x))
    return text[:-2] if text.endswith(".0") else text


def _as_finite_array(value, field: str) -> np.ndarray:
    try:
        array = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ConfigError(field, "must be numeric") from None
    require(bool(np.all(np.isfinite(array))), field, "must be finite (no NaN or inf)")
    return array


def check_finite(value: float, field: str) -> float:
    """A finite scalar."""
    array = _as_finite_array(value, field)
    require(array.ndim == 0, field, "must be a scalar")
    return float(array)


def check_positive(value: float, field: str, *, allow_zero: bool = False) -> float:
    """A finite scalar > 0 (>= 0 with allow_zero)."""
    x = check_finite(value, field)
    bound = ">=" if allow_zero else ">"
    require(x >= 0.0 if allow_zero else x > 0.0, field, f"must be {bound} 0 (got {shown(x)})")
    return x


def check_interval(value: float, field: str, low: float, high: float, *,
                   low_open: bool = False, high_open: bool = False) -> float:
    """A finite scalar in the interval given; the message states the interval."""
    x = check_finite(value, field)
    left = "(" if low_open else "["
    right = ")" if high_open else "]"
    ok_low = x > low if low_open else x >= low
    ok_high = x < high if high_open else x <= high
    require(ok_low and ok_high, field,
            f"must be in {left}{low:g}, {high:g}{right} (got {shown(x)})")
    return x


def check_vector(value: Sequence[float], field: str, size: int) -> np.ndarray:
    """A finite vector of the given length."""
    array = _as_finite_array(value, field)
    require(array.shape == (size,), field,
            f"must be a list of {size} numbers (got shape {array.shape})")
    return array


#: check_diagonal's signs: the test of the entries and the rule it states.
_DIAGONAL_RULES = {
    "positive": (lambda a: a > 0, "must be positive definite (every entry > 0)"),
    "nonnegative": (lambda a: a >= 0, "must be positive semi-definite (every entry >= 0)"),
    "negative_semidefinite": (lambda a: a <= 0,
                              "must be negative semi-definite (every entry <= 0)"),
    "nonzero": (lambda a: a != 0, "must be non-singular (no zero entry)"),
    "any": (lambda a: np.ones_like(a, dtype=bool), ""),
}


def check_diagonal(value: Sequence[float], field: str, size: int, *, sign: str) -> np.ndarray:
    """Diagonal of a matrix given as a list; ``sign`` is a key of ``_DIAGONAL_RULES``."""
    array = check_vector(value, field, size)
    test, rule = _DIAGONAL_RULES[sign]
    require(bool(np.all(test(array))), field, f"{rule} (got {array.tolist()})")
    return array


def check_bounds(low: float, high: float, field: str) -> None:
    """A [min, max] pair with min <= max."""
    require(not (math.isnan(low) or math.isnan(high)), field, "bounds must not be NaN")
    require(low <= high, field, f"minimum ({low:g}) exceeds maximum ({high:g})")
