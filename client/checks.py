"""Checks of the client's settings values (frontier search, the online loop, exploration), each raising
:class:`~occdiff.shared.errors.ConfigError` with the field's name."""

from __future__ import annotations

import math
from typing import Any

from occdiff.shared.errors import ConfigError

__all__ = ["check_positive"]


def check_positive(name: str, value: Any, *, integer: bool = False, allow_zero: bool = False) -> None:
    """``value`` must be a finite number (an int if ``integer``; not a bool) above 0, or at least 0 if
    ``allow_zero``."""
    ok = isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
    ok = ok and (value >= 0 if allow_zero else value > 0)
    if integer:
        ok = ok and isinstance(value, int)
    if not ok:
        kind = "integer" if integer else "number"
        raise ConfigError(f"{name} must be a {'non-negative' if allow_zero else 'positive'} {kind}, got {value!r}",
                          field=name)
