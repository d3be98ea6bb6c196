"""The controller's message handling around one ``shared.runtime.cycle.ControlCycle``, on a given session: used
by the controller service (states from the bus, loop.py) and by a co-located plant (states handed
over in-process, one call per cycle: services.plant_sim, services.adapters.franka).

``answer`` runs one cycle and publishes its command (observers and recorders see it in both modes).
Everything else reaches the cycle through an inbox that the thread running the cycles empties at the
start of each: trajectory requests and setpoints (decoded on their Zenoh threads), and deployments
(read by the builder thread: ``shared.runtime.deployment``, its shipped design or one made here, prepared
off the loop, and for a co-located plant its side prepared too). So no other thread waits for the
lock of a cycle thread that runs flat out (a co-located lockstep plant), and the cycle's inputs
change only at cycle boundaries. While no cycle runs, the diagnostics thread empties the inbox
(networked only: a co-located plant's loop does, with ``poll``). The watchdog thread asks the cycle
when its watchdog is due; diagnostics go out at DIAGNOSTICS_HZ from the cycle's thread after a
command is out (no second thread competing for the GIL during a cycle), from the diagnostics thread
while no cycle runs, and at once when the watchdog fires. Every call into the cycle holds ``lock``.
"""
from __future__ import annotations

import collections
import queue
import sys
import threading
import time
from typing import Callable, Protocol, Sequence

import zenoh

from services import bus, stages
from services.runtime import LimitedLog, background_thread, tune_for_latency
from shared.core.errors import InputError
from shared.runtime.cycle import ControlCycle, prepare
from shared.runtime.deployment import DeploymentSpec, build_deployment, deployment_spec
from shared.runtime.motion import prepare_named, scenario_trajectories
from shared.wire.keys import robot_keys
from shared.wire.messages import (DeploymentMsg, JointState, ReferenceSetpoint, TorqueCommand, TrajectoryRequest,
                                  decode, encode)

DIAGNOSTICS_HZ = 50.0
MAX_PENDING_REQUESTS = 64  # motion requests waiting for the preparing thread; more are refused
LIMITED_NOTES = frozenset({"deployment", "trajectory"})  # kinds of cycle notes that hostile input can repeat
# wake: state put -> the cycle thread holds it; decode; step: reference and controller step; guard:
# the final check; encode and put: the command's; cycle: states in hand -> command encoded (decode to
# encode; co-located there is no decode); answer and answer_cpu: the wall and the thread CPU time from
# the states decoded to the command put (equal: nothing took the CPU from the cycle meanwhile)
CYCLE_PARTS = ("decode", "step", "guard", "encode")  # the stages the ``cycle`` span covers
SPAN_STAGES = ("cycle", "answer", "answer_cpu")  # figures that span stages
CONTROLLER_STAGES = ("wake", *CYCLE_PARTS, "put", *SPAN_STAGES)


def log(message: str) -> None:
    print(f"controller: {message}", file=sys.stderr, flush=True)


class Plant(Protocol):
    """A co-located plant's deployment input (services.plant_adapter.PlantAdapter)."""

    def prepare(self, spec: DeploymentSpec): ...  # off the loop; InputError: this robot cannot run it

    def install(self, deployment) -> object: ...  # on the loop thread, at the cycle's switch


