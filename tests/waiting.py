"""Helpers of the bus tests: wait for a condition, collect what arrives on a key."""
from __future__ import annotations

import threading
import time
from typing import Callable

import zenoh

from shared.errors import InputError
from shared.messages import decode

TIMEOUT_S = 40.0  # upper bound for a wait (a hung stack fails instead of hanging)


def wait_for(condition: Callable[[], object], what: str = "the condition", timeout_s: float = TIMEOUT_S,
             poll_s: float = 0.01):
    """The first truthy value of ``condition()`` within ``timeout_s``; AssertionError naming ``what`` if none."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(poll_s)


RECORDERS: list["Recorder"] = []  # every Recorder made (a test module may check their errors after each test)


class Recorder:
    """Every message of class ``cls`` on a key, decoded, with its arrival time (perf_counter), in
    arrival order; what does not decode is kept in ``errors``."""

    def __init__(self, session: zenoh.Session, key: str, cls):
        self.errors: list[str] = []
        self._cls, self._lock, self._items = cls, threading.Lock(), []
        self.sub = session.declare_subscriber(key, self._on)
        RECORDERS.append(self)

    def _on(self, sample: zenoh.Sample) -> None:
        t = time.perf_counter()
        try:
            msg = decode(sample.payload.to_bytes(), self._cls)
        except InputError as e:
            self.errors.append(str(e))
            return
        with self._lock:
            self._items.append((t, msg))

    def timed(self) -> list:
        """(arrival time, message) pairs."""
        with self._lock:
            return list(self._items)

    def snapshot(self) -> list:
        return [msg for _, msg in self.timed()]

    def last(self, predicate=lambda m: True):
        return next((m for m in reversed(self.snapshot()) if predicate(m)), None)


class Collector:
    """Every sample on ``key``, converted by ``convert(bytes)``, in arrival order."""

    def __init__(self, session: zenoh.Session, key: str, convert: Callable[[bytes], object]):
        self._lock = threading.Lock()
        self._items: list = []
        self._convert = convert
        self._sub = session.declare_subscriber(key, self._received)

    def _received(self, sample: zenoh.Sample) -> None:
        item = self._convert(sample.payload.to_bytes())
        with self._lock:
            self._items.append(item)

    @property
    def items(self) -> list:
        with self._lock:
            return list(self._items)

    def close(self) -> None:
        self._sub.undeclare()
