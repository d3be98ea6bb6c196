"""The controller service: ``shared.cycle.ControlCycle`` on the bus (JointState in, TorqueCommand out).

What the controller decides is the cycle's; this shell only moves messages. The cycle thread answers
the states waiting in a ring; the builder thread reads each deployment (``shared.deployment``: its
shipped design, or one made here), prepares it and hands it over; the watchdog thread asks the cycle
when its watchdog is due; diagnostics go out at DIAGNOSTICS_HZ, and at once when the watchdog fires;
trajectory requests and setpoints arrive on Zenoh threads. Every call into the cycle holds one lock.
"""
from __future__ import annotations

import sys
import threading
import time

import zenoh

from services import bus
from services.runtime import LimitedLog, tune_for_latency
from shared.cycle import CLOCKS, ControlCycle, prepare
from shared.deployment import build_deployment, deployment_spec
from shared.errors import InputError
from shared.keys import robot_keys
from shared.messages import DeploymentMsg, JointState, ReferenceSetpoint, TrajectoryRequest, decode, encode
from shared.motion import scenario_trajectories

DIAGNOSTICS_HZ = 50.0
STATE_QUEUE = 64  # states kept for the cycle thread (a flood of invalid ones must not push out the valid one)
LIMITED_NOTES = frozenset({"deployment", "trajectory"})  # kinds of cycle notes that hostile input can repeat


def log(message: str) -> None:
    print(f"controller: {message}", file=sys.stderr, flush=True)


def add_arguments(parser) -> None:
    parser.add_argument("--robot", required=True, help="robot name: keys mrrctl/<robot>/...")
    parser.add_argument("--zenoh", metavar="CONFIG", help="Zenoh JSON5 config (path or deploy/zenoh name)")
    parser.add_argument("--clock", choices=CLOCKS, default="realtime",
                        help="the plant's clock; missed deadlines are counted in realtime only")


