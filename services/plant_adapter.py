"""The plant side of the bus contract (docs/plant-contract.md), shared service infrastructure of every
plant: the MuJoCo simulator (services.plant_sim) and the robot adapters, ROS 2 and Franka (services.adapters).

``CommandGate`` (shared.runtime.safety) is the per-cycle state of a plant's command input, without I/O: which
commands are valid (seq echo, deployment id, joint count), the command watchdogs and the safe state,
and the torque guard (torque limits, the modules' torque-rate limit, a final finite / in-limit check).
``PlantAdapter`` puts a gate on the bus: one Zenoh session (services.bus), JointState publishing
with increasing seq, the deployment echo and the status, the TorqueCommand, DeploymentMsg and
ResumeRequest subscriptions, refusal counts, and the ``alive("plant")`` liveliness token. A robot
adapter adds only its robot's I/O and an ``accept(spec)`` hook for the deployments it can run.
Co-located (``networked=False``), the controller runs in the plant's process
(services.cycle_host.CycleHost): commands come in through ``offer`` and deployments through
``prepare`` (off the loop) and ``install`` (on the robot's loop thread), and the bus's command and
deployment keys are not subscribed to.
With MRRCTL_STAGES=1 the adapter times its stages (services/stages.py; PLANT_STAGES).
"""
from __future__ import annotations

import json
import sys
import threading
import time
from dataclasses import dataclass, replace
from typing import Any, Callable

import numpy as np
import zenoh

from services import stages
from services.bus import Mailbox, close_session, follow_deployments, on_network_thread, open_session
from services.runtime import LimitedLog, background_thread
from shared.core.errors import InputError
from shared.runtime.deployment import DeploymentSpec, deployment_spec
from shared.runtime.safety import DEFAULT_WATCHDOG_PERIODS, CommandGate, PlantDeployment
from shared.runtime.safety import plant_deployment as deployment_of
from shared.wire.keys import robot_keys
from shared.wire.messages import DeploymentMsg, JointState, ResumeRequest, TorqueCommand, decode, encode

DEPLOYMENT_POLL_S = 0.2  # the deployment worker checks this often whether the adapter closed
# wake: command put -> its callback runs; decode; guard: the gate's checks; tick_late: a wall-clock
# period's wake-up after its due time; step: the robot's own period (MuJoCo step, robot I/O);
# encode and put: the state's
PLANT_STAGES = ("wake", "decode", "guard", "tick_late", "step", "encode", "put")


