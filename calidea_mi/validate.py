"""Shared validators of public inputs: one place that turns bad values into one-line errors.

Every check raises ``ValueError`` (or ``TypeError``) naming the parameter, the value and what is
allowed; front ends pass their own names (``--bin-nm`` for the CLI, ``width_nm`` for the API).
"""
from __future__ import annotations

import math
import numbers

import numpy as np

__all__ = ["finite_number", "whole_number", "whole_text", "one_of", "ray_count", "boolean", "reworded", "MAX_RAYS",
           "MAX_SEED", "MAX_SPP"]

#: most source rays (or samples) one run may ask for: 2**36 = 6.9e10, about a week of a 2-core
#: machine at 1.2e5 rays/s. A larger job is several runs with different seeds.
MAX_RAYS = 2 ** 36


#: the largest seed of a measurement (Mitsuba's render seed is 32 bits; every engine takes it)
MAX_SEED = 2 ** 32 - 1

#: the most samples per pixel of one Mitsuba render (its samplers' unsigned 32-bit ``sample_count``)
MAX_SPP = 2 ** 32 - 1


def finite_number(name: str, value, minimum: float | None = None, maximum: float | None = None,
                  strict_min: bool = False, strict_max: bool = False) -> float:
    """``value`` as a float, refusing booleans, non-numbers, NaN, Inf and values out of range."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    value = float(value)
    if minimum is not None and (value < minimum or (strict_min and value == minimum)):
        raise ValueError(f"{name} must be {'>' if strict_min else '>='} {minimum:g}, got {value!r}")
    if maximum is not None and (value > maximum or (strict_max and value == maximum)):
        raise ValueError(f"{name} must be {'<' if strict_max else '<='} {maximum:g}, got {value!r}")
    return value


def whole_number(name: str, value, minimum: int | None = None, maximum: int | None = None) -> int:
    """``value`` as an int: an integer, or a float/str such as ``1e6`` that is exactly one."""
    if isinstance(value, str):
        try:
            value = float(value)
        except ValueError:
            raise ValueError(f"{name} must be a whole number such as 1e6, got {value!r}") from None
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value) \
            or float(value) != int(value):
        raise ValueError(f"{name} must be a whole number, got {value!r}")
    value = int(value)
    if minimum is not None and value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}")
    if maximum is not None and value > maximum:
        raise ValueError(f"{name} must be <= {whole_text(maximum)}, got {whole_text(value)}")
    return value


def whole_text(n: int) -> str:
    """A whole number as it reads best: every digit up to 1e12 (2^32 - 1 = 4294967295, not
    4.29497e+09 both for the limit and the value refused), then 6 significant digits."""
    return str(n) if abs(n) < 10 ** 12 else f"{n:.6g}"


def ray_count(name: str, value, minimum: int = 1, batches: int | None = None, batches_name: str = "batches") -> int:
    """Source rays (or samples) of one run: a whole number in ``[minimum, MAX_RAYS]`` (1e20
    rays would run for millennia; the error says so at once) and, split into ``batches`` (named
    ``batches_name``), a multiple of it: every batch traces as many rays (rays=65 in 2 batches
    measured 64, and a sweep of rays 64, 65 labelled two identical runs differently)."""
    n = whole_number(name, value, minimum)
    if n > MAX_RAYS:
        raise ValueError(f"{name} {n:.3g} is too many for one run: at most 2**36 = {MAX_RAYS:.3g} "
                         f"(run several with different seeds)")
    if batches is not None and n % batches:
        lo = n - n % batches
        near = " or ".join(whole_text(k) for k in (lo, lo + batches) if 0 < k <= MAX_RAYS)
        raise ValueError(f"{name} {whole_text(n)} is not a multiple of {batches_name} {whole_text(batches)}: every "
                         f"batch traces as many rays; give {near}")
    return n


def one_of(name: str, value, allowed) -> object:
    """``value`` if it is one of ``allowed``."""
    if value not in tuple(allowed):
        raise ValueError(f"{name} must be one of {', '.join(map(repr, allowed))}, got {value!r}")
    return value


def reworded(error: Exception, text: str) -> Exception:
    """``error``'s kind with the message ``text`` (naming the flag or parameter it came from),
    or a ValueError where that kind cannot be built from one message (a UnicodeDecodeError of
    a binary file given for a JSON one: its 5-argument constructor had turned the message into
    "function takes exactly 5 arguments")."""
    try:
        return type(error)(text)
    except TypeError:
        return ValueError(text)


def boolean(name: str, value) -> bool:
    """``value`` if it is True or False (a NumPy bool too), refusing anything else with a
    ``TypeError``: ``flat="no"`` or ``progress=1`` would otherwise be read by its truth."""
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    raise TypeError(f"{name} must be True or False, got {value!r}")


def number_array(name: str, value) -> np.ndarray:
    """``value`` (a number or an array of numbers) as a float64 array, or a TypeError naming
    ``name``: None (NumPy reads NaN), strings ("500") and booleans (True: 1) are not numbers."""
    numeric = isinstance(value, np.ndarray) and value.dtype.kind in "fiu"            # (the fast path)
    try:
        if not numeric and (value is None or any(isinstance(x, (bool, np.bool_, str, bytes)) or x is None
                                                 for x in np.ravel(np.asarray(value, dtype=object)))):
            raise ValueError
        return np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a number or an array of numbers, got {value!r}") from None

