"""bench/stalls.py: the probe of the machine's own stalls, with a stall made on purpose (SIGSTOP)."""
from __future__ import annotations

import os
import signal
import time

from bench.stalls import StallProbe
from waiting import wait_for


def _looping(pid: int, sleeps: int = 5) -> int:
    """The probe's threads but its main one that have slept (a voluntary context switch each) at
    least ``sleeps`` times."""
    looping = 0
    for task in (t for t in os.listdir(f"/proc/{pid}/task") if int(t) != pid):
        with open(f"/proc/{pid}/task/{task}/status") as f:
            switches = next(int(line.split()[1]) for line in f if line.startswith("voluntary_ctxt_switches:"))
        looping += switches >= sleeps
    return looping


def test_a_stopped_probe_records_the_stall_and_when_it_ended():
    probe = StallProbe(rt_priority=0, threshold_s=0.05)
    watchers = len(os.sched_getaffinity(0))  # one per CPU, beside the main thread
    # its watchers (one per CPU) in their 5 ms sleep loops
    wait_for(lambda: _looping(probe.pid) >= watchers, "the probe's watchers looping")
    os.kill(probe.pid, signal.SIGSTOP)
    time.sleep(0.3)  # on purpose: the stall
    os.kill(probe.pid, signal.SIGCONT)
    resumed = time.monotonic()
    probe.stop()  # a watcher's first wake-up after SIGCONT records the stall before it sees the stop
    assert probe.stalls, "no stall recorded"
    assert all(gap > 0.05 for _, gap, _ in probe.stalls)
    longest = max(probe.stalls, key=lambda s: s[1])
    assert 0.25 < longest[1] < 1.0 and abs(longest[0] - resumed) < 0.1  # one monotonic clock for both processes
    assert probe.stalled_before(resumed + 0.05, 0.5, 0.25) and not probe.stalled_before(resumed - 0.5, 0.1, 0.25)
    assert probe.worst_within(resumed - 0.2, resumed - 0.1) >= 0.25  # a window inside the stall
    assert probe.worst_within(0.0, 1.0) == 0.0  # long before the probe ran
    summary = probe.summary(0.2)
    assert summary["over_limit"] >= 1 and summary["worst_ms"] >= 250 and summary["count"] == len(probe.stalls)