def log_stderr(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


@dataclass(frozen=True)
class Accepted:
    """What ``accept`` may answer instead of a bare context: the context, whether the robot starts
    afresh with this deployment (``restart``: a simulator rebuilt at rest, no hand-over from the
    previous deployment) and the deployment's own watchdog (periods; None: the adapter's)."""

    context: Any = None
    restart: bool = False
    watchdog_periods: int | None = None


def plant_deployment(msg: DeploymentMsg, accept: Callable[[DeploymentSpec], Any]) -> PlantDeployment:
    """The deployment ``msg`` as a plant runs it: parsed and its model built once
    (``shared.runtime.deployment.deployment_spec``), then ``accept(spec)`` says whether this robot can run it:
    it returns the adapter's context (or an ``Accepted``) or raises InputError saying why not."""
    return accepted_deployment(deployment_spec(msg), accept)


def accepted_deployment(spec: DeploymentSpec, accept: Callable[[DeploymentSpec], Any]) -> PlantDeployment:
    """``spec`` as a plant runs it, if ``accept(spec)`` takes it (see ``plant_deployment``)."""
    answer = accept(spec)
    if not isinstance(answer, Accepted):
        answer = Accepted(answer)
    return deployment_of(spec, answer.context, restart=answer.restart, watchdog_periods=answer.watchdog_periods)


class PlantAdapter:
    """One plant on the bus. The robot side calls ``publish_state`` once per control period (or
    ``republish`` to send the latest state again), then applies ``torque()`` (or gets each valid
    command at once through ``on_torque(tau, context)``, on the Zenoh thread that received it, with
    ``lock`` held) and, in the safe state, brakes or holds (``hold_torque``).

    ``accept(spec: DeploymentSpec)`` decides whether this robot can run a deployment (raise InputError
    with the reason, or return a context kept with the deployment, or an ``Accepted``). Deployments are
    built on a worker thread; a refused one is logged and the plant keeps its current one.

    ``lock`` (reentrant) guards the gate and the latest state; a robot side holding it across a
    read-step-publish sees no deployment switch, resume or command in between.
    """

    def __init__(self, robot: str, *, accept: Callable[[DeploymentSpec], Any] | None = None,
                 on_torque: Callable[[np.ndarray, Any], None] | None = None,
                 watchdog_periods: int = DEFAULT_WATCHDOG_PERIODS, limit_rate: bool = True, networked: bool = True,
                 zenoh_config=None, zenoh_port: int | None = None, log: Callable[[str], None] = log_stderr):
        self.keys = robot_keys(robot)
        self.gate = CommandGate(watchdog_periods, limit_rate)
        self._accept = accept or (lambda spec: None)
        self._on_torque = on_torque
        self._log = log
        self._log_refusal = LimitedLog(log)  # hostile deployments must not flood the log
        self.lock = threading.RLock()
        self._seq = 0
        self._last: JointState | None = None  # the latest state published, and its encoding
        self._last_bytes = b""
        self.last_publish = 0.0  # monotonic time of the latest (re)publication
        self._reported: set[str] = set()  # kinds of problem logged once already
        self._logged_drops: dict[str, int] = {}
        self._closed = threading.Event()
        self.installed = threading.Event()  # set at each deployment switch (a robot loop waiting on it wakes)
        self.times = stages.StageTimes(PLANT_STAGES) if stages.enabled() else None
        self.session = open_session(zenoh_config, zenoh_port)
        k = self.keys
        self._state_pub = self.session.declare_publisher(k.state, express=True, priority=zenoh.Priority.REAL_TIME)
        self._resume_sub = self.session.declare_subscriber(k.resume, self._resume_arrived)
        self._inputs: tuple = ()
        if networked:
            # commands are checked (and, with on_torque, applied) on the receiving thread: no hand-off
            self._deployments = Mailbox()
            self._inputs = (self.session.declare_subscriber(k.command, on_network_thread(self._command_arrived)),
                            *follow_deployments(self.session, k, self._deployments))
            background_thread(self._build_deployments, f"plant-{robot}-deployments")
        self._stages = stages.serve(self.session, k.stages("plant"), self.times) if self.times else None
        self._token = self.session.liveliness().declare_token(k.alive("plant"))

    # --- robot side -------------------------------------------------------------------------------
    def publish_state(self, q, qd, time_s: float) -> int:
        """Publish one JointState (the next seq, the deployment echo, the status); this is one
        control period for the watchdog. Returns the seq."""
        q, qd = np.asarray(q, dtype=float), np.asarray(qd, dtype=float)
        if q.ndim != 1 or q.shape != qd.shape or not q.size:
            raise InputError("plant state", f"q and qd must be vectors of one length, got {q.shape} and {qd.shape}")
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(qd)) and np.isfinite(time_s)):
            raise InputError("plant state", "q, qd and time must be finite")
        with self.lock:
            dof = self.gate.dof
            if dof is not None and q.shape != (dof,):
                raise InputError("plant state", f"{q.size} joints, the deployment {self.gate.deployment.id!r} "
                                                f"has {dof}")
            self._seq += 1
            tripped = self.gate.state_published(self._seq)
            self._last = JointState(self._seq, float(time_s), q, qd, self.gate.echo_id, self.gate.status)
            if self.times is None:
                self._send(encode(self._last))  # under the lock: the states go out in seq order
            else:
                start = time.perf_counter()
                data = encode(self._last)
                encoded = time.perf_counter()
                self._send(data)
                self.times.record("encode", encoded - start)
                self.times.record("put", time.perf_counter() - encoded)
            if tripped:
                self._log_trip(tripped)
            return self._seq

    def republish(self) -> int | None:
        """Send the latest state again (same seq, q, qd and time: not a control period) with the
        current deployment echo and status; for late joiners, lost samples, a relabel or a resume.
        Its seq, or None if there is none of the current deployment's joint count."""
        with self.lock:
            s = self._last
            if s is None or (self.gate.dof is not None and s.q.size != self.gate.dof):
                return None
            if self.state_outdated:
                self._last = replace(s, deployment_id=self.gate.echo_id, status=self.gate.status)
                self._last_bytes = b""
            self._send(self._last_bytes or encode(self._last))
            return self._last.seq

    @property
    def last_state(self) -> JointState | None:
        """The latest state published (or re-published)."""
        with self.lock:
            return self._last

    @property
    def state_outdated(self) -> bool:
        """The latest state published carries another deployment echo or status than the plant's now."""
        with self.lock:
            s = self._last
            return s is not None and (s.deployment_id, s.status) != (self.gate.echo_id, self.gate.status)

    def torque(self) -> np.ndarray | None:
        with self.lock:
            return self.gate.torque()

    def hold_torque(self, q, qd) -> np.ndarray:
        with self.lock:
            return self.gate.hold_torque(q, qd)

    def wall_clock_watchdog(self, min_s: float = 0.0, now: float | None = None) -> str | None:
        """The gate's wall-clock watchdog at ``now`` (default: time.monotonic(), the clock commands
        are stamped with); logs and returns the trip reason if it fires."""
        with self.lock:
            tripped = self.gate.wall_clock_watchdog(time.monotonic() if now is None else now, min_s)
            if tripped:
                self._log_trip(tripped)
            return tripped

    def resume(self, reason: str = "") -> bool:
        """The operator's explicit resume (also a ResumeRequest on the bus): safe state -> waiting."""
        with self.lock:
            resumed = self.gate.resume()
        if resumed:
            self._log(f"plant {self.keys.robot}: resumed from the safe state by the operator "
                      f"({reason or 'no reason given'})")
        return resumed

    def deploy(self, msg: DeploymentMsg) -> PlantDeployment | None:
        """Run ``msg`` (what the worker does with every deployment received): None if it is the one
        running already (no resume: that needs a new id); InputError if it cannot be run."""
        current = self.deployment
        if current is not None and current.id == msg.id:
            return None
        return self.install(self.prepare(deployment_spec(msg)))

    def prepare(self, spec: DeploymentSpec) -> PlantDeployment:
        """The deployment ``spec`` (read once by the caller) as this robot runs it, built without the
        lock (a simulator's rebuild); InputError if this robot cannot run it."""
        return accepted_deployment(spec, self._accept)

    def install(self, deployment: PlantDeployment) -> PlantDeployment:
        """Switch the gate to a prepared deployment."""
        with self.lock:
            self.gate.deploy(deployment)
        self.installed.set()
        self._log(f"plant {self.keys.robot}: deployment {deployment.id!r} accepted "
                  f"({deployment.model.dof} joints, {1.0 / deployment.period_s:g} Hz)")
        return deployment

    @property
    def mode(self) -> str:
        with self.lock:
            return self.gate.mode

    @property
    def deployment(self) -> PlantDeployment | None:
        """The current deployment (one attribute read: no lock, so that a deployment being prepared
        does not wait for a robot loop that holds the lock)."""
        return self.gate.deployment

    def status(self) -> dict:
        with self.lock:
            g = self.gate
            return {"mode": g.mode, "deployment_id": g.deployment.id if g.deployment else "", "seq": self._seq,
                    "dropped": dict(g.dropped), "trips": g.trips, "trip_reason": g.trip_reason}

    def report(self, kind: str, text: str) -> None:
        """Log ``text`` the first time a problem of this ``kind`` occurs."""
        with self.lock:
            first = kind not in self._reported
            self._reported.add(kind)
        if first:
            self._log(f"plant {self.keys.robot}: {text}")

    def log_dropped(self) -> None:
        """Log the refused-command counts by reason (JSON) if they changed since the last call."""
        with self.lock:
            dropped = dict(self.gate.dropped)
        if dropped != self._logged_drops:
            self._logged_drops = dropped
            self._log(f"plant {self.keys.robot}: refused commands: {json.dumps(dropped, sort_keys=True)}")

    def close(self, *entities) -> None:
        """Undeclare the adapter's own ``entities`` (its subscribers first) and this plant's, and close
        the session."""
        self._closed.set()
        close_session(self.session, *entities, *self._inputs, self._resume_sub,
                      *((self._stages,) if self._stages else ()), self._token, self._state_pub)

    # --- bus side -----------------------------------------------------------------------------
    def _send(self, data: bytes) -> None:
        self._last_bytes = data
        self._state_pub.put(data, attachment=stages.stamp() if self.times is not None else None)  # the receiver's wake
        self.last_publish = time.monotonic()

    def _log_trip(self, reason: str) -> None:
        self._log(f"plant {self.keys.robot}: safe state: {reason}; resumes on a fresh deployment "
                  "or `mrrctl resume`")

    def _command_arrived(self, sample: zenoh.Sample) -> None:
        now = time.monotonic()
        try:
            cmd = decode(sample.payload.to_bytes(), TorqueCommand)
        except InputError as e:
            with self.lock:
                self.gate.reject("invalid")
            self.report("invalid", f"command refused: {e}")
            return
        if self.times is not None:  # monotonic and perf_counter: one clock on Linux
            self.times.record("decode", time.perf_counter() - now)
            sent = stages.sent_at(sample)
            if sent is not None:
                self.times.record("wake", now - sent)
        self.offer(cmd, now)

    def offer(self, cmd: TorqueCommand, now: float) -> str | None:
        """A command (from the bus, or from a co-located controller): applied if valid (and given to
        ``on_torque``), else refused, counted and the first of its kind logged; the refusal reason."""
        with self.lock:
            start = time.perf_counter() if self.times is not None else 0.0
            tau, reason = self.gate.offer(cmd, now)
            if self.times is not None:
                self.times.record("guard", time.perf_counter() - start)
            if reason is None and self._on_torque is not None:
                self._on_torque(tau, self.gate.deployment.context)
        if reason is not None:
            self.report(reason, f"command seq {cmd.seq} refused: {reason} (later ones are only counted)")
        return reason

    def _resume_arrived(self, sample: zenoh.Sample) -> None:
        try:
            request = decode(sample.payload.to_bytes(), ResumeRequest)
        except InputError as e:
            self.report("invalid resume", f"resume request refused: {e}")
            return
        self.resume(request.reason)

    def _build_deployments(self) -> None:
        """Worker: the deployments published (and the current one, from config_api); the latest wins."""
        while not self._closed.is_set():
            data = self._deployments.take(timeout=DEPLOYMENT_POLL_S)
            if data is None:
                continue
            try:
                self.deploy(decode(data, DeploymentMsg))
            except InputError as e:
                current = self.deployment
                self._log_refusal(e.where, f"plant {self.keys.robot}: deployment refused, keeping "
                                           f"{current.id if current else ''!r}: {e}")
