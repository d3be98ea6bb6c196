"""A plant's topology output: the chain it detects, published on ``mrrctl/<robot>/topology`` on start
and on every change, and answered to queries (late joiners: config_api follows it with
``services.bus.follow_latest``)."""
from __future__ import annotations

import threading
import time

import zenoh

from shared.wire.messages import Topology, encode


class TopologyPublisher:
    """One plant's detections: ``update(library, modules)`` publishes a new Topology (seq + 1, the
    detection time now) when the chain differs from the last one, and answers queries with the last."""

    def __init__(self, session: zenoh.Session, keys, source: str):
        self.key, self.source = keys.topology, source
        self._lock = threading.Lock()
        self._last: Topology | None = None
        self._payload: bytes | None = None
        self._pub = session.declare_publisher(self.key, reliability=zenoh.Reliability.RELIABLE)
        self._queryable = session.declare_queryable(self.key, self._answer)

    @property
    def last(self) -> Topology | None:
        with self._lock:
            return self._last

    def update(self, library: str, modules) -> Topology | None:
        """Publish the chain if it changed (InputError if it does not fit the bus schema); the new
        Topology, or None if it is the one published already."""
        modules = [str(m) for m in modules]
        with self._lock:
            last = self._last
            if last is not None and (last.library, last.modules) == (library, modules):
                return None
            msg = Topology(1 if last is None else last.seq + 1, time.time(), library, modules, self.source)
            self._payload = encode(msg)
            self._last = msg
            self._pub.put(self._payload)
        return msg

    def entities(self) -> tuple:
        """What to undeclare at close."""
        return self._queryable, self._pub

    def _answer(self, query: zenoh.Query) -> None:
        with self._lock:
            payload = self._payload
        if payload is not None:
            query.reply(self.key, payload)
