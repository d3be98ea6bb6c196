"""Loop benchmark: the networked stack of deploy/compose.yaml (plant_sim, controller, config_api as
separate processes on a private loopback Zenoh bus) and its co-located form, as a third process sees
them, beside what this machine's bus and one process allow. Every ratio compares figures of one run.

- ``realtime``: the Panda at 1 kHz following eq. 32 for ``--duration`` s. A bench subscriber stamps
  every JointState and TorqueCommand on arrival: state->command latency per seq (the controller's
  work plus one more loopback hop than the state's), and the cycles whose command did not arrive
  within one control period of its state (lost ones included), all of them and those outside the
  windows of the machine's own stalls (``host_stalls``, bench/stalls.py: a stall from its start, less
  a period, to STALL_RECOVERY_S after its end). Both watchdogs are at 200 periods: a stall shows as
  the cycles it misses rather than ending the run. The services run with MRRCTL_STAGES=1
  (services/stages.py): ``breakdown.controller`` and ``breakdown.plant`` are their stage timings.
- ``colocated``: the same with ``--control co-located`` (the plant process runs the cycle; no
  controller service) for ``--colocated-s`` s.
- ``in_process``: the same control cycle in this process, no bus: decode of the state, the cycle
  (reference, step, guard), encode of the command, over ``--cycles`` periods of the Panda following
  eq. 32 on the MuJoCo plant (whose step is not timed), back to back and again paced at the control
  rate (``paced_cycle_us``: a sleep to the next period between cycles, as the service waits for states;
  ``paced_missed``: the periods a cycle overran, not slept for).
- ``lockstep``: paper-5 at 500 Hz following its named trajectory for ``--lockstep-s`` wall seconds:
  simulated seconds per wall second (read from the diagnostics), beside ``pingpong_realtime_factor``:
  the same for a zero-work ping-pong of state-sized samples with ``bench.echo`` over a bus of the
  same kind (one 500 Hz period per round trip), for ``--pingpong-s`` s.
- ``redeploy``: from POST /assemblies to the first TorqueCommand of the new deployment, alternating
  paper-2 and paper-5 on a realtime stack at 500 Hz (a reconfiguration: the plant reloads); median of
  ``--redeploys``, with the POST's own answer and the first state of the new deployment as phases.
- ``transport_floor``: samples of a JointState's size sent at 1 kHz for ``--floor-s`` s to
  ``bench.echo``, a process that sends each one straight back; round trip and the fraction slower than
  one period. Like the ping-pong, under the scheduler and the CPUs' idle-exit request
  (``cpu_latency_us``, deploy/compose.yaml) that the stack's control services had.

``targets_met`` holds one boolean per target of TARGETS; ``held_back_by`` names, for each target not
met, the stage or phase with the largest share, with its numbers.
"""
from __future__ import annotations

import io
import json
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import replace
from pathlib import Path

import httpx
import numpy as np
import zenoh

from bench.common import Arrivals, assembly_body
from bench.discovery import discovery_ms
from bench.multihost import loop_figures as multihost_figures
from bench.stalls import StallProbe
from services import stages
from services.bus import close_session, on_network_thread, open_session, wait_alive
from services.compose import (Stack, free_port, highest_rt_priority, lowest_cpu_latency, realtime_threads,
                               stack_services)
from services.config_api.auth import auth_headers
from services.config_api.client import deploy_and_wait
from services.cycle_host import CYCLE_PARTS, SPAN_STAGES
from services.runtime import release_cpu_latency, request_cpu_latency, tune_for_latency
from shared.control.feasibility import hold_check
from shared.core.errors import InputError
from shared.model.plant_spec import PlantSpec
from shared.runtime.cycle import ControlCycle, prepare
from shared.runtime.deployment import build_deployment, deployment_spec, designed, forget_recent, plant_spec_of
from shared.runtime.motion import scenario_trajectories
from shared.sim.plant import Plant
from shared.wire.keys import robot_keys
from shared.wire.messages import (DeploymentMsg, Diagnostics, JointState, TorqueCommand, TrajectoryRequest, decode,
                                  encode)

