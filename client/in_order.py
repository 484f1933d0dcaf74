"""A prediction client seen through, whose results reach the robot loop in submission order.

PMM (Eq. 2) clamps after every sample, so the order of merges matters, and replies arrive in the network's
order, not the run's: a result waits here until every earlier request's is in. Subclasses see each result
as it is handed over (:meth:`InOrderClient.on_result`); everything else is the wrapped client's.
"""

from __future__ import annotations

from collections import deque
from typing import Any

__all__ = ["InOrderClient"]


class InOrderClient:
    """Wraps a :class:`~occdiff.client.transports.client.PredictionClient` (or anything with ``submit`` and
    ``poll``); ``submitted`` counts the requests it sent."""

    def __init__(self, inner: Any) -> None:
        self._inner = inner
        self._order: deque[str] = deque()
        self._arrived: dict[str, Any] = {}
        self.submitted = 0

    def submit(self, request: Any, **kwargs: Any) -> Any:
        out = self._inner.submit(request, **kwargs)  # a request refused at send time never comes back
        self._order.append(request.request_id)
        self.submitted += 1
        return out

    def poll(self, max_results: int | None = None) -> list[Any]:
        for r in self._inner.poll():
            self._arrived[r.request_id] = r
        out: list[Any] = []
        while self._order and self._order[0] in self._arrived and (max_results is None or len(out) < max_results):
            r = self._arrived.pop(self._order.popleft())
            self.on_result(r)
            out.append(r)
        return out

    def on_result(self, result: Any) -> None:
        """Called with each result as it is handed to the caller, in submission order."""

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)
