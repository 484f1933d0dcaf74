"""Checks of the client's settings values (frontier search, the online loop, exploration), each raising
:class:`~occdiff.shared.errors.ConfigError` with the field's name.

A settings dataclass states each field's rule where it declares the field, and its ``__post_init__``
calls :func:`check_fields` once (then checks what spans several fields)::

    @dataclass(frozen=True)
    class Settings:
        range_m: float = positive(5.0)
        vfov_deg: float = number_in(33.2, 0, 180, high_open=True)
        pacing: str = one_of("unpaced", ("unpaced", "realtime"))

        def __post_init__(self) -> None:
            check_fields(self)
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import MISSING, field, fields
from typing import Any

from occdiff.shared.errors import ConfigError

__all__ = ["check_fields", "check_positive", "finite", "instance_of", "integer", "number_in", "one_of", "positive",
           "setting"]

#: ``check(name, value)``: raises :class:`ConfigError` when ``value`` is not allowed for field ``name``
Check = Callable[[str, Any], None]

_CHECK = "occdiff.client.checks"


def check_positive(name: str, value: Any, *, integer: bool = False, allow_zero: bool = False) -> None:
    """``value`` must be a finite number (an int if ``integer``; not a bool) above 0, or at least 0 if
    ``allow_zero``."""
    ok = _is_number(value) and math.isfinite(value)
    ok = ok and (value >= 0 if allow_zero else value > 0)
    if integer:
        ok = ok and isinstance(value, int)
    if not ok:
        kind = "integer" if integer else "number"
        raise ConfigError(f"{name} must be a {'non-negative' if allow_zero else 'positive'} {kind}, got {value!r}",
                          field=name)


def check_fields(obj: Any) -> None:
    """Check every field of the dataclass instance ``obj`` declared with a rule (:func:`setting` and the
    helpers below), in declaration order."""
    for f in fields(obj):
        check = f.metadata.get(_CHECK)
        if check is not None:
            check(f.name, getattr(obj, f.name))


def setting(default: Any = MISSING, *, check: Check, optional: bool = False,
            default_factory: Callable[[], Any] | Any = MISSING) -> Any:
    """A dataclass field whose value :func:`check_fields` passes to ``check(name, value)``; with
    ``optional``, None is allowed too."""
    rule = _or_none(check) if optional else check
    return field(default=default, default_factory=default_factory, metadata={_CHECK: rule})


def positive(default: Any, *, integer: bool = False, allow_zero: bool = False, optional: bool = False) -> Any:
    """A field checked by :func:`check_positive`."""
    def check(name: str, value: Any) -> None:
        check_positive(name, value, integer=integer, allow_zero=allow_zero)

    return setting(default, check=check, optional=optional)


def number_in(default: Any, low: float, high: float, *, low_open: bool = False, high_open: bool = False,
              integer: bool = False, unit: str = "", optional: bool = False) -> Any:
    """A field that must be a number (an int if ``integer``; not a bool) in ``[low, high]``, either end
    open if asked; ``unit`` (e.g. ``" m"``) follows the interval in the message."""
    what = "be an integer" if integer else "lie"
    interval = f"{'(' if low_open else '['}{low}, {high}{')' if high_open else ']'}{unit}"
    or_none = " (or be None)" if optional else ""

    def check(name: str, value: Any) -> None:
        ok = _is_number(value) and (low < value if low_open else low <= value)
        ok = ok and (value < high if high_open else value <= high)
        if integer:
            ok = ok and isinstance(value, int)
        if not ok:
            raise ConfigError(f"{name} must {what} in {interval}{or_none}, got {value!r}", field=name)

    return setting(default, check=check, optional=optional)


def integer(default: Any) -> Any:
    """A field that must be an int (not a bool)."""
    def check(name: str, value: Any) -> None:
        if not (isinstance(value, int) and not isinstance(value, bool)):
            raise ConfigError(f"{name} must be an int, got {value!r}", field=name)

    return setting(default, check=check)


def finite(default: Any) -> Any:
    """A field that must be a finite number (not a bool)."""
    def check(name: str, value: Any) -> None:
        if not (_is_number(value) and math.isfinite(value)):
            raise ConfigError(f"{name} must be a finite number, got {value!r}", field=name)

    return setting(default, check=check)


def one_of(default: Any, choices: Sequence[Any], *, optional: bool = False) -> Any:
    """A field whose value must be one of ``choices``."""
    words = ", ".join(repr(c) for c in choices) + (" (or None)" if optional else "")

    def check(name: str, value: Any) -> None:
        if value not in choices:
            raise ConfigError(f"{name} must be one of {words}, got {value!r}", field=name)

    return setting(default, check=check, optional=optional)


def instance_of(cls: type, *, default: Any = MISSING, default_factory: Callable[[], Any] | Any = MISSING) -> Any:
    """A field that must hold a ``cls``."""
    def check(name: str, value: Any) -> None:
        if not isinstance(value, cls):
            raise ConfigError(f"{name} must be a {cls.__name__}", field=name)

    return setting(default, check=check, default_factory=default_factory)


def _or_none(check: Check) -> Check:
    def check_unless_none(name: str, value: Any) -> None:
        if value is not None:
            check(name, value)

    return check_unless_none


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)
