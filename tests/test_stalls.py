"""bench/stalls.py: the probe of the machine's own stalls, with a stall made on purpose (SIGSTOP)."""
from __future__ import annotations

import os
import signal
import time

from bench.stalls import StallProbe


def test_a_stopped_probe_records_the_stall_and_when_it_ended():
    probe = StallProbe(rt_priority=0, threshold_s=0.05)
    time.sleep(1.0)  # its threads are running
    os.kill(probe.pid, signal.SIGSTOP)
    time.sleep(0.3)
    os.kill(probe.pid, signal.SIGCONT)
    resumed = time.monotonic()
    time.sleep(0.2)
    probe.stop()
    assert probe.stalls, "no stall recorded"
    assert all(gap > 0.05 for _, gap, _ in probe.stalls)
    longest = max(probe.stalls, key=lambda s: s[1])
    assert 0.25 < longest[1] < 1.0 and abs(longest[0] - resumed) < 0.1  # one monotonic clock for both processes
    assert probe.stalled_before(resumed + 0.05, 0.5, 0.25) and not probe.stalled_before(resumed - 0.5, 0.1, 0.25)
    summary = probe.summary(0.2)
    assert summary["over_limit"] >= 1 and summary["worst_ms"] >= 250 and summary["count"] == len(probe.stalls)
