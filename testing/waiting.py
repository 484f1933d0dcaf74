"""Polling for a condition that another thread or process makes true."""

from __future__ import annotations

import time
from collections.abc import Callable

__all__ = ["wait_for"]


def wait_for(pred: Callable[[], object], timeout_s: float, *, poll_s: float = 0.02) -> bool:
    """Call ``pred`` every ``poll_s`` seconds until it is true (True) or ``timeout_s`` seconds have
    passed (False); it is called once more when the time is up, so a condition met during the last
    sleep still counts."""
    deadline = time.monotonic() + timeout_s
    while True:
        if pred():
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(poll_s)
