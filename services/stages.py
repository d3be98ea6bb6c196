"""Per-stage timings of a service's control cycle, opt-in: with env ``MRRCTL_STAGES=1`` a service
records each stage's duration into a preallocated ring (STAGE_WINDOW per stage) and answers queries
on ``mrrctl/<robot>/stages/<service>`` with a JSON summary (count, p50 and p99 in µs per stage),
computed when asked (no work in the loop beyond the stamps). Off, nothing is recorded or declared.

The ``wake`` stage spans a hop: the sender attaches its ``time.perf_counter()`` at the put (``stamp``)
and the receiver subtracts it once its thread holds the sample (``sent_at``). On Linux perf_counter is
CLOCK_MONOTONIC, one clock for every process of the machine, so the difference is the loopback hop
plus the receiving thread's wake-up.
"""
from __future__ import annotations

import json
import os
import struct
import time

import numpy as np
import zenoh

STAGES_ENV = "MRRCTL_STAGES"
STAGE_WINDOW = 8192  # the latest durations kept per stage
_STAMP = struct.Struct("<d")


def enabled() -> bool:
    return os.environ.get(STAGES_ENV, "") not in ("", "0")


def stamp() -> bytes:
    """The attachment of a put whose receiver times its ``wake`` stage: the sender's perf_counter."""
    return _STAMP.pack(time.perf_counter())


def sent_at(sample: zenoh.Sample) -> float | None:
    """The sender's stamp on ``sample``, or None if it carries none."""
    attachment = sample.attachment
    if attachment is None:
        return None
    data = attachment.to_bytes()
    return _STAMP.unpack(data)[0] if len(data) == _STAMP.size else None


class StageTimes:
    """Durations (s) of named stages, the latest STAGE_WINDOW of each, in one preallocated array."""

    def __init__(self, names: tuple[str, ...]):
        self.names = names
        self.index = {name: i for i, name in enumerate(names)}
        self._ring = np.zeros((len(names), STAGE_WINDOW))
        self._count = [0] * len(names)

    def record(self, name: str, seconds: float) -> None:
        i = self.index[name]
        self._ring[i, self._count[i] % STAGE_WINDOW] = seconds
        self._count[i] += 1

    def summary(self) -> dict:
        """{stage: {count, p50_us, p99_us}} over the durations kept."""
        out = {}
        for i, name in enumerate(self.names):
            n = min(self._count[i], STAGE_WINDOW)
            p50, p99 = np.percentile(self._ring[i, :n], (50, 99)) * 1e6 if n else (0.0, 0.0)
            out[name] = {"count": self._count[i], "p50_us": float(p50), "p99_us": float(p99)}
        return out


def serve(session: zenoh.Session, key: str, times: StageTimes):
    """Answer queries on ``key`` with the summary of ``times`` (JSON); the queryable, to undeclare."""
    return session.declare_queryable(key, lambda query: query.reply(key, json.dumps(times.summary()).encode()))


def fetch(session: zenoh.Session, key: str, timeout_s: float = 5.0) -> dict | None:
    """The summary a service answers on ``key`` (None if none answers)."""
    for reply in session.get(key, timeout=timeout_s):
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_bytes())
    return None
