"""The overlay's value checks: numbers within bounds, mappings with known keys, lists, bus lists with ranges.

Each check names the overlay (``where``) and the key at fault in a one-line ``GridConfigError``."""

from __future__ import annotations

import math
import numbers
import re
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from gridrl.errors import InputError
from gridrl.grid.matpower import _one_line


class GridConfigError(InputError):
    """An overlay or case that is inconsistent; the one-line message starts with the file (or
    ``overlay of <name>`` for a mapping) and names the key or item at fault."""

    def __init__(self, message: str):
        super().__init__(_one_line(message))


def short_repr(value: Any, limit: int = 80) -> str:
    """``repr(value)``, cut to ``limit`` characters for a message."""
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def as_number(
    where: str,
    key: str,
    value: Any,
    *,
    integer: bool = False,
    low: float | None = None,
    high: float | None = None,
    low_open: bool = False,
    high_open: bool = False,
) -> Any:
    """``value`` as a finite float (an int when ``integer``) within the bounds, else a GridConfigError
    naming ``where`` and ``key``. Numbers and numeric strings ("1e3") pass; booleans, None, lists do not."""
    num: float | None = None
    if isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_)):
        num = float(value)
    elif isinstance(value, str):
        try:
            num = float(value.strip())
        except ValueError:
            num = None
    ok = num is not None and math.isfinite(num) and (not integer or num == round(num))
    if ok and low is not None:
        ok = num > low if low_open else num >= low
    if ok and high is not None:
        ok = num < high if high_open else num <= high
    if not ok:
        kind = "an integer" if integer else "a number"
        if low is not None and high is not None:
            bounds = f" in {'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"
        elif low is not None:
            bounds = f" {'>' if low_open else '>='} {low:g}"
        elif high is not None:
            bounds = f" {'<' if high_open else '<='} {high:g}"
        else:
            bounds = ""
        raise GridConfigError(f"{where}: {key}: expected {kind}{bounds}, got {short_repr(value)}")
    return int(round(num)) if integer else num


def as_mapping(where: str, key: str, value: Any, allowed: set[str] | None = None) -> dict:
    """A mapping (None: empty) with only ``allowed`` keys."""
    if value is None:
        return {}
    if not isinstance(value, Mapping):
        raise GridConfigError(f"{where}: {key}: expected a mapping, got {short_repr(value)}")
    if allowed is not None:
        unknown = set(value) - allowed
        if unknown:
            raise GridConfigError(
                f"{where}: {key}: unknown key(s) {sorted(map(str, unknown))}; allowed: {sorted(allowed)}"
            )
    return dict(value)


def is_list(value: Any) -> bool:
    """A list, tuple, array or other sequence (an OmegaConf ListConfig), not a string."""
    return isinstance(value, (Sequence, np.ndarray)) and not isinstance(value, (str, bytes))


def as_list(where: str, key: str, value: Any) -> list:
    """A list (None: empty)."""
    if value is None:
        return []
    if is_list(value):
        return list(value)
    raise GridConfigError(f"{where}: {key}: expected a list, got {short_repr(value)}")


_RANGE = re.compile(r"^\s*(\d+)\s*-\s*(\d+)\s*$")


def expand_bus_list(where: str, item: str, spec) -> list[int]:
    """Bus numbers from a list of numbers and 'a-b' ranges (inclusive)."""
    if isinstance(spec, (numbers.Real, str)) and not isinstance(spec, bool):
        spec = [spec]
    out: list[int] = []
    for entry in as_list(where, item, spec):
        if isinstance(entry, str):
            m = _RANGE.match(entry)
            if m:
                a, b = int(m.group(1)), int(m.group(2))
                if a > b:
                    raise GridConfigError(f"{where}: {item}: range {entry!r} is empty (write it low-high)")
                out.extend(range(a, b + 1))
                continue
            if not entry.strip().isdigit():
                raise GridConfigError(f"{where}: {item}: {entry!r} is neither a bus number nor a range 'a-b'")
        out.append(as_number(where, item, entry, integer=True))
    return out
