"""The machine's own stalls: in a process of its own, one thread per CPU sleeps 5 ms at a time and
records every wake-up that comes more than a threshold late (few wake-ups: it hardly loads the
services it runs beside). Run above the services' SCHED_FIFO priority where permitted, it is
delayed only by what no service can avoid either: the kernel, and on a virtual machine the host not
running the VM (seen here: 30-60 ms gaps on an idle 2-core VM, on both CPUs at once).

``python -m bench.stalls THRESHOLD_MS RT_PRIORITY`` runs until its standard input closes, then prints
the stalls as JSON; ``StallProbe`` runs it beside a benchmark."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

from services.compose import set_realtime

ROOT = Path(__file__).resolve().parents[1]
SLEEP_S = 0.005


def _watch(cpu: int, rt_priority: int, threshold_s: float, stop: threading.Event, stalls: list) -> None:
    if cpu >= 0:
        os.sched_setaffinity(0, {cpu})  # this thread only
    if rt_priority:
        set_realtime(0, rt_priority)
    last, worst = time.monotonic(), 0.0
    while not stop.is_set():
        time.sleep(SLEEP_S)
        now = time.monotonic()
        gap = now - last - SLEEP_S
        if gap > threshold_s:
            stalls.append((now, gap, cpu))
        worst = max(worst, gap)
        last = now
    stalls.append((None, worst, cpu))  # the worst gap of this CPU, stalls or not


def main(threshold_ms: str, rt_priority: str) -> int:
    stop, stalls = threading.Event(), []
    cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else [-1]
    threads = [threading.Thread(target=_watch, args=(cpu, int(rt_priority), float(threshold_ms) / 1e3, stop, stalls))
               for cpu in cpus]
    for thread in threads:
        thread.start()
    sys.stdin.read()  # until the bench closes it (or dies)
    stop.set()
    for thread in threads:
        thread.join()
    print(json.dumps(stalls))
    return 0


class StallProbe:
    """``bench.stalls`` beside a benchmark, one priority above the services' (0: the normal scheduler)."""

    def __init__(self, rt_priority: int, threshold_s: float = 0.01):
        self.threshold_s = threshold_s
        self.stalls: list[tuple[float, float, int]] = []  # (monotonic end time, gap s, CPU)
        self.worst_s = 0.0
        priority = min(rt_priority + 1, 99) if rt_priority else 0
        self._process = subprocess.Popen([sys.executable, "-m", "bench.stalls", str(threshold_s * 1e3), str(priority)],
                                         cwd=ROOT, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)

    @property
    def pid(self) -> int:
        return self._process.pid

    def stop(self) -> None:
        """End the probe and read what it saw (once; later calls do nothing)."""
        if self._process.returncode is not None:
            return
        out, _ = self._process.communicate(timeout=30)
        for end, gap, cpu in json.loads(out):
            if end is None:
                self.worst_s = max(self.worst_s, gap)
            else:
                self.stalls.append((end, gap, cpu))

    def stalled_before(self, t: float, window_s: float, at_least_s: float) -> bool:
        """Whether a stall of ``at_least_s`` or more ended within ``window_s`` before monotonic time ``t``."""
        return any(t - window_s <= end <= t and gap >= at_least_s for end, gap, _ in self.stalls)

    def worst_within(self, t0: float, t1: float) -> float:
        """The longest stall (s) recorded that overlaps the monotonic interval [t0, t1]; 0 if none."""
        return max((gap for end, gap, _ in self.stalls if end >= t0 and end - gap <= t1), default=0.0)

    def lost_within(self, t0: float, t1: float) -> float:
        """The time (s) one CPU lost to stalls overlapping the monotonic interval [t0, t1], the most of
        any CPU: what a thread that did not move between CPUs may have been held up by in all."""
        lost: dict[int, float] = {}
        for end, gap, cpu in self.stalls:
            if end >= t0 and end - gap <= t1:
                lost[cpu] = lost.get(cpu, 0.0) + gap
        return max(lost.values(), default=0.0)

    def summary(self, limit_s: float) -> dict:
        """The stalls seen, and how many reached ``limit_s`` (e.g. a watchdog's time)."""
        gaps = [gap for _, gap, _ in self.stalls]
        return {"what": "wake-ups of a 5 ms sleep later than threshold_ms, one probe thread per CPU in a "
                        "process of its own (SCHED_FIFO above the services where permitted)",
                "threshold_ms": self.threshold_s * 1e3, "count": len(gaps), "worst_ms": self.worst_s * 1e3,
                "limit_ms": limit_s * 1e3, "over_limit": sum(1 for g in gaps if g >= limit_s)}


if __name__ == "__main__":
    sys.exit(main(*sys.argv[1:]))
