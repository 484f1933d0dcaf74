"""The settings-field rules of occdiff.client.checks, read by check_fields."""

from __future__ import annotations

from dataclasses import dataclass

import pytest

from occdiff.client.checks import check_fields, finite, instance_of, integer, number_in, one_of, positive
from occdiff.shared.errors import ConfigError


@dataclass(frozen=True)
class _Inner:
    pass


@dataclass(frozen=True)
class _Settings:
    length: float = positive(1.0)
    count: int = positive(2, integer=True, allow_zero=True)
    share: float = number_in(0.5, 0, 1, high_open=True)
    height: float | None = number_in(None, 0.1, 2.5, unit=" m", optional=True)
    weight: float = finite(-3.0)
    seed: int = integer(0)
    mode: str = one_of("a", ("a", "b"))
    inner: _Inner = instance_of(_Inner, default_factory=_Inner)
    free: object = None

    def __post_init__(self) -> None:
        check_fields(self)


def test_defaults_and_good_values_pass():
    s = _Settings()
    assert (s.length, s.count, s.share, s.height, s.mode) == (1.0, 2, 0.5, None, "a")
    assert _Settings.length == 1.0  # the class attribute is still the default
    _Settings(length=0.1, count=0, share=0.0, height=2.5, weight=0, seed=-4, mode="b", inner=_Inner(), free="x")


@pytest.mark.parametrize(("kw", "words"), [
    ({"length": 0}, "length must be a positive number, got 0"),
    ({"length": True}, "length must be a positive number"),
    ({"length": float("inf")}, "length must be a positive number"),
    ({"count": -1}, "count must be a non-negative integer"),
    ({"count": 1.0}, "count must be a non-negative integer"),
    ({"share": 1}, r"share must lie in \[0, 1\), got 1"),
    ({"height": 3.0}, r"height must lie in \[0.1, 2.5\] m \(or be None\), got 3.0"),
    ({"weight": float("nan")}, "weight must be a finite number"),
    ({"seed": False}, "seed must be an int"),
    ({"mode": "c"}, "mode must be one of 'a', 'b', got 'c'"),
    ({"inner": {}}, "inner must be a _Inner"),
])
def test_bad_values_name_their_field(kw, words):
    with pytest.raises(ConfigError, match=words) as exc:
        _Settings(**kw)
    assert exc.value.field == next(iter(kw))
