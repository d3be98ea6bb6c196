"""The controller service: each JointState -> ``controller.step`` -> a TorqueCommand with the same seq.

- Deployments are built on a builder thread and switched in at a cycle boundary; until then the
  previous deployment keeps running. After a switch the robot holds its position (fresh integral
  and tuner) and, SETTLE_S later, a named trajectory that was running restarts on the new robot.
- One cycle thread answers the newest valid state of those waiting, so that after a stall the loop
  does not work through stale states; the states never answered are counted as dropped "skipped"
  (superseded, or lost on the bus).
- States whose DoF or deployment_id do not match the active deployment, that do not decode, that
  come out of order (seq below the last answered one) or from a plant in its safe stop are dropped
  and counted by reason (Diagnostics.dropped).
- State watchdog: no valid state for ``watchdog_periods`` control periods (wall clock, a timer
  thread: the cycle thread waits for states) -> mode "fault", flag "state_timeout", diagnostics at
  once, no command. The first valid state recovers: fresh integral and tuner, hold at its position,
  then a named trajectory that was running restarts (as after a redeploy). The watchdog is off from
  the arrival of a deployment for another assembly (the plant reloads) until its first state.
- Every command is limited per joint to a torque step of rate x period from the previous command
  (the modules' limits.torque_rate, else ControlSettings.torque_rate_limit), also across faults and
  redeploys, then to the torque limits, and checked finite and in limit before it is published.
- The reference holds on start; TrajectoryRequest "named" / "move" / "hold" and streamed
  ReferenceSetpoints (checked against the limits; hold when they stop for STREAM_TIMEOUT_S) change it.
- Diagnostics at DIAGNOSTICS_HZ: mode, kappa, rho, tracking error, state->command latency p50/p99
  over the last LATENCY_WINDOW cycles, missed deadlines (realtime clock only), drop counts, flags.
"""
from __future__ import annotations

import gc
import math
import sys
import threading
import time
from dataclasses import dataclass

import numpy as np
import zenoh

from services import bus
from shared.safety import guard_torque
from shared.assembly import assembly_from_dict
from shared.control import ControlSettings, Controller, Deployment, Reference, make_controller, make_deployment
from shared.errors import InputError
from shared.keys import robot_keys
from shared.messages import (Diagnostics, DeploymentMsg, JointState, ReferenceSetpoint, TorqueCommand,
                             TrajectoryRequest, decode, encode)
from shared.model import Limits, RobotModel, model_for
from shared.simulation import move_to, named_trajectory, scenario_trajectories
from shared.trajectory import rest_configuration

CLOCKS = ("realtime", "lockstep")
DIAGNOSTICS_HZ = 50.0
LATENCY_WINDOW = 1000  # cycles
DEADLINE_PERIODS = 1.5  # a state later than this many periods after the previous one misses its deadline
STREAM_TIMEOUT_S = 0.1
SETTLE_S = 0.5
STATE_QUEUE = 64  # states kept for the cycle thread (a flood of invalid ones must not push out the valid one)
WARMUP_STEPS = 20  # controller steps run at build time, so that the first cycles on the bus are not slow
# the GIL hand-off interval of a service process (Python's default 5 ms): the cycle thread waiting for
# the GIL held by another thread (diagnostics, deployment builder) waits at most this long
SWITCH_INTERVAL_S = 0.0002


def log(message: str) -> None:
    print(f"controller: {message}", file=sys.stderr, flush=True)


def tune_for_latency() -> None:
    """A control service's process: short GIL hand-offs, and everything allocated so far (modules,
    models, built deployments) moved out of the garbage collector's sight, so that full collections
    stay short. Called at start and after each deployment build."""
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    gc.freeze()


class LimitedLog:
    """Logs each kind of refusal at most once per ``every_s`` (with how many were not logged):
    hostile input on the bus must not flood the log."""

    def __init__(self, write, every_s: float = 1.0):
        self._write, self._every = write, every_s
        self._lock = threading.Lock()
        self._last: dict[str, float] = {}
        self._quiet: dict[str, int] = {}

    def __call__(self, kind: str, message: str) -> None:
        now = time.monotonic()
        with self._lock:
            if now - self._last.get(kind, -math.inf) < self._every:
                self._quiet[kind] = self._quiet.get(kind, 0) + 1
                return
            self._last[kind], quiet = now, self._quiet.pop(kind, 0)
        self._write(message + (f" ({quiet} more not logged)" if quiet else ""))