ROOT = Path(__file__).resolve().parents[1]
TARGETS = {
    "realtime_p50": "state->command p50 <= transport_floor p50 + 150 us",
    "realtime_p99": "state->command p99 <= 1.5 x transport_floor p99",
    "realtime_missed": "missed cycles outside host stalls <= 0.1 %",
    "service_cycle": "controller cycle in the service p50 <= 1.5 x in_process p50",
    "lockstep": "lockstep realtime_factor >= 0.6 x pingpong_realtime_factor",
    "colocated_p99": "co-located state->command p99 <= 2 x in_process p99",
    "colocated_missed": "co-located missed cycles outside host stalls <= 0.1 %",
    "redeploy": "redeploy median <= 250 ms",
}
WARMUP_S = 2.0  # after the trajectory starts, before anything is counted
# realtime: both watchdogs at 200 ms, so that a stall of the machine (bench/stalls.py; 30-60 ms seen
# on an idle VM here) counts as the missed cycles it causes instead of ending the run in a safe stop
REALTIME_WATCHDOG_PERIODS = 200
STALL_RECOVERY_S = 0.005  # after a stall ends, the loop's backlog clears within this (5 periods at 1 kHz)
PINGPONG_RATE_HZ = 500.0  # the lockstep run's control rate: one simulated period per round trip


def add_arguments(parser) -> None:
    parser.add_argument("--duration", type=float, default=10.0, help="networked realtime measurement, s (default 10)")
    parser.add_argument("--colocated-s", type=float, default=10.0, help="co-located realtime measurement, s (default 10)")
    parser.add_argument("--cycles", type=int, default=3000, help="in-process cycles timed (default 3000)")
    parser.add_argument("--lockstep-s", type=float, default=5.0, help="lockstep measurement, wall s (default 5)")
    parser.add_argument("--pingpong-s", type=float, default=3.0, help="zero-work ping-pong, s (default 3)")
    parser.add_argument("--redeploys", type=int, default=5, help="redeployments timed (default 5)")
    parser.add_argument("--floor-s", type=float, default=8.0, help="transport floor measurement, s (default 8)")


def _percentiles_us(seconds) -> dict:
    us = np.asarray(seconds, dtype=float) * 1e6
    return {"p50": float(np.percentile(us, 50)), "p99": float(np.percentile(us, 99)), "max": float(us.max())}


class Latest:
    """The latest message of one key (the controller's diagnostics, ~50 Hz)."""

    def __init__(self, session, key: str, cls):
        self.cls, self.last = cls, None
        self._sub = session.declare_subscriber(key, lambda sample: setattr(
            self, "last", decode(sample.payload.to_bytes(), self.cls)))

    def close(self) -> None:
        self._sub.undeclare()


class BenchStack:
    """The shipped stack for one robot on a private bus, with a bench session on it; the services time
    their stages (MRRCTL_STAGES=1)."""

    def __init__(self, robot: str, clock: str, workdir: Path, co_located: bool = False):
        self.keys = robot_keys(robot)
        self.api_port = free_port()
        env = {**os.environ, "MRRCTL_ZENOH_PORT": str(free_port()), "PYTHONUNBUFFERED": "1", stages.STAGES_ENV: "1"}
        services = stack_services(robot, clock, self.api_port, workdir / f"{robot}.sqlite3", co_located=co_located)
        with realtime_threads(highest_rt_priority(services)) as granted:  # stamps as prompt as the loop
            self.session = open_session(port=int(env["MRRCTL_ZENOH_PORT"]))
        self.rt_priority = highest_rt_priority(services) if granted else 0
        self.cpu_latency_us = lowest_cpu_latency(services)  # what the launcher will hold for them, if it may
        if self.cpu_latency_us is not None and not release_cpu_latency(request_cpu_latency(self.cpu_latency_us)):
            self.cpu_latency_us = None
        self.out = io.StringIO()
        self.stack = Stack(services, env=env, out=self.out, colour=False,
                           session=self.session)
        self.api = f"http://127.0.0.1:{self.api_port}"

    def __enter__(self) -> "BenchStack":
        self.stack.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stack.stop()
        close_session(self.session)

    def follow(self, name: str = "paper") -> None:
        httpx.post(f"{self.api}/trajectory", json={"kind": "named", "name": name},
                   headers=auth_headers()).raise_for_status()

    def breakdown(self) -> dict:
        """The stage timings of the stack's controller cycle and plant (services/stages.py)."""
        return {service: stages.fetch(self.session, self.keys.stages(service)) for service in ("controller", "plant")}


