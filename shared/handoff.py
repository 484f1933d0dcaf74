"""The bounded queue a Zenoh callback hands its sample to.

Zenoh runs subscriber, queryable and liveliness callbacks on the session's own threads: a callback that
does work, or waits, stalls every other message of the session. So each occdiff callback only
:meth:`HandoffQueue.put` s what it got and returns; a thread of occdiff's own takes it from there.

``put`` never blocks. When the consumer falls behind and the queue is full, the *oldest* item is
dropped to make room (the newest is the one still worth answering) and counted in
:attr:`HandoffQueue.dropped`; ``on_drop`` hears each drop (e.g. to count it in ``/metrics``).
"""

from __future__ import annotations

import threading
from collections import deque
from collections.abc import Callable
from typing import Generic, TypeVar

from occdiff.shared.errors import ConfigError

__all__ = ["HandoffClosed", "HandoffQueue"]

T = TypeVar("T")


class HandoffClosed(Exception):
    """:meth:`HandoffQueue.get` on a closed queue that holds nothing more."""


class HandoffQueue(Generic[T]):
    """A bounded FIFO whose ``put`` never blocks and drops the oldest item when full.

    Args:
        maxsize: most items held (>= 1).
        name: what it holds, for messages and metrics labels (e.g. ``"requests"``).
        on_drop: called with each dropped item, under the queue's lock (keep it short: a counter).
        wake: an event set on every ``put``, for a consumer that watches several queues.
    """

    def __init__(self, maxsize: int, *, name: str = "", on_drop: Callable[[T], None] | None = None,
                 wake: threading.Event | None = None) -> None:
        if not isinstance(maxsize, int) or isinstance(maxsize, bool) or maxsize < 1:
            raise ConfigError(f"maxsize must be an int >= 1, got {maxsize!r}", field="maxsize")
        self.maxsize = maxsize
        self.name = name
        self.dropped = 0
        self.received = 0
        self._items: deque[T] = deque()
        self._cond = threading.Condition(threading.Lock())
        self._on_drop = on_drop
        self._wake = wake
        self._closed = False

    def __len__(self) -> int:
        with self._cond:
            return len(self._items)

    def __repr__(self) -> str:
        return f"HandoffQueue({self.name!r}, {len(self)}/{self.maxsize}, dropped={self.dropped})"

    @property
    def closed(self) -> bool:
        return self._closed

    def put(self, item: T) -> bool:
        """Append ``item`` at once; False when the queue was full and its oldest item was dropped (or
        when the queue is closed and ``item`` itself is discarded)."""
        with self._cond:
            if self._closed:
                return False
            self.received += 1
            kept = True
            if len(self._items) >= self.maxsize:
                old = self._items.popleft()
                self.dropped += 1
                kept = False
                if self._on_drop is not None:
                    self._on_drop(old)
            self._items.append(item)
            self._cond.notify()
        if self._wake is not None:
            self._wake.set()
        return kept

    def get(self, timeout: float | None = None) -> T:
        """The oldest item, waiting up to ``timeout`` seconds (None: for ever). Raises :class:`TimeoutError`
        when none came in time and :class:`HandoffClosed` once the queue is closed and empty."""
        with self._cond:
            if not self._cond.wait_for(lambda: self._items or self._closed, timeout):
                raise TimeoutError(f"nothing in the {self.name or 'hand-off'} queue within {timeout} s")
            if self._items:
                return self._items.popleft()
            raise HandoffClosed(f"the {self.name or 'hand-off'} queue is closed")

    def drain(self, max_items: int | None = None) -> list[T]:
        """What is queued now (at most ``max_items``), oldest first, without waiting."""
        with self._cond:
            if max_items is None or max_items >= len(self._items):
                items = list(self._items)
                self._items.clear()
            else:
                items = [self._items.popleft() for _ in range(max(0, max_items))]
            return items

    def close(self) -> None:
        """Take no more items; :meth:`get` returns what is left, then raises :class:`HandoffClosed`."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        if self._wake is not None:
            self._wake.set()