def add_arguments(parser) -> None:
    parser.add_argument("--robot", required=True, help="robot name: keys mrrctl/<robot>/...")
    parser.add_argument("--zenoh", metavar="CONFIG", help="Zenoh JSON5 config (path or deploy/zenoh name)")
    parser.add_argument("--clock", choices=CLOCKS, default="realtime",
                        help="the plant's clock; missed deadlines are counted in realtime only")


# ---------------------------------------------------------------------------------------------
# References
# ---------------------------------------------------------------------------------------------
def within_limits(ref: Reference, limits: Limits) -> bool:
    return bool(np.all((ref.q >= limits.position_lower) & (ref.q <= limits.position_upper))
                and np.all(np.abs(ref.qd) <= limits.velocity) and np.all(np.abs(ref.qdd) <= limits.acceleration))


def hold_at(q: np.ndarray) -> Reference:
    n = len(q)
    return Reference(np.array(q, dtype=float), np.zeros(n), np.zeros(n))


def build_active(msg: DeploymentMsg) -> "Active":
    """Everything a deployment message describes, built as every receiver does (may raise)."""
    model = model_for(assembly_from_dict(msg.assembly), msg.uncertainty)
    settings = ControlSettings.from_dict(msg.settings, "deployment.settings")
    deployment = make_deployment(model, settings, msg.id)
    controller = make_controller(deployment)
    q = rest_configuration(model.limits)  # warm-up (first-call costs off the loop), then a fresh state
    for _ in range(WARMUP_STEPS):
        controller.step(q, np.zeros(model.dof), hold_at(q))
    controller.reset()
    period = 1.0 / settings.rate_hz
    rate = np.where(np.isfinite(model.limits.torque_rate), model.limits.torque_rate, settings.torque_rate_limit)
    return Active(msg, deployment, controller, rate * period, settings.watchdog_periods * period)


@dataclass(frozen=True, eq=False)
class Active:
    """A built deployment and its controller (whose per-cycle state is the controller's own)."""

    msg: DeploymentMsg
    deployment: Deployment
    controller: Controller
    max_step: np.ndarray  # (n,) N m, the largest torque change of one command from the previous one
    state_timeout_s: float  # the state watchdog's limit: watchdog_periods control periods

    @property
    def id(self) -> str:
        return self.msg.id

    @property
    def model(self) -> RobotModel:
        return self.deployment.model

    @property
    def period(self) -> float:
        return 1.0 / self.deployment.settings.rate_hz


class CycleState:
    """Everything the loop changes from cycle to cycle: motion mode and reference, the last
    answered state, counters and the latency window."""

    def __init__(self):
        self.cycles = 0
        self.missed_deadlines = 0
        self.rate_limited = 0  # cycles whose command the torque-rate limit changed
        self.dropped: dict[str, int] = {}
        self.latency_s = np.zeros(LATENCY_WINDOW)
        self.latency_count = 0
        self.restart(None, 0)

    def restart(self, resume: TrajectoryRequest | None, stream_timeout_cycles: int) -> None:
        """New deployment: hold at the next state's position, then resume ``resume``."""
        self.mode = "hold"
        self.hold: Reference | None = None  # set from the first state
        self.resume, self.resume_at = resume, None
        self.trajectory, self.request, self.t0 = None, None, 0.0
        self.stream, self.stream_age, self.stream_timeout = None, 0, stream_timeout_cycles
        self.last_seq, self.last_command, self.last_arrival = None, b"", 0.0
        self.time, self.q, self.q_d = 0.0, [], []
        self.step = None  # shared.control.Diagnostics of the last step

    def count_drop(self, reason: str, count: int = 1) -> None:
        self.dropped[reason] = self.dropped.get(reason, 0) + count

    def latency_percentiles_us(self) -> tuple[float, float]:
        n = min(self.latency_count, LATENCY_WINDOW)
        if n == 0:
            return 0.0, 0.0
        p50, p99 = np.percentile(self.latency_s[:n], (50, 99))
        return float(p50 * 1e6), float(p99 * 1e6)


