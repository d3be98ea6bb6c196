"""bench/loop.py end to end for a few seconds: every key of its report (not the targets: timings
belong to the benchmark, and this machine is shared)."""
from __future__ import annotations

import time
from types import SimpleNamespace

import pytest

from bench.loop import TARGETS, paced_timings, run
from services.cycle_host import CONTROLLER_STAGES
from services.plant_adapter import PLANT_STAGES


def test_paced_timing_finishes_and_counts_the_cycles_that_overran_their_period():
    period, slow = 0.002, {3, 7, 8}
    calls = []

    def work() -> float:
        calls.append(len(calls))
        if calls[-1] in slow:  # a cycle three periods long
            time.sleep(3 * period)
        return 1e-6 * calls[-1]
    took, missed = paced_timings(work, 12, period)
    assert len(calls) == 12 and took[5] == pytest.approx(5e-6)
    assert len(slow) <= missed <= 12  # each overrun counted (a stall of this machine may add some)
    assert paced_timings(work, 3, 0.0)[1] == 0  # back to back: nothing to overrun


@pytest.mark.slow
def test_loop_bench_reports_every_key():
    result = run(SimpleNamespace(duration=1.0, colocated_s=1.0, cycles=200, lockstep_s=1.0, pingpong_s=0.5,
                                 redeploys=1, floor_s=1.0))
    for section in ("realtime", "colocated"):
        r = result[section]
        assert r["states"] > 0 and set(r["state_to_command_us"]) == {"p50", "p99", "max"}
        assert 0 <= r["missed_outside_stalls"] <= r["missed_cycles"] <= r["states"]
        assert r["cycles_outside_stalls"] <= r["states"] and "count" in r["host_stalls"]
        assert set(r["breakdown"]["controller"]) == set(CONTROLLER_STAGES)
        assert set(r["breakdown"]["plant"]) == set(PLANT_STAGES)
        assert r["breakdown"]["controller"]["step"]["count"] > 0 and r["breakdown"]["plant"]["step"]["count"] > 0
    assert set(result["breakdown"]) == {"controller", "plant"}
    assert all(set(v) >= {"count", "p50_us", "p99_us"} for v in result["breakdown"]["controller"].values())
    assert result["breakdown"]["controller"]["wake"]["count"] > 0  # stamped across the hop
    assert result["in_process"]["cycle_us"]["p50"] > 0 and result["in_process"]["paced_cycle_us"]["p50"] > 0
    assert result["realtime"]["cpu_latency_us"] in (0, None)  # the shipped request, or not permitted here
    assert result["lockstep"]["realtime_factor"] > 0 and result["lockstep"]["pingpong_realtime_factor"] > 0
    assert result["redeploy_ms"] > 0 and set(result["redeploy"]["median_phases_ms"]) == {
        "post_ms", "first_state_ms", "first_command_ms"}
    assert all(set(work) == {"read_ms", "hold_check_ms", "design_ms", "receiver_read_ms", "receiver_build_ms"}
               and min(work.values()) > 0 for work in result["redeploy"]["in_process_ms"].values())
    assert result["transport_floor"]["rtt_us_p50"] > 0
    assert result["discovery_ms"] > 0
    assert set(result["targets_met"]) == set(TARGETS) == set(result["targets_measured"])
    assert all(isinstance(v, bool) for v in result["targets_met"].values())
    assert set(result["held_back_by"]) == {k for k, met in result["targets_met"].items() if not met}
