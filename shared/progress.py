"""Progress reporting for long loops, fit for a terminal and for a log.

:func:`progress_bar` is the one way occdiff shows progress (training, datasets, benchmarks, evaluation,
the robot loop). On a terminal it is a tqdm bar. When the stream is not a terminal (CI, ``docker logs``,
a file, a pipe) a bar's carriage-return redraws would pile up into one endless line, so it writes one
plain newline-terminated line at most every ``every_s`` seconds instead, and one last line when it
closes::

    train: 1200/5000 step (24%), 4.1 step/s, 293 s elapsed, loss=0.0123

Both kinds take the subset of tqdm's interface occdiff uses: ``update``, ``set_postfix``,
``set_postfix_str``, ``set_description``, ``write``, ``close``, iteration and ``with``. Only the
standard library is imported; tqdm is imported only for a terminal, and its absence gives the plain
lines there too.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Iterable, Iterator
from types import TracebackType
from typing import IO, Any, Generic, Protocol, TypeVar

from occdiff.shared.errors import ConfigError

__all__ = ["DEFAULT_EVERY_S", "LineProgress", "ProgressBar", "is_terminal", "progress_bar"]

T = TypeVar("T")

#: seconds between two plain progress lines
DEFAULT_EVERY_S = 5.0


class ProgressBar(Protocol):
    """What occdiff calls on a progress bar (tqdm's names)."""

    def update(self, n: float = 1) -> Any: ...

    def set_postfix(self, ordered_dict: dict[str, Any] | None = None, refresh: bool = True,
                    **kwargs: Any) -> None: ...

    def set_postfix_str(self, s: str = "", refresh: bool = True) -> None: ...

    def set_description(self, desc: str | None = None, refresh: bool = True) -> None: ...

    def write(self, s: str) -> None: ...

    def close(self) -> None: ...

    def __iter__(self) -> Iterator[Any]: ...

    def __enter__(self) -> Any: ...

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> Any: ...


def is_terminal(stream: IO[str] | Any) -> bool:
    """Whether ``stream`` is an open terminal (False for files, pipes, closed or odd streams)."""
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError, OSError):
        return False


class LineProgress(Generic[T]):
    """Plain-line progress: at most one line per ``every_s`` seconds of ``clock``, and one on :meth:`close`.

    Lines are ``"{desc}: {n}/{total} {unit} ({pct}%), {rate} {unit}/s, {elapsed} s elapsed, {postfix}"``
    (without ``/total`` and the percentage when the total is unknown); the last one ends ``", done"``.
    Meant for one thread (the loop it reports on).
    """

    def __init__(self, iterable: Iterable[T] | None = None, *, total: float | None = None, desc: str = "",
                 unit: str = "it", initial: float = 0, disable: bool = False, file: IO[str] | None = None,
                 every_s: float = DEFAULT_EVERY_S, clock: Callable[[], float] = time.monotonic) -> None:
        if not every_s > 0:
            raise ConfigError(f"every_s must be > 0, got {every_s!r}", field="every_s")
        if total is None and iterable is not None:
            try:
                total = len(iterable)  # type: ignore[arg-type]
            except TypeError:
                total = None
        self.iterable = iterable
        self.total = total
        self.desc = desc
        self.unit = unit
        self.n = initial
        self.disable = disable
        self.every_s = float(every_s)
        self.lines = 0
        self._initial = initial
        self._file = file
        self._clock = clock
        self._start = clock()
        self._last = self._start
        self._postfix = ""
        self._closed = False

    # ------------------------------------------------------------------------------ tqdm's interface

    def update(self, n: float = 1) -> None:
        self.n += n
        if self.disable or self._closed:
            return
        now = self._clock()
        if now - self._last >= self.every_s:
            self._emit(now)

    def set_postfix(self, ordered_dict: dict[str, Any] | None = None, refresh: bool = True,
                    **kwargs: Any) -> None:
        items = {**(ordered_dict or {}), **kwargs}
        self._postfix = ", ".join(f"{k}={v}" for k, v in items.items())

    def set_postfix_str(self, s: str = "", refresh: bool = True) -> None:
        self._postfix = str(s)

    def set_description(self, desc: str | None = None, refresh: bool = True) -> None:
        self.desc = desc or ""

    def write(self, s: str) -> None:
        """A message of its own, on its own line (as ``tqdm.write``)."""
        if not self.disable:
            self._print(s)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if not self.disable:
            self._emit(self._clock(), done=True)

    def __iter__(self) -> Iterator[T]:
        if self.iterable is None:
            raise TypeError("this progress bar was made without an iterable")
        try:
            for item in self.iterable:
                yield item
                self.update(1)
        finally:
            self.close()

    def __enter__(self) -> LineProgress[T]:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    # ------------------------------------------------------------------------------ the line

    def format_line(self, now: float, *, done: bool = False) -> str:
        elapsed = max(0.0, now - self._start)
        n = _number(self.n)
        parts = [f"{n}/{_number(self.total)} {self.unit}" if self.total else f"{n} {self.unit}"]
        if self.total:
            parts[0] += f" ({100.0 * self.n / self.total:.0f}%)"
        if elapsed > 0:
            parts.append(f"{(self.n - self._initial) / elapsed:.3g} {self.unit}/s")
        parts.append(f"{elapsed:.0f} s elapsed")
        if self._postfix:
            parts.append(self._postfix)
        if done:
            parts.append("done")
        head = f"{self.desc}: " if self.desc else ""
        return head + ", ".join(parts)

    def _emit(self, now: float, *, done: bool = False) -> None:
        self._print(self.format_line(now, done=done))
        self._last = now
        self.lines += 1

    def _print(self, s: str) -> None:
        f = self._file if self._file is not None else sys.stderr
        # one line per message whatever it holds: a stray carriage return would redraw in a log
        f.write(s.replace("\r", " ").rstrip("\n") + "\n")
        f.flush()


def _number(x: float | None) -> str:
    if x is None:
        return "?"
    return str(int(x)) if float(x).is_integer() else f"{x:.3g}"


def progress_bar(iterable: Iterable[T] | None = None, *, total: float | None = None, desc: str = "",
                 unit: str = "it", initial: float = 0, leave: bool = True, disable: bool = False,
                 file: IO[str] | None = None, every_s: float = DEFAULT_EVERY_S,
                 **tqdm_options: Any) -> ProgressBar:
    """A progress bar over ``iterable`` (or updated by hand), on ``file`` (default ``sys.stderr``).

    A tqdm bar when ``file`` is a terminal and tqdm is installed, else a :class:`LineProgress`
    writing one line at most every ``every_s`` seconds. Either satisfies :class:`ProgressBar` (and
    iterates when given an iterable). ``leave`` and ``tqdm_options`` (e.g. ``dynamic_ncols=True``) apply
    to the tqdm bar only (a log keeps its last line).
    """
    stream = file if file is not None else sys.stderr
    if is_terminal(stream):
        try:
            from tqdm import tqdm
        except ImportError:
            pass
        else:
            bar: ProgressBar = tqdm(iterable, total=total, desc=desc, unit=unit, initial=initial, leave=leave,
                        disable=disable, file=file, **tqdm_options)
            return bar
    return LineProgress(iterable, total=total, desc=desc, unit=unit, initial=initial, disable=disable,
                        file=file, every_s=every_s)