class ControllerLoop:
    def __init__(self, session: zenoh.Session, robot: str, clock: str = "realtime"):
        if clock not in CLOCKS:
            raise InputError("--clock", f"must be one of {list(CLOCKS)}, got {clock!r}")
        self.keys = robot_keys(robot)
        self.realtime = clock == "realtime"
        self.named = scenario_trajectories()
        self.stop = threading.Event()
        self.active: Active | None = None
        self.s = CycleState()
        self._accepted = frozenset()  # deployment ids whose states the active deployment serves
        self._ready: Active | None = None  # built, waiting for the next cycle boundary
        self._motion = None  # (Active, mode, trajectory | None, request) from a TrajectoryRequest
        self._setpoint = None  # (Active, Reference) the latest valid streamed setpoint
        self._events: set[str] = set()  # flags raised since the last diagnostics
        self._events_lock = threading.Lock()
        self._cycle_lock = threading.Lock()
        self._last_tau: np.ndarray | None = None  # the last command sent (the rate limit's start)
        self._last_valid: float | None = None  # perf_counter of the last valid state; None: watchdog off
        self._state_fault = False  # the watchdog fired; the next valid state recovers
        self._watch_paused = False  # a deployment for another robot is being built (the plant reloads)
        self._fault_resume: TrajectoryRequest | None = None  # what runs again after the recovery
        self._rate_limited_reported = 0
        self._log_refusal = LimitedLog(log)
        self._command_pub = session.declare_publisher(self.keys.command, express=True,
                                                      priority=zenoh.Priority.REAL_TIME)
        self._diagnostics_pub = session.declare_publisher(self.keys.diagnostics)
        self._deployments = bus.Mailbox()
        self._deployment_subs = bus.follow_deployments(session, self.keys, self._deployments)
        self._reference_sub = session.declare_subscriber(self.keys.reference, self._on_reference)
        self._trajectory_sub = session.declare_subscriber(self.keys.trajectory, self._on_trajectory)
        # States wait here for the cycle thread (see the module docstring); the other callbacks only
        # post immutable values that the cycle picks up at its start.
        self._state_sub = session.declare_subscriber(self.keys.state, zenoh.handlers.RingChannel(STATE_QUEUE))
        threading.Thread(target=self._answer_states, name="control-cycle", daemon=True).start()  # ends at close
        self._token = session.liveliness().declare_token(self.keys.alive("controller"))

    def entities(self) -> tuple:
        """What this loop declared on the session, subscribers first (for bus.close_session)."""
        return (self._state_sub, self._reference_sub, self._trajectory_sub, *self._deployment_subs, self._token,
                self._command_pub, self._diagnostics_pub)

    def flag(self, name: str) -> None:
        with self._events_lock:
            self._events.add(name)

    # -- the control cycle ---------------------------------------------------------------------
    def _answer_states(self) -> None:
        """The cycle thread: the states waiting -> one cycle for the newest valid one, until the
        session closes."""
        while not self.stop.is_set():
            try:
                waiting = [self._state_sub.recv()]
            except zenoh.ZError:  # the session closed
                return
            while (sample := self._state_sub.try_recv()) is not None:
                waiting.append(sample)
            arrival = time.perf_counter()
            with self._cycle_lock:
                try:
                    self._cycle(waiting, arrival)
                except Exception as e:  # a bug: no command (the plant holds), fault until the next deployment
                    if self.stop.is_set():
                        return  # the session is closing
                    if self.s.mode != "fault":
                        log(f"fault in the control cycle: {type(e).__name__}: {e}")
                    self.s.mode = "fault"

    def _valid_state(self, data: bytes, active: Active) -> JointState | None:
        """The state in ``data`` if the active deployment serves it, else None (the drop counted)."""
        s = self.s
        try:
            state = decode(data, JointState)
        except InputError:
            s.count_drop("invalid")
            return None
        if state.q.size != active.model.dof:
            s.count_drop("dof")
        elif state.status == "safe_stop":
            s.count_drop("plant_safe_stop")
        elif state.deployment_id not in self._accepted:
            s.count_drop("deployment")
        elif s.last_seq is not None and state.seq < s.last_seq:
            s.count_drop("out_of_order")
        else:
            return state
        return None

    def _cycle(self, waiting: list, arrival: float) -> None:
        """One control cycle: answer the newest valid state of the samples ``waiting``."""
        if self._ready is not None:
            self._switch_if_ready()
        active, s = self.active, self.s
        if active is None:
            s.count_drop("no_deployment", len(waiting))
            return
        state = None
        for sample in waiting:
            candidate = self._valid_state(sample.payload.to_bytes(), active)
            if candidate is not None and (state is None or candidate.seq > state.seq):
                state = candidate
        if state is None:
            return
        self._last_valid = arrival
        if self._state_fault:
            self._recover(active)
        if s.mode == "fault":
            return
        if state.seq == s.last_seq:  # a lockstep plant re-publishing a state already answered
            self._command_pub.put(s.last_command)
            return
        if s.last_seq is not None and state.seq > s.last_seq + 1:
            s.count_drop("skipped", state.seq - s.last_seq - 1)  # superseded in the ring, or lost
        elif (self.realtime and s.last_seq is not None
                and arrival - s.last_arrival > DEADLINE_PERIODS * active.period):
            s.missed_deadlines += 1
        ref = self._reference(state, active)
        result = active.controller.step(state.q, state.qd, ref)
        try:  # the rate limit from the last command, then the final finite / in-limit guard
            tau = guard_torque(result.tau, self._last_tau, active.model.limits.torque, active.max_step)
        except InputError as e:
            raise RuntimeError(f"controller produced an invalid torque {result.tau}: {e}") from None  # never sent
        if not np.array_equal(tau, result.tau):
            s.rate_limited += 1
        self._last_tau = tau
        s.last_command = encode(TorqueCommand(state.seq, tau, active.id))
        self._command_pub.put(s.last_command)
        s.latency_s[s.latency_count % LATENCY_WINDOW] = time.perf_counter() - arrival
        s.latency_count += 1
        s.cycles += 1
        s.last_seq, s.last_arrival, s.time = state.seq, arrival, state.time
        s.q, s.q_d, s.step = state.q, ref.q, result.diagnostics

    def _reference(self, state: JointState, active: Active) -> Reference:
        """The reference of this cycle, after applying what the other callbacks posted."""
        s = self.s
        if s.hold is None:  # first state after a (re)deploy
            s.hold = hold_at(state.q)
            s.resume_at = state.time + SETTLE_S
        motion, self._motion = self._motion, None
        if motion is not None and motion[0] is active:
            _, mode, trajectory, request = motion
            s.resume = None
            if mode == "hold":
                s.mode = "hold"
                if len(s.q_d):
                    s.hold = hold_at(s.q_d)
            else:
                s.mode, s.trajectory, s.request, s.t0 = mode, trajectory, request, state.time
        setpoint, self._setpoint = self._setpoint, None
        if setpoint is not None and setpoint[0] is active:
            s.mode, s.stream, s.stream_age, s.resume = "stream", setpoint[1], 0, None
        if s.mode == "stream":
            s.stream_age += 1
            if s.stream_age <= s.stream_timeout:
                return s.stream
            s.mode, s.hold = "hold", hold_at(s.stream.q)
            self.flag("stream_timeout")
        if s.mode in ("trajectory", "move"):
            t = state.time - s.t0
            if t < 0:  # the plant's clock restarted
                s.t0, t = state.time, 0.0
            limit = s.trajectory.duration if s.mode == "move" else (s.request.duration_s or np.inf)
            if t <= limit:
                return s.trajectory.sample(t)
            s.mode, s.hold = "hold", hold_at(s.trajectory.sample(limit).q)
        if s.resume is not None and state.time >= s.resume_at:
            request, s.resume = s.resume, None
            try:
                trajectory = named_trajectory(request.name, active.model, s.hold.q, self.named)
            except InputError as e:
                log(f"cannot resume trajectory {request.name!r} on {active.model.name!r}: {e}")
                self.flag("trajectory_refused")
            else:
                s.mode, s.trajectory, s.request, s.t0 = "trajectory", trajectory, request, state.time
                return trajectory.sample(0.0)
        return s.hold

    # -- the state watchdog --------------------------------------------------------------------
    def _watch_states(self) -> None:
        """Timer thread: fault when no valid state arrived for the active deployment's state_timeout_s."""
        while not self.stop.is_set():
            active, last = self.active, self._last_valid
            if active is None or last is None or self._state_fault or self._watch_paused:
                self.stop.wait(0.01)
                continue
            remaining = last + active.state_timeout_s - time.perf_counter()
            if remaining > 0:
                self.stop.wait(remaining)
                continue
            with self._cycle_lock:
                if self._last_valid != last or self.active is not active:
                    continue  # a state arrived (or a switch) meanwhile
                self._trip(active)
            self._diagnostics_pub.put(encode(self.diagnostics()))

    def _trip(self, active: Active) -> None:
        """(caller holds _cycle_lock) No valid state in time: stop commanding, report the fault."""
        s = self.s
        self._fault_resume = s.request if s.mode == "trajectory" else s.resume if s.mode == "hold" else None
        self._state_fault = True
        s.mode = "fault"
        s.last_seq = None  # a restarted plant counts from 1 again
        self.flag("state_timeout")
        log(f"fault: no valid state for {active.state_timeout_s * 1e3:.0f} ms; no commands until the plant is back")

    def _recover(self, active: Active) -> None:
        """(in the cycle) The plant is back: fresh integral and tuner, hold, then resume."""
        self._state_fault = False
        active.controller.reset()
        resume = self._fault_resume if self._fault_resume is not None and self._fault_resume.kind == "named" else None
        self.s.restart(resume, self.s.stream_timeout)
        self.flag("state_recovered")
        log("the plant is back: holding its position")

    # -- deployments -------------------------------------------------------------------------
    def _switch_if_ready(self) -> None:
        """At a cycle boundary (caller holds _cycle_lock): switch to a built deployment."""
        ready, self._ready = self._ready, None
        if ready is None:
            return
        s = self.s
        resume = s.request if s.mode == "trajectory" else s.resume if s.mode == "hold" else None
        ready.controller.reset()
        if self._last_tau is None or self._last_tau.size != ready.model.dof:
            self._last_tau = np.zeros(ready.model.dof)  # a new robot's plant starts from zero torque too
        self.active, self._accepted = ready, frozenset({ready.id})
        self._last_valid, self._state_fault, self._watch_paused = None, False, False  # armed at the first state
        s.restart(resume if resume is not None and resume.kind == "named" else None,
                  max(1, round(STREAM_TIMEOUT_S / ready.period)))
        log(f"switched to deployment {ready.id!r} ({ready.model.name!r}, {ready.model.dof} joints)")

    def build(self, data: bytes) -> None:
        """Build a deployment off the loop; an invalid one is refused and the active one kept."""
        try:
            msg = decode(data, DeploymentMsg)
        except InputError as e:
            self._log_refusal("deployment", f"deployment refused: {e}")
            self.s.count_drop("deployment_invalid")
            self.flag("deployment_rejected")
            return
        active, ready = self.active, self._ready
        if msg.id in (active.id if active else None, ready.id if ready else None):
            return  # a repeated publication (or the answer to our catch-up query)
        if active is not None and msg.assembly == active.msg.assembly:
            # same robot: the plant relabels its states at once; serve them until the switch
            self._accepted = frozenset({active.id, msg.id})
        elif active is not None:
            self._watch_paused = True  # another robot: the plant reloads (no states for a while)
        start = time.perf_counter()
        try:
            ready = build_active(msg)
        except Exception as e:  # InputError, or numerical failure of the design: keep the active one
            self._log_refusal("deployment", f"deployment {msg.id!r} refused, keeping {active.id if active else None!r}: {e}")
            self.flag("deployment_rejected")
            if active is not None and self.active is active:
                self._accepted = frozenset({active.id})  # the refused one's states are not served
            if self._watch_paused:
                self._last_valid, self._watch_paused = time.perf_counter(), False  # watch the running one again
            return
        self._ready = ready
        tune_for_latency()
        log(f"deployment {msg.id!r} built in {(time.perf_counter() - start) * 1e3:.0f} ms")

    def _build_loop(self) -> None:
        while not self.stop.is_set():
            data = self._deployments.take(timeout=0.1)
            if data is not None:
                self.build(data)

    # -- motion requests (Zenoh threads) -------------------------------------------------------
    def _on_trajectory(self, sample) -> None:
        active = self.active
        try:
            if active is None:
                raise InputError("trajectory request", "no deployment is active")
            request = decode(sample.payload.to_bytes(), TrajectoryRequest, dof=active.model.dof)
            start = np.asarray(self.s.q_d if len(self.s.q_d) else self.s.q, dtype=float)
            if request.kind != "hold" and start.size != active.model.dof:
                raise InputError("trajectory request", "no state received yet")
            if request.kind == "named":
                trajectory = named_trajectory(request.name, active.model, start, self.named)
                self._motion = (active, "trajectory", trajectory, request)
            elif request.kind == "move":
                move = move_to(start, request.target, active.model.limits, request.duration_s)
                self._motion = (active, "move", move, request)
            else:
                self._motion = (active, "hold", None, request)
        except InputError as e:
            self._log_refusal("trajectory", f"trajectory request refused: {e}")
            self.flag("trajectory_refused")

    def _on_reference(self, sample) -> None:
        active = self.active
        if active is None:
            return
        try:
            sp = decode(sample.payload.to_bytes(), ReferenceSetpoint, dof=active.model.dof)
        except InputError:
            self.s.count_drop("reference_invalid")
            self.flag("reference_invalid")
            return
        ref = Reference(sp.q, sp.qd, sp.qdd)
        if within_limits(ref, active.model.limits):
            self._setpoint = (active, ref)
        else:
            self.flag("reference_out_of_limits")

    # -- diagnostics and the main thread -----------------------------------------------------
    def diagnostics(self) -> Diagnostics:
        active, s = self.active, self.s
        with self._events_lock:
            events, self._events = self._events, set()
        step = s.step
        rate_limited = {"rate_limited"} if s.rate_limited != self._rate_limited_reported else set()
        self._rate_limited_reported = s.rate_limited
        p50, p99 = s.latency_percentiles_us()
        q, q_d = list(map(float, s.q)), list(map(float, s.q_d))
        return Diagnostics(
            time=s.time, deployment_id=active.id if active else "", mode=s.mode if active else "idle",
            kappa_c=step.kappa_c if step else 0.0, kappa_eff=step.kappa_eff if step else 0.0,
            rho_norm=step.rho_norm if step else 0.0, psd_max=step.psd_max if step else None,
            error_norm=step.error_norm if step else 0.0, loop_us_p50=p50, loop_us_p99=p99,
            missed_deadlines=s.missed_deadlines, cycles=s.cycles, dropped=dict(s.dropped),
            flags=sorted(events | set(step.flags if step else ()) | rate_limited), dof=active.model.dof if active else 0,
            q=q if len(q) == len(q_d) else [], q_d=q_d if len(q) == len(q_d) else [])

    def run(self) -> None:
        builder = threading.Thread(target=self._build_loop, name="deployment-builder", daemon=True)
        builder.start()
        watchdog = threading.Thread(target=self._watch_states, name="state-watchdog", daemon=True)
        watchdog.start()
        period = 1.0 / DIAGNOSTICS_HZ
        next_tick = time.monotonic()
        while not self.stop.wait(max(0.0, next_tick - time.monotonic())):
            next_tick += period
            if self._ready is not None:  # switch also when no state arrives (e.g. idle before the plant)
                with self._cycle_lock:
                    self._switch_if_ready()
            self._diagnostics_pub.put(encode(self.diagnostics()))
        builder.join(1.0)
        watchdog.join(1.0)


def run(args) -> int:
    """The service process: runs until SIGINT / SIGTERM, then closes its session and ends the process."""
    robot_keys(args.robot)  # a bad name fails before the session opens
    session = bus.open_session(args.zenoh)
    loop = ControllerLoop(session, args.robot, args.clock)
    tune_for_latency()
    bus.stop_on_signals(loop.stop)
    try:
        loop.run()
    finally:
        loop.stop.set()
        bus.close_session(session, *loop.entities())
    bus.end_process(0)
