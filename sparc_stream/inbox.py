"""A hand-over queue bounded in bytes, between Zenoh's callback threads and a daemon's own.

Counting messages does not bound memory when one message may be 32 MB: 256 of
them are 8 GB. This inbox holds at most ``max_bytes`` of messages; one that
does not fit is dropped (``drop="newest"``: what a decoder that is behind
should skip) or makes room by evicting the oldest (``drop="oldest"``: what a
robot waiting for the newest action chunk wants). The caller counts the drops.
"""

from __future__ import annotations

import collections
import dataclasses
import threading
from typing import Any

import numpy as np

DROPS = ("newest", "oldest")
_SCALAR_BYTES = 8


def approx_bytes(msg: Any) -> int:
    """What a decoded wire message holds in memory: its arrays, bytes and strings."""
    if isinstance(msg, np.ndarray):
        return msg.nbytes
    if isinstance(msg, (bytes, bytearray, memoryview, str)):
        return len(msg)
    if isinstance(msg, dict):
        return sum(approx_bytes(k) + approx_bytes(v) for k, v in msg.items())
    if isinstance(msg, (tuple, list)):
        return sum(approx_bytes(v) for v in msg)
    if dataclasses.is_dataclass(msg):
        return sum(approx_bytes(getattr(msg, f.name)) for f in dataclasses.fields(msg))
    return _SCALAR_BYTES


class ByteInbox:
    def __init__(self, max_bytes: int, drop: str = "newest") -> None:
        if max_bytes < 1:
            raise ValueError(f"max_bytes={max_bytes} must be at least 1")
        if drop not in DROPS:
            raise ValueError(f"drop={drop!r} is not one of {DROPS}")
        self.max_bytes, self.drop = max_bytes, drop
        self._items: collections.deque[tuple[Any, int]] = collections.deque()
        self._bytes = 0
        self._cond = threading.Condition()

    def put(self, item: Any, nbytes: int) -> int:
        """Queue ``item`` of ``nbytes``; return how many items were dropped to keep the bound."""
        nbytes = max(1, int(nbytes))
        if nbytes > self.max_bytes:
            return 1  # alone over the bound: never queued
        dropped = 0
        with self._cond:
            while self._bytes + nbytes > self.max_bytes:
                if self.drop == "newest":
                    return 1
                self._bytes -= self._items.popleft()[1]
                dropped += 1
            self._items.append((item, nbytes))
            self._bytes += nbytes
            self._cond.notify()
        return dropped

    def get(self, timeout: float) -> Any:
        """The oldest item, or None after ``timeout`` seconds with nothing queued."""
        with self._cond:
            if not self._cond.wait_for(lambda: self._items, max(0.0, timeout)):
                return None
            item, nbytes = self._items.popleft()
            self._bytes -= nbytes
            return item

    def get_all(self) -> list[Any]:
        """Everything queued, oldest first, without waiting."""
        with self._cond:
            items = [item for item, _ in self._items]
            self._items.clear()
            self._bytes = 0
            return items

    def nbytes(self) -> int:
        with self._cond:
            return self._bytes

    def empty(self) -> bool:
        with self._cond:
            return not self._items