def _wait_for(predicate, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise RuntimeError("the stack did not reach the expected state in time")
        time.sleep(0.01)


def outside_stalls(times: np.ndarray, stalls: list, period: float) -> np.ndarray:
    """Which of ``times`` (perf_counter = CLOCK_MONOTONIC, the probe's clock) lie outside every stall
    window [start - period, end + STALL_RECOVERY_S]."""
    keep = np.ones(times.shape, dtype=bool)
    for end, gap, _ in stalls:
        keep &= ~((times >= end - gap - period) & (times <= end + STALL_RECOVERY_S))
    return keep


def realtime(duration_s: float, workdir: Path, co_located: bool = False) -> dict:
    """The Panda at 1 kHz on the wall clock, networked or co-located (see the module docstring)."""
    robot = "bench-colocated" if co_located else "bench-realtime"
    with BenchStack(robot, "realtime", workdir, co_located) as s:
        deployment = deploy_and_wait(s.api, assembly_body("panda", "panda", REALTIME_WATCHDOG_PERIODS), 60.0,
                                     "mrrctl bench loop")
        states, commands = Arrivals(s.session, s.keys.state), Arrivals(s.session, s.keys.command)
        diagnostics = Latest(s.session, s.keys.diagnostics, Diagnostics)
        s.follow()
        time.sleep(WARMUP_S)
        _wait_for(lambda: diagnostics.last is not None, 10.0)
        before = diagnostics.last
        probe = StallProbe(s.rt_priority, threshold_s=0.001)
        states.recording = commands.recording = True
        time.sleep(duration_s)
        states.recording = False
        time.sleep(0.1)  # the commands of the last states
        commands.recording = False
        probe.stop()
        after = diagnostics.last
        breakdown = s.breakdown()
        for stamps in (states, commands, diagnostics):
            stamps.close()
    period = 1.0 / deployment["settings"]["rate_hz"]
    state_at, command_at = states.first_by_seq(JointState), commands.first_by_seq(TorqueCommand)
    seqs = np.array(sorted(state_at))
    t_state = np.array([state_at[k] for k in seqs])
    t_command = np.array([command_at.get(k, np.inf) for k in seqs])
    answered = np.isfinite(t_command)
    late = t_command - t_state > period
    clear = outside_stalls(t_state, probe.stalls, period)
    cycles = after.cycles - before.cycles
    return {"assembly": "panda", "rate_hz": 1.0 / period, "duration_s": duration_s, "rt_priority": s.rt_priority,
            "cpu_latency_us": s.cpu_latency_us,
            "states": int(seqs.size), "state_rate_hz": seqs.size / duration_s,
            "state_to_command_us": _percentiles_us(t_command[answered] - t_state[answered]),
            "lost_commands": int(np.count_nonzero(~answered)),
            "missed_cycles": int(np.count_nonzero(late)), "missed_cycles_fraction": float(late.mean()),
            "cycles_outside_stalls": int(np.count_nonzero(clear)),
            "missed_outside_stalls": int(np.count_nonzero(late & clear)),
            "missed_outside_stalls_fraction": float(np.count_nonzero(late & clear) / max(np.count_nonzero(clear), 1)),
            "controller_loop_us_p50": after.loop_us_p50, "controller_loop_us_p99": after.loop_us_p99,
            "controller_missed_deadlines_fraction": (after.missed_deadlines - before.missed_deadlines) / max(cycles, 1),
            "controller_dropped": after.dropped, "host_stalls": probe.summary(period), "breakdown": breakdown}


def in_process(cycles: int, cpu_latency_us: int | None = None) -> dict:
    """The Panda's control cycle in this process (see the module docstring): back to back, and paced
    at the control rate (a sleep to the next period between cycles, as the service waits for states),
    with the CPUs under the services' idle-exit request (``cpu_latency_us``; None: none)."""
    body = assembly_body("panda", "panda")
    msg = DeploymentMsg("in-process", {k: body[k] for k in body if k not in ("settings", "plant")},
                        body["settings"], body["plant"], time.time())
    spec = deployment_spec(msg)
    cycle = ControlCycle(scenario_trajectories(), "realtime")
    cycle.deploy(prepare(spec, build_deployment(spec)))
    plant = Plant(spec.assembly, plant_spec_of(spec, PlantSpec()))
    tune_for_latency()
    seq = 1

    def cycle_once() -> float:
        nonlocal seq
        q, qd = plant.measure()
        seq += 1
        data = encode(JointState(seq, plant.time, q, qd, spec.id))
        start = time.perf_counter()
        command = cycle.on_states((decode(data, JointState),), start)
        encode(command)
        took = time.perf_counter() - start
        if cycle.mode == "hold":
            cycle.on_trajectory(TrajectoryRequest("named", name="paper"))
        plant.step(command.tau)
        return took

    latency_fd = None if cpu_latency_us is None else request_cpu_latency(cpu_latency_us)
    try:
        cycle_once()  # the first cycle (the request to follow eq. 32) is not timed
        back_to_back, _ = paced_timings(cycle_once, cycles, 0.0)
        paced, overruns = paced_timings(cycle_once, cycles, spec.period_s)
    finally:
        release_cpu_latency(latency_fd)
    return {"what": "decode + ControlCycle.on_states + encode, the Panda following eq. 32, no bus; paced: one "
                    "cycle per control period", "cycles": cycles, "cycle_us": _percentiles_us(back_to_back),
            "paced_cycle_us": _percentiles_us(paced), "paced_missed": overruns}


class Pacer:
    """Ticks every ``period`` s from now on: ``wait()`` sleeps to the next one. A tick already past when
    it is waited for (the work overran its period) is not slept for and counts in ``missed``; more than
    a period behind, the ticks start again from now (no burst of catching up)."""

    def __init__(self, period: float):
        self.period, self.next, self.missed = period, time.perf_counter(), 0

    def wait(self) -> None:
        self.next += self.period
        delay = self.next - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
            return
        self.missed += 1
        if delay < -self.period:
            self.next = time.perf_counter()


def paced_timings(work, cycles: int, period: float) -> tuple[np.ndarray, int]:
    """``work()`` (returning the seconds it timed) ``cycles`` times, one per ``period`` (0: back to
    back): the timings and the periods it overran."""
    took, pacer = np.zeros(cycles), Pacer(period)
    for k in range(cycles):
        took[k] = work()
        if period:
            pacer.wait()
    return took, pacer.missed


def redeploy_work(names=("paper-2", "paper-5")) -> dict:
    """The work of one redeployment done in this process, ms per assembly: config_api's (the message
    read and checked; the hold check; the design on the model read) and a receiver's (the message read,
    the shipped design checked and built, the cycle's side prepared); built anew (not reused: see
    shared.runtime.deployment), as the first deployment of an assembly is."""
    out = {}
    for name in names:
        forget_recent()
        body = assembly_body(name, "paper-assemblies")
        msg = DeploymentMsg("work", {k: body[k] for k in body if k not in ("settings", "plant")}, body["settings"],
                            body["plant"], time.time())
        t0 = time.perf_counter()
        spec = deployment_spec(msg)
        t1 = time.perf_counter()
        hold_check(spec.model, spec.settings)
        t2 = time.perf_counter()
        _, design = designed(spec)
        t3 = time.perf_counter()
        forget_recent()  # a receiver is another process
        received = deployment_spec(replace(msg, design=design))
        t4 = time.perf_counter()
        prepare(received, build_deployment(received))
        t5 = time.perf_counter()
        out[name] = {"read_ms": (t1 - t0) * 1e3, "hold_check_ms": (t2 - t1) * 1e3, "design_ms": (t3 - t2) * 1e3,
                     "receiver_read_ms": (t4 - t3) * 1e3, "receiver_build_ms": (t5 - t4) * 1e3}
    return out


def lockstep(wall_s: float, workdir: Path) -> dict:
    with BenchStack("bench-lockstep", "lockstep", workdir) as s:
        deploy_and_wait(s.api, assembly_body("paper-5", "paper-assemblies"), 60.0, "mrrctl bench loop")
        diagnostics = Latest(s.session, s.keys.diagnostics, Diagnostics)  # its time: the latest state's
        s.follow()
        time.sleep(WARMUP_S)
        _wait_for(lambda: diagnostics.last is not None, 10.0)
        t0, sim0 = time.perf_counter(), diagnostics.last.time
        time.sleep(wall_s)
        t1, sim1 = time.perf_counter(), diagnostics.last.time
        diagnostics.close()
        return {"assembly": "paper-5", "rate_hz": 500.0, "wall_s": t1 - t0, "simulated_s": sim1 - sim0,
                "realtime_factor": (sim1 - sim0) / (t1 - t0), "breakdown": s.breakdown()}


def redeploy(redeploys: int, workdir: Path) -> dict:
    """POST -> first command of the new deployment on a realtime stack at 500 Hz (a cell runs on the
    wall clock; a lockstep plant and controller running flat out would take both cores from config_api)."""
    with BenchStack("bench-redeploy", "realtime", workdir) as s:
        deploy_and_wait(s.api, assembly_body("paper-5", "paper-assemblies", REALTIME_WATCHDOG_PERIODS), 60.0,
                        "mrrctl bench loop")
        first_command: dict[str, float] = {}
        first_state: dict[str, float] = {}

        def first_of(box, cls):
            def arrived(sample) -> None:
                t = time.perf_counter()
                box.setdefault(decode(sample.payload.to_bytes(), cls).deployment_id, t)
            return arrived

        subs = (s.session.declare_subscriber(s.keys.command, first_of(first_command, TorqueCommand)),
                s.session.declare_subscriber(s.keys.state, first_of(first_state, JointState)))
        samples, phases = [], []
        for k in range(redeploys):
            body = assembly_body("paper-2" if k % 2 == 0 else "paper-5", "paper-assemblies", REALTIME_WATCHDOG_PERIODS)
            start = time.perf_counter()
            answer = httpx.post(f"{s.api}/assemblies", json=body, timeout=30.0,
                                headers=auth_headers()).raise_for_status().json()
            answered = time.perf_counter()
            dep = answer["deployment_id"]
            _wait_for(lambda: dep in first_command, 30.0)
            samples.append((first_command[dep] - start) * 1e3)
            phases.append({"post_ms": (answered - start) * 1e3,
                           "first_state_ms": (first_state.get(dep, np.nan) - start) * 1e3,
                           "first_command_ms": samples[-1]})
            time.sleep(0.5)
        for sub in subs:
            sub.undeclare()
    median_phases = {k: float(np.nanmedian([p[k] for p in phases])) for k in phases[0]}
    return {"samples_ms": samples, "median_ms": statistics.median(samples), "max_ms": max(samples),
            "median_phases_ms": median_phases,
            "what": "POST /assemblies -> first TorqueCommand of the new deployment, paper-2 <-> paper-5 at 500 Hz on "
                    "the wall clock; phases: the POST answered (design made, published), the plant's first state of it"}


class _Echo:
    """bench.echo on a private bus, with a session of this process on the same bus; the CPUs held to
    ``cpu_latency_us`` (None: no request) until ``close``, as the launcher holds them for a stack."""

    def __init__(self, cpu_latency_us: int | None, key: str = "mrrctl-bench/echo"):
        self._latency_fd = None if cpu_latency_us is None else request_cpu_latency(cpu_latency_us)
        self.key, port = key, free_port()
        self.session = open_session(port=port)
        self._process = subprocess.Popen([sys.executable, "-m", "bench.echo", key], cwd=ROOT,
                                         env={**os.environ, "MRRCTL_ZENOH_PORT": str(port)})
        if not wait_alive(self.session, f"{key}/alive", 60.0):
            self.close()
            raise RuntimeError("bench.echo did not come up")
        self.ping = self.session.declare_publisher(f"{key}/ping", express=True, priority=zenoh.Priority.REAL_TIME)
        self.padding = bytes(max(0, len(encode(JointState(1, 0.0, np.zeros(7), np.zeros(7), "0" * 12))) - 8))

    def on_pong(self, callback):
        return self.session.declare_subscriber(f"{self.key}/pong", on_network_thread(callback))

    def close(self) -> None:
        self._process.terminate()
        self._process.wait(10.0)
        close_session(self.session)
        release_cpu_latency(self._latency_fd)


def transport_floor(duration_s: float, rt_priority: int, cpu_latency_us: int | None,
                    rate_hz: float = 1000.0) -> dict:
    """Round trips to bench.echo on a private bus (see the module docstring), both ends under the
    scheduler the control services had (SCHED_FIFO at ``rt_priority``; 0: the normal one) and the
    CPUs under their idle-exit request (``cpu_latency_us``; None: none)."""
    with realtime_threads(rt_priority):  # the echo process, forked here, inherits it
        echo = _Echo(cpu_latency_us)
    sent: dict[int, float] = {}
    back: dict[int, float] = {}
    try:
        sub = echo.on_pong(lambda sample: back.setdefault(int.from_bytes(sample.payload.to_bytes()[:8], "little"),
                                                           time.perf_counter()))
        period, warmup = 1.0 / rate_hz, int(WARMUP_S * rate_hz)
        pacer = Pacer(period)
        for k in range(warmup + int(duration_s * rate_hz)):
            pacer.wait()
            if k >= warmup:
                sent[k] = time.perf_counter()
            echo.ping.put(k.to_bytes(8, "little") + echo.padding)
        time.sleep(0.1)  # the last answers
        sub.undeclare()
    finally:
        echo.close()
    rtt = np.array([back[k] - t for k, t in sent.items() if k in back]) * 1e6
    return {"what": "round trip to bench.echo on the loopback bus, JointState-sized samples",
            "rate_hz": rate_hz, "samples": len(sent), "lost": len(sent) - rtt.size,
            "rtt_us_p50": float(np.percentile(rtt, 50)), "rtt_us_p99": float(np.percentile(rtt, 99)),
            "rtt_us_max": float(rtt.max()),
            "late_fraction": sum(1 for k, t in sent.items() if back.get(k, np.inf) - t > period) / len(sent)}


def pingpong(duration_s: float, rt_priority: int, cpu_latency_us: int | None) -> dict:
    """A zero-work lockstep loop: the next ping goes out as the previous pong arrives (scheduler and
    idle-exit request as for ``transport_floor``)."""
    with realtime_threads(rt_priority):
        echo = _Echo(cpu_latency_us)
    count, done = [0], threading.Event()
    try:
        def answered(sample) -> None:
            count[0] += 1
            if not done.is_set():
                echo.ping.put(sample.payload.to_bytes())

        sub = echo.on_pong(answered)
        echo.ping.put(echo.padding)
        time.sleep(WARMUP_S / 4)
        n0, t0 = count[0], time.perf_counter()
        time.sleep(duration_s)
        n1, t1 = count[0], time.perf_counter()
        done.set()
        sub.undeclare()
    finally:
        echo.close()
    return {"round_trips_per_s": (n1 - n0) / (t1 - t0), "realtime_factor": (n1 - n0) / PINGPONG_RATE_HZ / (t1 - t0)}




def _stage_sums(breakdown: dict) -> dict:
    """Per service, the p50 of its stages summed: the hop into it (wake) apart from its own work."""
    out = {}
    for service, stages_ in breakdown.items():
        work = [n for n in (stages_ or {}) if n not in ("wake", "tick_late", *SPAN_STAGES)]
        out[service] = {"wake": round((stages_ or {}).get("wake", {}).get("p50_us", 0.0)),
                        "work": round(sum(stages_[n]["p50_us"] for n in work))}
    return out


def _largest(breakdown: dict | None, quantile: str, among: tuple[str, ...] | None = None) -> str:
    """The stage of ``breakdown`` (of ``among`` if given) with the largest ``quantile`` ("p50_us" /
    "p99_us"), with its figure."""
    if not breakdown:
        return "no stage timings"
    name, figures = max(((n, f) for n, f in breakdown.items()
                         if n not in SPAN_STAGES and f["count"] and (among is None or n in among)),
                        key=lambda item: item[1][quantile], default=("none", {quantile: 0.0}))
    return f"{name} {quantile[:3]} {figures[quantile]:.0f} us"


def run(args) -> dict:
    for flag, value in (("--duration", args.duration), ("--colocated-s", args.colocated_s), ("--cycles", args.cycles),
                        ("--lockstep-s", args.lockstep_s), ("--pingpong-s", args.pingpong_s),
                        ("--redeploys", args.redeploys), ("--floor-s", args.floor_s)):
        if not value > 0:
            raise InputError(flag, f"must be positive, got {value}")
    with tempfile.TemporaryDirectory(prefix="mrrctl-bench-") as tmp:
        rt = realtime(args.duration, Path(tmp))
        colocated = realtime(args.colocated_s, Path(tmp), co_located=True)
        ls = lockstep(args.lockstep_s, Path(tmp))
        redeployed = redeploy(args.redeploys, Path(tmp))
    local = in_process(args.cycles, rt["cpu_latency_us"])
    redeployed["in_process_ms"] = redeploy_work()
    floor = transport_floor(args.floor_s, rt["rt_priority"], rt["cpu_latency_us"])
    ls["pingpong_realtime_factor"] = pingpong(args.pingpong_s, rt["rt_priority"],
                                              rt["cpu_latency_us"])["realtime_factor"]
    controller = rt["breakdown"]["controller"] or {}
    service_cycle_p50 = controller.get("cycle", {}).get("p50_us", np.inf)
    measured = {
        "realtime_p50": (rt["state_to_command_us"]["p50"], floor["rtt_us_p50"] + 150.0),
        "realtime_p99": (rt["state_to_command_us"]["p99"], 1.5 * floor["rtt_us_p99"]),
        "realtime_missed": (rt["missed_outside_stalls_fraction"], 0.001),
        "service_cycle": (service_cycle_p50, 1.5 * local["cycle_us"]["p50"]),
        "lockstep": (ls["realtime_factor"], 0.6 * ls["pingpong_realtime_factor"]),  # at least the limit
        "colocated_p99": (colocated["state_to_command_us"]["p99"], 2.0 * local["cycle_us"]["p99"]),
        "colocated_missed": (colocated["missed_outside_stalls_fraction"], 0.001),
        "redeploy": (redeployed["median_ms"], 250.0),
    }
    met = {k: bool(value >= limit if k == "lockstep" else value <= limit) for k, (value, limit) in measured.items()}
    why = {
        "realtime_p50": f"controller {_largest(controller, 'p50_us')}; floor p50 {floor['rtt_us_p50']:.0f} us",
        "realtime_p99": f"controller {_largest(controller, 'p99_us')}; floor p99 {floor['rtt_us_p99']:.0f} us",
        "realtime_missed": f"{rt['missed_outside_stalls']} of {rt['cycles_outside_stalls']} cycles; "
                           f"controller {_largest(controller, 'p99_us')}; plant "
                           f"{_largest(rt['breakdown']['plant'], 'p99_us')}",
        "service_cycle": f"service cycle p50 {service_cycle_p50:.0f} us vs in-process "
                         f"{local['cycle_us']['p50']:.0f} us (paced at the control rate "
                         f"{local['paced_cycle_us']['p50']:.0f} us); controller "
                         f"{_largest(controller, 'p50_us', CYCLE_PARTS)}; from the states decoded to the command "
                         f"put {controller.get('answer', {}).get('p50_us', np.nan):.0f} us p50 on the wall clock, "
                         f"{controller.get('answer_cpu', {}).get('p50_us', np.nan):.0f} us of the thread's CPU time",
        "lockstep": f"lockstep {ls['realtime_factor']:.2f} vs ping-pong {ls['pingpong_realtime_factor']:.2f}: a "
                    f"period takes {1e6 / (PINGPONG_RATE_HZ * ls['realtime_factor']):.0f} us against a round trip of "
                    f"{1e6 / (PINGPONG_RATE_HZ * ls['pingpong_realtime_factor']):.0f} us; stage p50 sums (us) "
                    f"{json.dumps(_stage_sums(ls['breakdown']))}; plant "
                    f"{_largest(ls['breakdown']['plant'], 'p50_us')}; controller "
                    f"{_largest(ls['breakdown']['controller'], 'p50_us')}",
        "colocated_p99": f"p99 {colocated['state_to_command_us']['p99']:.0f} us vs in-process "
                         f"{local['cycle_us']['p99']:.0f} us; controller "
                         f"{_largest(colocated['breakdown']['controller'], 'p99_us')}",
        "colocated_missed": f"{colocated['missed_outside_stalls']} of {colocated['cycles_outside_stalls']} cycles; "
                            f"plant {_largest(colocated['breakdown']['plant'], 'p99_us')}",
        "redeploy": f"phases (median ms) {json.dumps({k: round(v) for k, v in redeployed['median_phases_ms'].items()})}"
                    f"; the same work in one process (ms) "
                    f"{json.dumps({a: {k: round(v) for k, v in w.items()} for a, w in redeployed['in_process_ms'].items()})}",
    }
    return {"realtime": rt, "colocated": colocated, "in_process": local, "lockstep": ls,
            "redeploy_ms": redeployed["median_ms"], "redeploy": redeployed, "transport_floor": floor,
            "breakdown": {"controller": controller, "plant": rt["breakdown"]["plant"] or {}},
            "targets": TARGETS, "targets_measured": {k: {"value": v, "limit": lim} for k, (v, lim) in measured.items()},
            "targets_met": met, "held_back_by": {k: why[k] for k, ok in met.items() if not ok},
            "cpus": os.cpu_count(), "load_average": list(os.getloadavg()),
            "multihost": multihost_figures(),  # the same loop across a router (bench/multihost.py)
            "discovery_ms": discovery_ms()}  # topology detected -> first command of its deployment (bench/discovery.py)
