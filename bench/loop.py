"""Loop benchmark: the networked stack of deploy/compose.yaml (plant_sim, controller, config_api as
separate processes on a private loopback Zenoh bus), as a third process sees it.

- ``realtime``: the Panda at 1 kHz following eq. 32 for ``--duration`` s. A bench subscriber stamps
  every JointState and TorqueCommand on arrival: state->command latency per seq (the controller's
  work plus one more loopback hop than the state's), and the fraction of cycles whose command did not
  arrive within one control period of its state (lost ones included). The controller's own figures
  (its latency window, missed deadlines) are reported beside them, and so are the machine's own
  stalls over the same time (``host_stalls``, bench/stalls.py). Both watchdogs are at 200 periods
  here: a stall of the machine shows as the cycles it misses rather than ending the run.
- ``lockstep``: paper-5 at 500 Hz following its named trajectory for ``--lockstep-s`` wall seconds:
  simulated seconds per wall second (read from the diagnostics: the bench adds no per-cycle load).
- ``redeploy_ms``: from POST /assemblies to the first TorqueCommand of the new deployment, alternating
  paper-2 and paper-5 on the lockstep stack (a reconfiguration: the plant reloads); median of
  ``--redeploys``.
- ``transport_floor``: what this machine's bus allows before any control work: samples of a
  JointState's size sent at 1 kHz for ``--floor-s`` s to ``bench.echo``, a process that sends each
  one straight back; round trip and the fraction slower than one period. The realtime figures can
  not beat it by much: a state->command latency is one hop of it plus the controller's cycle.
"""
from __future__ import annotations

import io
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np
import zenoh

from bench.stalls import StallProbe
from services.bus import close_session, on_network_thread, open_session, wait_alive
from services.cli.deploy import deploy_and_wait
from services.cli.up import stack_services
from services.compose import Stack, free_port, highest_rt_priority, realtime_threads
from services.config_api.auth import auth_headers
from shared.errors import InputError
from shared.keys import robot_keys
from shared.messages import Diagnostics, JointState, TorqueCommand, decode, encode

ROOT = Path(__file__).resolve().parents[1]
TARGETS = {"state_to_command_us_p99": 500.0, "missed_cycles_fraction": 0.001, "realtime_factor": 5.0,
           "redeploy_ms": 1000.0}
WARMUP_S = 2.0  # after the trajectory starts, before anything is counted
# realtime: both watchdogs at 200 ms, so that a stall of the machine (bench/stalls.py; 30-60 ms seen
# on an idle VM here) counts as the missed cycles it causes instead of ending the run in a safe stop
REALTIME_WATCHDOG_PERIODS = 200


def add_arguments(parser) -> None:
    parser.add_argument("--duration", type=float, default=30.0, help="realtime measurement, s (default 30)")
    parser.add_argument("--lockstep-s", type=float, default=10.0, help="lockstep measurement, wall s (default 10)")
    parser.add_argument("--redeploys", type=int, default=5, help="redeployments timed (default 5)")
    parser.add_argument("--floor-s", type=float, default=10.0, help="transport floor measurement, s (default 10)")


def assembly_body(name: str, scenario: str, watchdog_periods: int | None = None) -> dict:
    """An assembly body for POST /assemblies with the scenario's plant and control settings, and
    with both watchdogs (controller and plant) at ``watchdog_periods`` if given."""
    body = json.loads((ROOT / "deploy" / "assemblies" / f"{name}.json").read_text())
    data = json.loads((ROOT / "deploy" / "scenarios" / f"{scenario}.json").read_text())
    settings, plant = dict(data["control"]), dict(data["plant"])
    if watchdog_periods is not None:
        settings["watchdog_periods"] = plant["watchdog_periods"] = watchdog_periods
    return {**body, "settings": settings, "plant": plant}


class Arrivals:
    """The samples of one key with their arrival times (perf_counter), kept raw while ``recording``:
    decoding waits for the end, so that the observer loads the machine as little as it can."""

    def __init__(self, session, key: str):
        self.raw: list[tuple[float, bytes]] = []
        self.recording = False
        self._sub = session.declare_subscriber(key, on_network_thread(self._arrived))

    def _arrived(self, sample) -> None:
        if self.recording:
            self.raw.append((time.perf_counter(), sample.payload.to_bytes()))

    def first_by_seq(self, cls) -> dict[int, float]:
        """seq -> first arrival time (a lockstep plant re-publishes a state it waits on)."""
        times: dict[int, float] = {}
        for t, data in self.raw:
            times.setdefault(decode(data, cls).seq, t)
        return times

    def close(self) -> None:
        self._sub.undeclare()