class CycleHost:
    """One ControlCycle on ``session`` under robot ``robot``'s keys. ``plant``: a co-located plant,
    whose side of each deployment is prepared with the controller's and installed as the cycle
    takes the deployment over (a deployment it refuses is not run)."""

    def __init__(self, session: zenoh.Session, robot: str, clock: str = "realtime", *,
                 plant: Plant | None = None, log: Callable[[str], None] = log):
        self.keys = robot_keys(robot)
        self.times = stages.StageTimes(CONTROLLER_STAGES) if stages.enabled() else None
        self.cycle = ControlCycle(scenario_trajectories(), clock, timer=time.perf_counter if self.times else None)
        self.lock = threading.Lock()
        self.stop = threading.Event()
        self._plant = plant
        self._log = log
        self._inbox: collections.deque[Callable[[], None]] = collections.deque()  # applied under the lock
        self._built_id: str | None = None  # the last deployment handed to the cycle (a repeat is not rebuilt)
        self._log_limited = LimitedLog(log)
        self._sent = (None, b"")  # the last command and its encoding (a lockstep repeat is sent as it was)
        self._diagnostics_period = 1.0 / DIAGNOSTICS_HZ
        self._next_diagnostics = 0.0  # perf_counter time the next diagnostics are due
        self._threads: list[threading.Thread] = []
        self._posted = threading.Event()  # something was posted: the diagnostics thread looks (when idle)
        self._command_pub = session.declare_publisher(self.keys.command, express=True,
                                                      priority=zenoh.Priority.REAL_TIME)
        self._diagnostics_pub = session.declare_publisher(self.keys.diagnostics)
        self._deployments = bus.Mailbox()
        self._requests: queue.Queue[TrajectoryRequest] = queue.Queue(MAX_PENDING_REQUESTS)
        self._subscribers = (session.declare_subscriber(self.keys.reference, self._on_reference),
                             session.declare_subscriber(self.keys.trajectory, self._on_trajectory),
                             *bus.follow_deployments(session, self.keys, self._deployments))
        self._stages = stages.serve(session, self.keys.stages("controller"), self.times) if self.times else None
        self._token = session.liveliness().declare_token(self.keys.alive("controller"))

    def entities(self) -> tuple:
        """What this host declared on the session, subscribers first (for bus.close_session)."""
        return (*self._subscribers, *((self._stages,) if self._stages else ()), self._token, self._command_pub,
                self._diagnostics_pub)

    # -- the cycle -----------------------------------------------------------------------------
    def answer(self, states: Sequence[JointState], arrival: float, invalid: int = 0) -> TorqueCommand | None:
        """One cycle for the states waiting (arrived at perf_counter ``arrival``; ``invalid`` more
        could not be decoded): the command, published, or None."""
        times = self.times
        entered, entered_cpu = (time.perf_counter(), time.thread_time()) if times is not None else (0.0, 0.0)
        with self.lock:
            self._apply_inbox()
            if invalid:
                self.cycle.drop("invalid", invalid)
            command = self.cycle.on_states(states, arrival)
            if command is not None:
                stepped = time.perf_counter()
                if command is not self._sent[0]:
                    self._sent = (command, encode(command))
                encoded = time.perf_counter()
                try:
                    self._command_pub.put(self._sent[1], attachment=stages.stamp() if times else None)
                except zenoh.ZError:  # the session closed
                    self.stop.set()
                    return None
                done = time.perf_counter()
                self.cycle.sent(done - arrival)
                if times is not None:
                    times.record("step", self.cycle.step_s)
                    times.record("guard", self.cycle.guard_s)
                    times.record("encode", encoded - stepped)
                    times.record("put", done - encoded)
                    times.record("cycle", encoded - arrival)
                    times.record("answer", done - entered)
                    times.record("answer_cpu", time.thread_time() - entered_cpu)
                if done >= self._next_diagnostics:  # in the slack after the command
                    self._publish_diagnostics(done)
            if self.cycle.notes:
                self._log_notes()
        return command

    def poll(self) -> None:
        """Apply what arrived, without a cycle (a co-located plant's loop while it has no states)."""
        with self.lock:
            self._apply_inbox()
            if self.cycle.notes:
                self._log_notes()

    def _apply_inbox(self) -> None:
        """(caller holds the lock)"""
        inbox = self._inbox
        while inbox:
            inbox.popleft()()

    def _publish_diagnostics(self, now: float) -> None:
        """(caller holds the lock)"""
        self._next_diagnostics = now + self._diagnostics_period
        self._diagnostics_pub.put(encode(self.cycle.diagnostics()))

    def _log_notes(self) -> None:
        """(caller holds the lock) What the cycle has to say, to the log."""
        for kind, text in self.cycle.notes:
            if kind in LIMITED_NOTES:
                self._log_limited(kind, text)
            else:
                self._log(text)
        self.cycle.notes.clear()

    # -- deployments ---------------------------------------------------------------------------
    def build(self, data: bytes) -> None:
        """Build a deployment off the loop; an invalid one is refused and the active one kept."""
        try:
            msg = decode(data, DeploymentMsg)
        except InputError as e:
            self._post(lambda: (self.cycle.drop("deployment_invalid"), self.cycle.flag("deployment_rejected")))
            self._log_limited("deployment", f"deployment refused: {e}")
            return
        if msg.id == self._built_id:
            return  # a repeated publication (or the answer to our catch-up query)
        self._post(lambda: self.cycle.announce(msg))
        start = time.perf_counter()
        try:
            spec = deployment_spec(msg)
            ready = prepare(spec, build_deployment(spec))
            plant_side = self._plant.prepare(spec) if self._plant is not None else None
        except Exception as e:  # InputError, or numerical failure of the design: keep the active one
            reason = str(e)
            self._post(lambda: self.cycle.refuse(msg.id, reason, time.perf_counter()))
            return

        def take_over() -> None:
            if plant_side is not None:
                self._plant.install(plant_side)
            self.cycle.deploy(ready)

        self._built_id = msg.id
        self._post(take_over)
        tune_for_latency()
        self._log(f"deployment {msg.id!r} built in {(time.perf_counter() - start) * 1e3:.0f} ms"
                  f" ({'designed here' if spec.design is None else 'design received'})")

    def _post(self, apply: Callable[[], object]) -> None:
        """Hand ``apply`` to the thread running the cycles (see the module docstring)."""
        self._inbox.append(apply)
        self._posted.set()

    def _build_loop(self) -> None:
        while not self.stop.is_set():
            data = self._deployments.take(timeout=0.1)
            if data is not None:
                self.build(data)

    # -- timers --------------------------------------------------------------------------------
    def _watch_states(self) -> None:
        while not self.stop.is_set():
            with self.lock:
                tripped, wait = self.cycle.check_watchdog(time.perf_counter())
                if tripped:
                    self._publish_diagnostics(time.perf_counter())
                self._log_notes()
            self.stop.wait(wait)

    def _idle_diagnostics(self) -> None:
        """While no cycle runs (e.g. idle before the plant, or in fault): diagnostics, the inbox
        (networked: see the module docstring) and the switch to a deployment handed over then."""
        while not self.stop.is_set():
            self._posted.wait(self._diagnostics_period)
            self._posted.clear()
            with self.lock:
                now = time.perf_counter()
                if now >= self._next_diagnostics + self._diagnostics_period:
                    if self._plant is None:
                        self._apply_inbox()
                    self.cycle.switch()
                    self._publish_diagnostics(now)
                    self._log_notes()

    def start(self) -> None:
        """The builder (off SCHED_FIFO), watchdog and diagnostics threads (they end when ``stop`` is set)."""
        self._threads.append(background_thread(self._build_loop, "deployment-builder"))
        self._threads.append(background_thread(self._prepare_loop, "trajectory-prepare"))
        for target, name in ((self._watch_states, "state-watchdog"), (self._idle_diagnostics, "diagnostics")):
            thread = threading.Thread(target=target, name=name, daemon=True)
            thread.start()
            self._threads.append(thread)

    def join(self) -> None:
        """Set ``stop`` and wait for the threads."""
        self.stop.set()
        for thread in self._threads:
            thread.join(1.0)

    # -- inputs from Zenoh threads -------------------------------------------------------------
    def _on_trajectory(self, sample) -> None:
        try:
            request = decode(sample.payload.to_bytes(), TrajectoryRequest)
        except InputError as e:
            self._post(lambda: self.cycle.flag("trajectory_refused"))
            self._log_limited("trajectory", f"trajectory request refused: {e}")
            return
        try:
            self._requests.put_nowait(request)  # in order, through the preparing thread
        except queue.Full:
            self._post(lambda: self.cycle.flag("trajectory_refused"))
            self._log_limited("trajectory", f"trajectory request refused: more than {MAX_PENDING_REQUESTS} waiting")

    def _prepare_loop(self) -> None:
        """Each motion request in turn to the cycle, a named trajectory's costly part (the excitation's
        optimisation, cached per model) made first, off the loop."""
        while not self.stop.is_set():
            try:
                request = self._requests.get(timeout=0.1)
            except queue.Empty:
                continue
            active = self.cycle.active
            if request.kind == "named" and active is not None:
                prepare_named(request.name, active.model, self.cycle.named)
            self._post(lambda: self._trajectory(request))

    def _trajectory(self, request: TrajectoryRequest) -> None:
        """(caller holds the lock)"""
        try:
            self.cycle.on_trajectory(request)
        except InputError as e:  # flagged by the cycle
            self._log_limited("trajectory", f"trajectory request refused: {e}")

    def _on_reference(self, sample) -> None:
        try:
            setpoint = decode(sample.payload.to_bytes(), ReferenceSetpoint)
        except InputError:
            self._post(lambda: (self.cycle.drop("reference_invalid"), self.cycle.flag("reference_invalid")))
            return
        self._post(lambda: self.cycle.on_reference(setpoint))
