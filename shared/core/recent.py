"""A small thread-safe least-recently-used store (models and designs a process keeps)."""
from __future__ import annotations

import threading
from collections import OrderedDict

RECENT = 16  # models and designs each process keeps for a deployment of the same inputs


class Recent:
    """At most ``size`` values by key, the least recently used dropped first; thread-safe."""

    def __init__(self, size: int = RECENT):
        self.size = size
        self._items: OrderedDict = OrderedDict()
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self._items)

    def get(self, key):
        """The value of ``key`` (now the most recently used), or None."""
        with self._lock:
            value = self._items.get(key)
            if value is not None:
                self._items.move_to_end(key)
            return value

    def put(self, key, value) -> None:
        with self._lock:
            self._items[key] = value
            self._items.move_to_end(key)
            while len(self._items) > self.size:
                self._items.popitem(last=False)

    def get_or_make(self, key, make):
        """The value of ``key``, made by ``make()`` and kept if there is none (made outside the lock)."""
        value = self.get(key)
        if value is None:
            value = make()
            self.put(key, value)
        return value

    def clear(self) -> None:
        with self._lock:
            self._items.clear()