class ControllerService:
    def __init__(self, session: zenoh.Session, robot: str, clock: str = "realtime"):
        self.keys = robot_keys(robot)
        self.cycle = ControlCycle(scenario_trajectories(), clock)
        self.lock = threading.Lock()
        self.stop = threading.Event()
        self._log_limited = LimitedLog(log)
        self._sent = (None, b"")  # the last command and its encoding (a lockstep repeat is sent as it was)
        self._command_pub = session.declare_publisher(self.keys.command, express=True,
                                                      priority=zenoh.Priority.REAL_TIME)
        self._diagnostics_pub = session.declare_publisher(self.keys.diagnostics)
        self._deployments = bus.Mailbox()
        self._deployment_subs = bus.follow_deployments(session, self.keys, self._deployments)
        self._reference_sub = session.declare_subscriber(self.keys.reference, self._on_reference)
        self._trajectory_sub = session.declare_subscriber(self.keys.trajectory, self._on_trajectory)
        self._state_sub = session.declare_subscriber(self.keys.state, zenoh.handlers.RingChannel(STATE_QUEUE))
        threading.Thread(target=self._answer_states, name="control-cycle", daemon=True).start()  # ends at close
        self._token = session.liveliness().declare_token(self.keys.alive("controller"))

    def entities(self) -> tuple:
        """What this service declared on the session, subscribers first (for bus.close_session)."""
        return (self._state_sub, self._reference_sub, self._trajectory_sub, *self._deployment_subs, self._token,
                self._command_pub, self._diagnostics_pub)

    def _log_notes(self) -> None:
        """(caller holds the lock) What the cycle has to say, to the log."""
        for kind, text in self.cycle.notes:
            if kind in LIMITED_NOTES:
                self._log_limited(kind, text)
            else:
                log(text)
        self.cycle.notes.clear()

    def _answer_states(self) -> None:
        """The cycle thread: the states waiting -> one command, until the session closes."""
        while not self.stop.is_set():
            try:
                waiting = [self._state_sub.recv()]
            except zenoh.ZError:  # the session closed
                return
            while (sample := self._state_sub.try_recv()) is not None:
                waiting.append(sample)
            arrival = time.perf_counter()
            states, invalid = [], 0
            for sample in waiting:
                try:
                    states.append(decode(sample.payload.to_bytes(), JointState))
                except InputError:
                    invalid += 1
            with self.lock:
                if invalid:
                    self.cycle.drop("invalid", invalid)
                command = self.cycle.on_states(states, arrival)
                if command is not None:
                    if command is not self._sent[0]:
                        self._sent = (command, encode(command))
                    try:
                        self._command_pub.put(self._sent[1])
                    except zenoh.ZError:
                        return
                    self.cycle.sent(time.perf_counter() - arrival)
                if self.cycle.notes:
                    self._log_notes()

    def build(self, data: bytes) -> None:
        """Build a deployment off the loop; an invalid one is refused and the active one kept."""
        try:
            msg = decode(data, DeploymentMsg)
        except InputError as e:
            with self.lock:
                self.cycle.drop("deployment_invalid")
                self.cycle.flag("deployment_rejected")
            self._log_limited("deployment", f"deployment refused: {e}")
            return
        with self.lock:
            if not self.cycle.announce(msg):
                return  # a repeated publication (or the answer to our catch-up query)
        start = time.perf_counter()
        try:
            spec = deployment_spec(msg)
            ready = prepare(spec, build_deployment(spec))
        except Exception as e:  # InputError, or numerical failure of the design: keep the active one
            with self.lock:
                self.cycle.refuse(msg.id, str(e), time.perf_counter())
                self._log_notes()
            return
        with self.lock:
            self.cycle.deploy(ready)
        tune_for_latency()
        log(f"deployment {msg.id!r} built in {(time.perf_counter() - start) * 1e3:.0f} ms"
            f" ({'designed here' if spec.design is None else 'design received'})")

    def _build_loop(self) -> None:
        while not self.stop.is_set():
            data = self._deployments.take(timeout=0.1)
            if data is not None:
                self.build(data)

    def _watch_states(self) -> None:
        while not self.stop.is_set():
            with self.lock:  # published under the lock: no later diagnostics (without the flag) overtakes it
                tripped, wait = self.cycle.check_watchdog(time.perf_counter())
                if tripped:
                    self._diagnostics_pub.put(encode(self.cycle.diagnostics()))
                self._log_notes()
            self.stop.wait(wait)

    def _on_trajectory(self, sample) -> None:
        try:
            request = decode(sample.payload.to_bytes(), TrajectoryRequest)
            with self.lock:
                self.cycle.on_trajectory(request)
        except InputError as e:
            with self.lock:
                self.cycle.flag("trajectory_refused")
            self._log_limited("trajectory", f"trajectory request refused: {e}")

    def _on_reference(self, sample) -> None:
        try:
            setpoint = decode(sample.payload.to_bytes(), ReferenceSetpoint)
        except InputError:
            with self.lock:
                self.cycle.drop("reference_invalid")
                self.cycle.flag("reference_invalid")
            return
        with self.lock:
            self.cycle.on_reference(setpoint)

    def run(self) -> None:
        threads = [threading.Thread(target=self._build_loop, name="deployment-builder", daemon=True),
                   threading.Thread(target=self._watch_states, name="state-watchdog", daemon=True)]
        for t in threads:
            t.start()
        period = 1.0 / DIAGNOSTICS_HZ
        next_tick = time.monotonic()
        while not self.stop.wait(max(0.0, next_tick - time.monotonic())):
            next_tick += period
            with self.lock:
                self.cycle.switch()  # also when no state arrives (e.g. idle before the plant)
                self._diagnostics_pub.put(encode(self.cycle.diagnostics()))
                self._log_notes()
        for t in threads:
            t.join(1.0)


def run(args) -> int:
    """The service process: runs until SIGINT / SIGTERM, then closes its session and ends the process."""
    robot_keys(args.robot)  # a bad name fails before the session opens
    session = bus.open_session(args.zenoh)
    service = ControllerService(session, args.robot, args.clock)
    tune_for_latency()
    bus.stop_on_signals(service.stop)
    try:
        service.run()
    finally:
        service.stop.set()
        bus.close_session(session, *service.entities())
    bus.end_process(0)
