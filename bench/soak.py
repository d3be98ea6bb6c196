"""Soak benchmark: two robot stacks of deploy/compose.yaml on one private loopback bus, realtime clock,
each following its named trajectory for ``--minutes``, under a concurrent burst of API requests
(GET /deployment, POST of invalid assemblies, POST /trajectory) against robot A.

Reports per robot: control cycles, missed deadlines, the controller's loop latency p99 (its window)
and the largest one over the run, state->command latency max and lost commands as a bench subscriber
sees them (robot A), drops by reason, flags raised (from the diagnostics' counts), and how many state timeouts came right after
a stall of the machine itself (bench/stalls.py: ``host_stalls``); per service: RSS at start (after
warm-up) and end; per request kind: count, status codes, errors and the latency p99. ``healthy``
says whether nothing died, no state timeout fired, under 0.1 % of commands were lost in transport
(lost as the bench saw them, less the states the controller passed over on purpose because a newer
one was waiting: ``skipped``) and no service grew by more than RSS_GROWTH_MB. ``--watchdog-periods``
sets both watchdogs (controller and plant) of the two deployments, e.g. above the machine's stalls
to look at losses and leaks alone.
"""
from __future__ import annotations

import collections
import io
import os
import secrets
import tempfile
import threading
import time
from pathlib import Path

import httpx
import numpy as np

from bench.common import assembly_body
from bench.stalls import StallProbe
from services.bus import close_session, on_network_thread, open_session
from services.compose import Stack, free_port, highest_rt_priority, realtime_threads, stack_services
from shared.control.controller import ControlSettings
from shared.core.errors import InputError
from shared.wire.keys import robot_keys
from shared.wire.messages import Diagnostics, JointState, TorqueCommand, decode, flags_raised

WARMUP_S = 3.0
RSS_GROWTH_MB = 20.0
LOST_FRACTION = 1e-3
BURST_PERIOD_S = 0.05  # one burst of API requests this often
ROBOTS = (("soak-a", "paper-5"), ("soak-b", "paper-1"))
SCENARIO = "paper-assemblies"  # plant and control settings of both robots
STALL_WINDOW_S = 0.5  # a state timeout seen this soon after a machine stall is put down to it


def add_arguments(parser) -> None:
    parser.add_argument("--minutes", type=float, default=10.0, help="soak duration, minutes (default 10)")
    parser.add_argument("--watchdog-periods", type=int, default=None, metavar="N",
                        help="controller and plant watchdogs, control periods (default: the scenario's)")


def rss_mb(pid: int) -> float | None:
    try:
        with open(f"/proc/{pid}/status") as f:
            return next(int(line.split()[1]) / 1024.0 for line in f if line.startswith("VmRSS:"))
    except (FileNotFoundError, StopIteration):
        return None


class Watch:
    """One robot's bus traffic, as the bench sees it: diagnostics (latest, flags raised, max loop p99)
    and, if ``stamp``, state->command latency per seq. A state and its command come over different
    links, so either may be seen first: a command before its state answers it too."""

    def __init__(self, session, robot: str, stamp: bool):
        keys = robot_keys(robot)
        self._lock = threading.Lock()
        self.last: Diagnostics | None = None
        self.flags: collections.Counter = collections.Counter()
        self.max_loop_p99_us = 0.0
        self.recording = False
        self.states = self.answered = 0
        self.max_latency_s = 0.0
        self.timeouts_at: list[float] = []  # monotonic arrival of the diagnostics counting each state timeout
        self._waiting: dict[int, float] = {}  # seq -> arrival of a state not answered yet
        self._early: dict[int, float] = {}  # seq -> arrival of a command seen before its state
        self._subs = [session.declare_subscriber(keys.diagnostics, self._diagnostics)]
        if stamp:
            self._subs += [session.declare_subscriber(keys.state, on_network_thread(self._state)),
                           session.declare_subscriber(keys.command, on_network_thread(self._command))]

    def _diagnostics(self, sample) -> None:
        d = decode(sample.payload.to_bytes(), Diagnostics)
        with self._lock:
            raised, self.last = flags_raised(self.last, d), d
            if self.recording:
                self.flags.update(raised)
                self.max_loop_p99_us = max(self.max_loop_p99_us, d.loop_us_p99)
                self.timeouts_at += [time.monotonic()] * raised.get("state_timeout", 0)

    def _state(self, sample) -> None:
        t = time.perf_counter()
        if not self.recording:
            return
        seq = decode(sample.payload.to_bytes(), JointState).seq
        with self._lock:
            self.states += 1
            if self._early.pop(seq, None) is not None:
                self.answered += 1
            else:
                self._waiting[seq] = t
                self._bound(self._waiting)

    def _command(self, sample) -> None:
        t = time.perf_counter()
        seq = decode(sample.payload.to_bytes(), TorqueCommand).seq
        with self._lock:
            start = self._waiting.pop(seq, None)
            if start is not None:
                self.answered += 1
                self.max_latency_s = max(self.max_latency_s, t - start)
            elif self.recording:
                self._early[seq] = t
                self._bound(self._early)

    @staticmethod
    def _bound(unmatched: dict) -> None:
        """Forget the oldest half of 10,000 unmatched seqs (never matched: lost)."""
        if len(unmatched) > 10000:
            for old in sorted(unmatched)[:5000]:
                del unmatched[old]

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()


