"""Helpers of the bus tests: wait for a condition, collect what arrives on a key."""
from __future__ import annotations

import threading
import time
from typing import Callable

import httpx
import zenoh

from shared.core.errors import InputError
from shared.wire.messages import decode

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


def wait_http(url: str, what: str = "the HTTP server", timeout_s: float = TIMEOUT_S) -> None:
    """Until GET ``url`` answers (a server's liveliness on the bus comes before it listens)."""
    def answers() -> bool:
        try:
            return httpx.get(url, timeout=1.0).is_success
        except httpx.HTTPError:
            return False
    wait_for(answers, what, timeout_s)



class Collector:
    """Every sample on ``key``, converted by ``convert(bytes)``, with its arrival time (perf_counter),
    in arrival order; a sample ``convert`` refuses (InputError) is kept in ``errors`` instead."""

    def __init__(self, session: zenoh.Session, key: str, convert: Callable[[bytes], object]):
        self.errors: list[str] = []
        self._convert, self._lock, self._timed = convert, threading.Lock(), []
        self.sub = session.declare_subscriber(key, self._received)

    def _received(self, sample: zenoh.Sample) -> None:
        t = time.perf_counter()
        try:
            item = self._convert(sample.payload.to_bytes())
        except InputError as e:
            self.errors.append(str(e))
            return
        with self._lock:
            self._timed.append((t, item))

    def timed(self) -> list:
        """(arrival time, item) pairs."""
        with self._lock:
            return list(self._timed)

    @property
    def items(self) -> list:
        return [item for _, item in self.timed()]

    def last(self, predicate=lambda m: True):
        return next((m for m in reversed(self.items) if predicate(m)), None)

    def close(self) -> None:
        self.sub.undeclare()


def first(collector: Collector, predicate, timeout_s: float, start: int = 0):
    """The first item of ``collector`` from index ``start`` on that satisfies ``predicate`` (waited for)."""
    return wait_for(lambda: next((m for m in collector.items[start:] if predicate(m)), None), timeout_s=timeout_s)


RECORDERS: list["Recorder"] = []  # every Recorder made (a test module may check their errors after each test)


class Recorder(Collector):
    """Every message of class ``cls`` on a key, decoded (see Collector)."""

    def __init__(self, session: zenoh.Session, key: str, cls):
        super().__init__(session, key, lambda data: decode(data, cls))
        RECORDERS.append(self)
