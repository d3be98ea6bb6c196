"""The simulated robot on the bus: ``shared.plant.Plant`` behind JointState / TorqueCommand.

``realtime``: every control period (wall clock) the latest command is applied (zero-order hold)
and the next state published; the physics waits (brakes on) until the first command for the
current robot arrives. ``lockstep``: the plant advances one period when the command answering
the current state arrives, and re-publishes that state every REPUBLISH_S while it waits.
A deployment whose assembly or plant spec differs from what runs rebuilds the plant at its rest
posture (the robot was reconfigured); otherwise the plant only relabels its deployment_id.

Commands pass the plant contract's ``CommandGate`` (services.adapters.base, shared with the real-robot
adapters): seq / deployment / joint-count checks (refusals counted by reason and logged every
DROP_LOG_S), the torque and torque-rate limits (the modules' limits.torque_rate, else the plant
spec's ``torque_rate_limit``), and the watchdog: no valid command for ``watchdog_periods`` control
periods (wall clock, in lockstep too) -> safe stop. In the safe state the stale command is no longer
applied; the plant advances at the wall-clock rate under the gate's hold torque u = g0(q) - D qd
(nominal gravity plus joint damping D = 0.5 tau_max / qd_max, rate-limited; D dt / M_ii stays below
0.5 for the shipped robots at 1 kHz: a stable brake), and its states carry status "safe_stop" and
deployment id "". A fresh deployment (a new id) or a ResumeRequest on ``Keys.resume`` leaves it.
"""
from __future__ import annotations

import json
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import zenoh

from services import bus
from shared.safety import CommandGate, PlantDeployment
from services.controller.loop import LimitedLog, tune_for_latency
from shared.assembly import Assembly, assembly_from_dict, load_assembly
from shared.control import ControlSettings
from shared.dynamics import pinocchio_model
from shared.errors import InputError
from shared.keys import robot_keys
from shared.messages import DeploymentMsg, JointState, ResumeRequest, TorqueCommand, decode, encode
from shared.model import build_model
from shared.plant import Plant, PlantSpec

CLOCKS = ("realtime", "lockstep")
REPUBLISH_S = 0.1  # lockstep: re-publish the waiting state this often (late joiners, lost samples)
# lockstep: the plant does not advance without a command, so no stale command is ever applied; the
# watchdog only has to notice a dead or hung controller, and must not latch on a scheduler stall of a
# loaded simulation machine: at least this long on the wall clock
LOCKSTEP_WATCHDOG_MIN_S = 0.5
MAX_LAG_PERIODS = 10  # realtime: when this far behind the wall clock, skip ahead instead of catching up
DROP_LOG_S = 1.0  # refused-command counts are logged at most this often, when they changed
STATUS = {"running": "ok", "waiting": "waiting", "idle": "waiting", "safe": "safe_stop"}  # gate mode -> wire


def log(message: str) -> None:
    print(f"plant_sim: {message}", file=sys.stderr, flush=True)


def add_arguments(parser) -> None:
    parser.add_argument("--robot", required=True, help="robot name: keys mrrctl/<robot>/...")
    parser.add_argument("--clock", choices=CLOCKS, default="realtime",
                        help="realtime: wall-clock paced; lockstep: one period per answered state")
    parser.add_argument("--zenoh", metavar="CONFIG", help="Zenoh JSON5 config (path or deploy/zenoh name)")
    parser.add_argument("--plant-spec", metavar="FILE", type=Path,
                        help="PlantSpec JSON used when a deployment carries no plant spec")
    parser.add_argument("--assembly", metavar="ASSEMBLY",
                        help="start with this robot (deployment_id '') instead of waiting for a deployment")


def gate_deployment(deployment_id: str, assembly: Assembly, spec: PlantSpec) -> PlantDeployment:
    """What the command gate needs of a deployment: the nominal model, with the spec's torque-rate
    limit on the joints whose module gives none."""
    model = build_model(assembly)
    limits = model.limits
    rate = np.where(np.isfinite(limits.torque_rate), limits.torque_rate, spec.torque_rate_limit)
    model = replace(model, limits=replace(limits, torque_rate=rate))
    return PlantDeployment(deployment_id, model, 1.0 / spec.rate_hz, pinocchio_model(model))


def load_plant_spec(path: Path | None) -> PlantSpec:
    if path is None:
        return PlantSpec()
    try:
        return PlantSpec.from_dict(json.loads(path.read_text()), f"plant spec {path.name}")
    except FileNotFoundError:
        raise InputError("--plant-spec", f"file not found: {path}") from None
    except json.JSONDecodeError as e:
        raise InputError(f"plant spec {path.name}", f"not valid JSON: {e}") from None


