"""What every service process shares at run time: the latency tuning of a control service's
process, the CPUs' idle-exit request, and a rate-limited log for refusals of bus input."""
from __future__ import annotations

import gc
import math
import os
import struct
import sys
import threading
import time

# the GIL hand-off interval of a service process (Python's default 5 ms): the cycle thread waiting for
# the GIL held by another thread (diagnostics, deployment builder) waits at most this long
SWITCH_INTERVAL_S = 0.0002
CPU_LATENCY_DEVICE = "/dev/cpu_dma_latency"  # Linux's PM QoS interface for the CPUs' idle-exit latency


def tune_for_latency() -> None:
    """A control service's process: short GIL hand-offs, and everything allocated so far (modules,
    models, built deployments) moved out of the garbage collector's sight, so that full collections
    stay short. Called at start and after each deployment build."""
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    gc.freeze()


def _leave_realtime() -> None:
    """The calling thread under the normal scheduler: a background thread of a real-time service (a
    deployment build) inherits its SCHED_FIFO, and would then hold its CPU from the service's loop
    and from everything else on that CPU (config_api answering the POST) until it finishes."""
    if hasattr(os, "SCHED_OTHER") and os.sched_getscheduler(0) != os.SCHED_OTHER:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))  # Linux: 0 is this thread


def background_thread(target, name: str) -> threading.Thread:
    """``target`` started on a daemon thread that first leaves SCHED_FIFO (``_leave_realtime``): the
    work of a real-time service that is not its loop (a deployment build, a rebuild)."""
    def run() -> None:
        _leave_realtime()
        target()
    thread = threading.Thread(target=run, name=name, daemon=True)
    thread.start()
    return thread


def request_cpu_latency(limit_us: int) -> int | None:
    """A PM QoS request that no CPU of the machine enters an idle state whose exit takes longer than
    ``limit_us`` µs, held while the returned file descriptor is open (``os.close`` ends it; so does
    the process's end). None where the device is missing or not writable (not root)."""
    try:
        fd = os.open(CPU_LATENCY_DEVICE, os.O_WRONLY)
    except OSError:
        return None
    os.write(fd, struct.pack("=i", limit_us))
    return fd


def release_cpu_latency(latency_fd: int | None) -> bool:
    """End a ``request_cpu_latency`` (None: there is none); whether there was one."""
    if latency_fd is None:
        return False
    os.close(latency_fd)
    return True


class LimitedLog:
    """Logs each kind of refusal at most once per ``every_s`` (with how many were not logged):
    hostile input on the bus must not flood the log."""

    def __init__(self, write, every_s: float = 1.0):
        self._write, self._every = write, every_s
        self._lock = threading.Lock()
        self._last: dict[str, float] = {}
        self._quiet: dict[str, int] = {}

    def __call__(self, kind: str, message: str) -> None:
        now = time.monotonic()
        with self._lock:
            if now - self._last.get(kind, -math.inf) < self._every:
                self._quiet[kind] = self._quiet.get(kind, 0) + 1
                return
            self._last[kind], quiet = now, self._quiet.pop(kind, 0)
        self._write(message + (f" ({quiet} more not logged)" if quiet else ""))