class Latest:
    """The latest message of one key (the controller's diagnostics, ~50 Hz)."""

    def __init__(self, session, key: str, cls):
        self.cls, self.last = cls, None
        self._sub = session.declare_subscriber(key, lambda sample: setattr(
            self, "last", decode(sample.payload.to_bytes(), self.cls)))

    def close(self) -> None:
        self._sub.undeclare()


class BenchStack:
    """The shipped stack for one robot on a private bus, with a bench session on it."""

    def __init__(self, robot: str, clock: str, workdir: Path):
        self.keys = robot_keys(robot)
        self.api_port = free_port()
        env = {**os.environ, "MRRCTL_ZENOH_PORT": str(free_port()), "PYTHONUNBUFFERED": "1"}
        services = stack_services(robot, clock, self.api_port, workdir / f"{robot}.sqlite3")
        with realtime_threads(highest_rt_priority(services)) as granted:  # stamps as prompt as the loop
            self.session = open_session(port=int(env["MRRCTL_ZENOH_PORT"]))
        self.rt_priority = highest_rt_priority(services) if granted else 0
        self.out = io.StringIO()
        self.stack = Stack(services, env=env, out=self.out, colour=False,
                           liveliness=lambda key: wait_alive(self.session, key, 0.0))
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


def _wait_for(predicate, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise RuntimeError("the stack did not reach the expected state in time")
        time.sleep(0.01)


def realtime(duration_s: float, workdir: Path) -> dict:
    with BenchStack("bench-realtime", "realtime", workdir) as s:
        deployment = deploy_and_wait(s.api, assembly_body("panda", "panda", REALTIME_WATCHDOG_PERIODS), 60.0, "mrrctl bench loop")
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
        for stamps in (states, commands, diagnostics):
            stamps.close()
    period = 1.0 / deployment["settings"]["rate_hz"]
    state_at, command_at = states.first_by_seq(JointState), commands.first_by_seq(TorqueCommand)
    latency = np.array([command_at[k] - t for k, t in state_at.items() if k in command_at])
    late = sum(1 for k, t in state_at.items() if command_at.get(k, np.inf) - t > period)
    us = latency * 1e6
    cycles = after.cycles - before.cycles
    return {"assembly": "panda", "rate_hz": 1.0 / period, "duration_s": duration_s, "rt_priority": s.rt_priority,
            "states": len(state_at), "state_rate_hz": len(state_at) / duration_s,
            "state_to_command_us_p50": float(np.percentile(us, 50)),
            "state_to_command_us_p99": float(np.percentile(us, 99)),
            "state_to_command_us_max": float(us.max()), "missed_cycles_fraction": late / len(state_at),
            "lost_commands": len(state_at) - latency.size,
            "controller_loop_us_p50": after.loop_us_p50, "controller_loop_us_p99": after.loop_us_p99,
            "controller_missed_deadlines_fraction": (after.missed_deadlines - before.missed_deadlines) / max(cycles, 1),
            "controller_dropped": after.dropped, "host_stalls": probe.summary(period)}


def lockstep_and_redeploy(wall_s: float, redeploys: int, workdir: Path) -> tuple[dict, dict]:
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
        lockstep = {"assembly": "paper-5", "rate_hz": 500.0, "wall_s": t1 - t0, "simulated_s": sim1 - sim0,
                    "realtime_factor": (sim1 - sim0) / (t1 - t0)}
        first_command: dict[str, float] = {}

        def arrived(sample) -> None:
            t = time.perf_counter()
            first_command.setdefault(decode(sample.payload.to_bytes(), TorqueCommand).deployment_id, t)

        sub = s.session.declare_subscriber(s.keys.command, arrived)
        samples = []
        for k in range(redeploys):
            body = assembly_body("paper-2" if k % 2 == 0 else "paper-5", "paper-assemblies")
            start = time.perf_counter()
            answer = httpx.post(f"{s.api}/assemblies", json=body, timeout=30.0,
                                headers=auth_headers()).raise_for_status().json()
            _wait_for(lambda: answer["deployment_id"] in first_command, 30.0)
            samples.append((first_command[answer["deployment_id"]] - start) * 1e3)
            time.sleep(0.5)
        sub.undeclare()
    return lockstep, {"samples_ms": samples, "median_ms": statistics.median(samples), "max_ms": max(samples),
                      "what": "POST /assemblies -> first TorqueCommand of the new deployment, paper-2 <-> paper-5"}


def transport_floor(duration_s: float, rt_priority: int, rate_hz: float = 1000.0) -> dict:
    """Round trips to bench.echo on a private bus (see the module docstring), both ends under the
    scheduler the control services had (SCHED_FIFO at ``rt_priority``; 0: the normal one)."""
    with realtime_threads(rt_priority):  # the echo process, forked here, inherits it
        return _round_trips(duration_s, rate_hz)


def _round_trips(duration_s: float, rate_hz: float) -> dict:
    port = free_port()
    key = "mrrctl-bench/echo"
    session = open_session(port=port)
    echo = subprocess.Popen([sys.executable, "-m", "bench.echo", key], cwd=ROOT,
                            env={**os.environ, "MRRCTL_ZENOH_PORT": str(port)})
    sent: dict[int, float] = {}
    back: dict[int, float] = {}
    try:
        if not wait_alive(session, f"{key}/alive", 60.0):
            raise RuntimeError("bench.echo did not come up")
        sub = session.declare_subscriber(f"{key}/pong", on_network_thread(lambda sample: back.setdefault(
            int.from_bytes(sample.payload.to_bytes()[:8], "little"), time.perf_counter())))
        pub = session.declare_publisher(f"{key}/ping", express=True, priority=zenoh.Priority.REAL_TIME)
        padding = bytes(max(0, len(encode(JointState(1, 0.0, np.zeros(7), np.zeros(7), "0" * 12))) - 8))
        period, warmup = 1.0 / rate_hz, int(WARMUP_S * rate_hz)
        next_tick = time.perf_counter()
        for k in range(warmup + int(duration_s * rate_hz)):
            next_tick += period
            delay = next_tick - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            if k >= warmup:
                sent[k] = time.perf_counter()
            pub.put(k.to_bytes(8, "little") + padding)
        time.sleep(0.1)  # the last answers
        sub.undeclare()
        pub.undeclare()
    finally:
        echo.terminate()
        echo.wait(10.0)
        close_session(session)
    rtt = np.array([back[k] - t for k, t in sent.items() if k in back]) * 1e6
    return {"what": "round trip to bench.echo on the loopback bus, JointState-sized samples",
            "rate_hz": rate_hz, "samples": len(sent), "lost": len(sent) - rtt.size,
            "rtt_us_p50": float(np.percentile(rtt, 50)), "rtt_us_p99": float(np.percentile(rtt, 99)),
            "rtt_us_max": float(rtt.max()),
            "late_fraction": sum(1 for k, t in sent.items() if back.get(k, np.inf) - t > period) / len(sent)}


def run(args) -> dict:
    for flag, value in (("--duration", args.duration), ("--lockstep-s", args.lockstep_s),
                        ("--redeploys", args.redeploys), ("--floor-s", args.floor_s)):
        if not value > 0:
            raise InputError(flag, f"must be positive, got {value}")
    with tempfile.TemporaryDirectory(prefix="mrrctl-bench-") as tmp:
        rt = realtime(args.duration, Path(tmp))
        ls, redeploy = lockstep_and_redeploy(args.lockstep_s, args.redeploys, Path(tmp))
    floor = transport_floor(args.floor_s, rt["rt_priority"])
    measured = {"state_to_command_us_p99": rt["state_to_command_us_p99"],
                "missed_cycles_fraction": rt["missed_cycles_fraction"], "realtime_factor": ls["realtime_factor"],
                "redeploy_ms": redeploy["median_ms"]}
    met = {k: (measured[k] >= v if k == "realtime_factor" else measured[k] <= v) for k, v in TARGETS.items()}
    return {"realtime": rt, "lockstep": ls, "redeploy_ms": redeploy["median_ms"], "redeploy": redeploy,
            "transport_floor": floor, "targets": TARGETS, "targets_met": met, "cpus": os.cpu_count()}