class PlantLoop:
    """One simulated robot on the bus. The plant and the gate are only touched under ``_lock``
    (the command callback runs on a Zenoh thread, the clock / deployments on the main thread)."""

    def __init__(self, session: zenoh.Session, robot: str, clock: str, default_spec: PlantSpec):
        if clock not in CLOCKS:
            raise InputError("--clock", f"must be one of {list(CLOCKS)}, got {clock!r}")
        self.keys = robot_keys(robot)
        self.clock = clock
        self.default_spec = default_spec
        self.stop = threading.Event()
        self._lock = threading.Lock()
        self.plant: Plant | None = None
        self._running = None  # (assembly dict, spec dict) of the plant, to spot reconfigurations
        self.gate = CommandGate(default_spec.watchdog_periods)
        self.seq = 0
        self._last: JointState | None = None  # the latest state, and its encoding
        self._last_state = b""
        self._last_publish = 0.0
        self._last_command = 0.0  # monotonic time of the last valid command (the lockstep watchdog)
        self._logged_drops: dict[str, int] = {}
        self._log_refusal = LimitedLog(log)
        self._state_pub = session.declare_publisher(self.keys.state, express=True, priority=zenoh.Priority.REAL_TIME)
        self._deployments = bus.Mailbox()
        self._deployment_subs = bus.follow_deployments(session, self.keys, self._deployments)
        # Lockstep steps the plant inside the command callback: one thread hand-off less per cycle
        # (measured ~70 us p50 on loopback); safe because every plant access holds _lock.
        self._command_sub = session.declare_subscriber(self.keys.command, bus.on_network_thread(self._on_command))
        self._resume_sub = session.declare_subscriber(self.keys.resume, self._on_resume)
        self._token = session.liveliness().declare_token(self.keys.alive("plant"))

    def entities(self) -> tuple:
        """What this loop declared on the session, subscribers first (for bus.close_session)."""
        return self._command_sub, self._resume_sub, *self._deployment_subs, self._token, self._state_pub

    # -- bus callbacks ------------------------------------------------------------------------
    def _on_command(self, sample) -> None:
        try:
            cmd = decode(sample.payload.to_bytes(), TorqueCommand)
        except InputError:
            with self._lock:
                self.gate.reject("invalid")
            return
        if self.stop.is_set():
            return
        with self._lock:
            if self.plant is None:
                self.gate.reject("no_deployment")
                return
            tau, _ = self.gate.offer(cmd)  # refusals are counted by the gate
            if tau is None:
                return
            self._last_command = time.monotonic()
            if self.clock == "lockstep":
                self.plant.step(tau)
                self.seq += 1
                self._publish_state()

    def _on_resume(self, sample) -> None:
        try:
            request = decode(sample.payload.to_bytes(), ResumeRequest)
        except InputError:
            with self._lock:
                self.gate.reject("invalid_resume")
            return
        with self._lock:
            resumed = self.gate.resume()
            if resumed:
                self._last_command = time.monotonic()
                self.seq += 1
                self._publish_state()  # the waiting state the controller answers first
        if resumed:
            log(f"resumed from the safe state by request ({request.reason or 'no reason given'})")

    # -- under _lock --------------------------------------------------------------------------
    def _publish_state(self) -> None:
        q, qd = self.plant.measure()
        tripped = self.gate.state_published(self.seq)
        self._last = JointState(self.seq, self.plant.time, q, qd, self.gate.echo_id, STATUS[self.gate.mode])
        self._last_state = encode(self._last)
        self._republish()
        if tripped:
            log(f"safe stop: {tripped}; resumes on a fresh deployment or `mrrctl resume`")

    def _republish(self) -> None:
        self._state_pub.put(self._last_state)
        self._last_publish = time.monotonic()

    def _lockstep_watchdog(self) -> None:
        """Lockstep: the gate counts published states, which stop with the commands; the watchdog
        runs on the wall clock instead (N periods, at least LOCKSTEP_WATCHDOG_MIN_S)."""
        gate, period = self.gate, 1.0 / self.plant.spec.rate_hz
        limit = max(gate.watchdog_periods * period, LOCKSTEP_WATCHDOG_MIN_S)
        if gate.mode == "running" and time.monotonic() - self._last_command > limit:
            reason = gate.trip(f"no valid command for {gate.watchdog_periods} control periods (wall clock)")
            log(f"safe stop: {reason}; resumes on a fresh deployment or `mrrctl resume`")

    def _brake(self) -> None:
        """One period of the safe state: the gate's hold torque at the last measured state."""
        self.plant.step(self.gate.hold_torque(self._last.q, self._last.qd))
        self.seq += 1
        self._publish_state()

    # -- main thread --------------------------------------------------------------------------
    def load(self, assembly, spec: PlantSpec, deployment_id: str, running_key) -> None:
        """Build the plant for ``assembly`` (at rest) and publish its first state."""
        plant = Plant(assembly, spec)
        deployment = gate_deployment(deployment_id, assembly, spec)
        with self._lock:
            self.plant, self._running = plant, running_key
            # a new robot: a fresh gate (waiting for its first command, from zero torque); counts carry over
            old, self.gate = self.gate, CommandGate(spec.watchdog_periods)
            self.gate.dropped, self.gate.trips = old.dropped, old.trips
            self.gate.deploy(deployment)
            self.seq += 1
            self._publish_state()
        tune_for_latency()
        log(f"running {assembly.name!r} ({plant.dof} joints) at {spec.rate_hz:g} Hz, "
            f"deployment {deployment_id!r}, clock {self.clock}")

    def apply_deployment(self, data: bytes) -> None:
        try:
            msg = decode(data, DeploymentMsg)
            with self._lock:
                current = self.gate.deployment
            if current is not None and current.id == msg.id:
                return  # a repeated publication (or the answer to our catch-up query): not a fresh one
            spec = PlantSpec.from_dict(msg.plant, "deployment.plant") if msg.plant else self.default_spec
            # the plant samples at the control rate of the deployment
            spec = replace(spec, rate_hz=ControlSettings.from_dict(msg.settings, "deployment.settings").rate_hz)
            running_key = (msg.assembly, spec.to_dict())
            if running_key == self._running:
                with self._lock:  # the waiting state too: a switched controller serves only the new id
                    self.gate.deploy(replace(self.gate.deployment, id=msg.id))
                    self._last = replace(self._last, deployment_id=self.gate.echo_id, status=STATUS[self.gate.mode])
                    self._last_state = encode(self._last)
                    self._republish()
                log(f"deployment {msg.id!r}: same robot, relabelled")
                return
            self.load(assembly_from_dict(msg.assembly), spec, msg.id, running_key)
        except InputError as e:
            self._log_refusal("deployment", f"deployment refused, keeping "
                                            f"{self.gate.deployment.id if self.gate.deployment else ''!r}: {e}")

    def _log_drops(self) -> None:
        with self._lock:
            dropped = dict(self.gate.dropped)
        if dropped != self._logged_drops:
            self._logged_drops = dropped
            log(f"refused commands: {json.dumps(dropped, sort_keys=True)}")

    def run(self) -> None:
        next_tick = time.monotonic()
        next_drop_log = next_tick + DROP_LOG_S
        while not self.stop.is_set():
            data = self._deployments.take(timeout=0 if self.plant is not None else 0.05)
            if data is not None:
                self.apply_deployment(data)
                next_tick = time.monotonic()
            if time.monotonic() >= next_drop_log:
                self._log_drops()
                next_drop_log = time.monotonic() + DROP_LOG_S
            if self.plant is None:
                continue
            with self._lock:
                period = 1.0 / self.plant.spec.rate_hz
                if self.clock == "lockstep":
                    self._lockstep_watchdog()
                    if self.gate.mode == "safe":
                        self._brake()
                    elif time.monotonic() - self._last_publish >= REPUBLISH_S:
                        self._republish()
                else:
                    tau = self.gate.torque()
                    if tau is not None:
                        self.plant.step(tau)
                        self.seq += 1
                        self._publish_state()
                    elif self.gate.mode == "safe":
                        self._brake()
                    else:
                        self._republish()  # brakes on until the first command for this robot
            if self.clock == "lockstep" and self.gate.mode != "safe":
                self.stop.wait(min(0.02, self.gate.watchdog_periods * period / 4))
                next_tick = time.monotonic()
                continue
            next_tick += period
            delay = next_tick - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            elif -delay > MAX_LAG_PERIODS * period:
                next_tick = time.monotonic()
        self._log_drops()


def run(args) -> int:
    """The service process: runs until SIGINT / SIGTERM, then closes its session and ends the process."""
    robot_keys(args.robot)  # bad input fails before the session opens
    spec = load_plant_spec(args.plant_spec)
    assembly = load_assembly(args.assembly) if args.assembly else None
    session = bus.open_session(args.zenoh)
    loop = PlantLoop(session, args.robot, args.clock, spec)
    bus.stop_on_signals(loop.stop)
    try:
        if assembly is not None:
            loop.load(assembly, spec, "", (assembly.to_dict(), spec.to_dict()))
        loop.run()
    finally:
        loop.stop.set()
        bus.close_session(session, *loop.entities())
    bus.end_process(0)