class Burst(threading.Thread):
    """API requests against one config_api: a burst of reads, invalid assemblies and trajectories."""

    def __init__(self, api: str, token: str, stop: threading.Event):
        super().__init__(daemon=True)
        self.api, self.stop = api, stop
        self.headers = {"Authorization": f"Bearer {token}"}
        self.codes: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
        self.latency_s: dict[str, list[float]] = collections.defaultdict(list)

    def _request(self, client: httpx.Client, kind: str, method: str, path: str, body=None) -> None:
        start = time.perf_counter()
        try:
            code = str(client.request(method, f"{self.api}{path}", json=body, headers=self.headers).status_code)
        except httpx.HTTPError as e:
            code = type(e).__name__
        self.codes[kind][code] += 1
        self.latency_s[kind].append(time.perf_counter() - start)

    def run(self) -> None:
        invalid = [{"name": "broken", "modules": "not a list"}, {"name": "x" * 5000}, {"library": 3},
                   {**assembly_body("paper-1", SCENARIO), "settings": {"rate_hz": -1.0}}]
        k = 0
        with httpx.Client(timeout=10.0) as client:
            while not self.stop.wait(BURST_PERIOD_S):
                for _ in range(5):
                    self._request(client, "get_deployment", "GET", "/deployment")
                self._request(client, "post_invalid_assembly", "POST", "/assemblies", invalid[k % len(invalid)])
                if k % 20 == 0:  # a trajectory restart once a second
                    self._request(client, "post_trajectory", "POST", "/trajectory", {"kind": "named", "name": "paper"})
                k += 1

    def summary(self) -> dict:
        return {kind: {"requests": sum(codes.values()), "status": dict(codes),
                       "latency_ms_p99": float(np.percentile(self.latency_s[kind], 99) * 1e3)}
                for kind, codes in self.codes.items()}


def _wait(predicate, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise RuntimeError(f"soak: {what} not reached within {timeout_s} s")
        time.sleep(0.05)


def soak(seconds: float, workdir: Path, watchdog_periods: int | None = None) -> dict:
    token = secrets.token_urlsafe(24)
    port = free_port()
    env = {**os.environ, "MRRCTL_ZENOH_PORT": str(port), "PYTHONUNBUFFERED": "1", "MRRCTL_TOKEN": token}
    env.pop("MRRCTL_ZENOH_CONFIG", None)
    bodies = {robot: assembly_body(assembly, SCENARIO, watchdog_periods) for robot, assembly in ROBOTS}
    settings = [ControlSettings.from_dict(body["settings"], f"soak {robot}") for robot, body in bodies.items()]
    watchdog_s = min(c.watchdog_periods / c.rate_hz for c in settings)  # the shortest of the two robots'
    api_ports = {robot: free_port() for robot, _ in ROBOTS}
    apis = {robot: f"http://127.0.0.1:{p}" for robot, p in api_ports.items()}
    services = {robot: stack_services(robot, "realtime", api_port, workdir / f"{robot}.sqlite3")
                for robot, api_port in api_ports.items()}
    with realtime_threads(highest_rt_priority(services[ROBOTS[0][0]])):  # robot A's stamps keep pace
        session = open_session(port=port)
    out = io.StringIO()
    stacks, watches, probe = [], {}, None
    stop = threading.Event()
    try:
        for robot, _ in ROBOTS:
            stack = Stack(services[robot], env=env, out=out, colour=False,
                          session=session)
            stack.start()
            stacks.append((robot, stack))
            watches[robot] = Watch(session, robot, stamp=robot == ROBOTS[0][0])
        headers = {"Authorization": f"Bearer {token}"}
        for robot, _ in ROBOTS:
            answer = httpx.post(f"{apis[robot]}/assemblies", json=bodies[robot], headers=headers, timeout=60.0)
            deployment_id = answer.raise_for_status().json()["deployment_id"]
            _wait(lambda: (d := watches[robot].last) is not None and d.deployment_id == deployment_id
                  and d.mode == "hold", 120.0, f"{robot} holding {deployment_id}")
            httpx.post(f"{apis[robot]}/trajectory", json={"kind": "named", "name": "paper"}, headers=headers,
                       timeout=10.0).raise_for_status()
        time.sleep(WARMUP_S)
        pids = {f"{robot}/{r.spec.name}": r.process.pid for robot, stack in stacks for r in stack.services}
        rss_start = {name: rss_mb(pid) for name, pid in pids.items()}
        before = {robot: w.last for robot, w in watches.items()}
        probe = StallProbe(highest_rt_priority(services[ROBOTS[0][0]]))
        for w in watches.values():
            w.recording = True
        burst = Burst(apis[ROBOTS[0][0]], token, stop)
        burst.start()
        time.sleep(seconds)
        stop.set()
        burst.join(15.0)
        time.sleep(0.2)
        for w in watches.values():
            w.recording = False
        probe.stop()
        after = {robot: w.last for robot, w in watches.items()}
        rss_end = {name: rss_mb(pid) for name, pid in pids.items()}
        alive = {name: rss_end[name] is not None for name in pids}
    finally:
        stop.set()
        if probe is not None:
            probe.stop()
        for w in watches.values():
            w.close()
        for _, stack in reversed(stacks):
            stack.stop()
        close_session(session)
    robots = {}
    for robot, _ in ROBOTS:
        a, b, w = after[robot], before[robot], watches[robot]
        cycles = a.cycles - b.cycles
        r = {"deployment_id": a.deployment_id, "mode": a.mode, "cycles": cycles,
             "missed_deadlines": a.missed_deadlines - b.missed_deadlines,
             "missed_fraction": (a.missed_deadlines - b.missed_deadlines) / max(cycles, 1),
             "controller_loop_us_p99_max": w.max_loop_p99_us, "dropped": a.dropped, "flags_seen": dict(w.flags),
             "state_timeouts": len(w.timeouts_at),
             "state_timeouts_after_host_stall": sum(probe.stalled_before(t, STALL_WINDOW_S, watchdog_s / 2)
                                                    for t in w.timeouts_at)}
        if w.states:
            # states the controller passed over on purpose (a newer one was waiting after a stall)
            skipped = a.dropped.get("skipped", 0) - b.dropped.get("skipped", 0)
            lost = w.states - w.answered
            r.update(states=w.states, lost_commands=lost, lost_fraction=lost / w.states, skipped=skipped,
                     lost_in_transport_fraction=max(0, lost - skipped) / w.states,
                     state_to_command_ms_max=w.max_latency_s * 1e3)
        robots[robot] = r
    memory = {name: {"rss_mb_start": rss_start[name], "rss_mb_end": rss_end[name],
                     "growth_mb": None if rss_end[name] is None else rss_end[name] - rss_start[name]}
              for name in pids}
    healthy = (all(alive.values()) and all(r["flags_seen"].get("state_timeout", 0) == 0 for r in robots.values())
               and all(r.get("lost_in_transport_fraction", 0.0) < LOST_FRACTION for r in robots.values())
               and all(m["growth_mb"] is not None and m["growth_mb"] < RSS_GROWTH_MB for m in memory.values()))
    return {"seconds": seconds, "watchdog_ms": watchdog_s * 1e3, "robots": robots, "memory": memory,
            "host_stalls": probe.summary(watchdog_s), "api": burst.summary(), "alive": alive,
            "healthy": healthy,
            "limits": {"rss_growth_mb": RSS_GROWTH_MB, "lost_in_transport_fraction": LOST_FRACTION},
            "cpus": os.cpu_count()}


def run(args) -> dict:
    if not args.minutes > 0:
        raise InputError("--minutes", f"must be positive, got {args.minutes}")
    if args.watchdog_periods is not None and not args.watchdog_periods > 0:
        raise InputError("--watchdog-periods", f"must be a positive number of periods, got {args.watchdog_periods}")
    with tempfile.TemporaryDirectory(prefix="mrrctl-soak-") as tmp:
        return soak(args.minutes * 60.0, Path(tmp), args.watchdog_periods)
