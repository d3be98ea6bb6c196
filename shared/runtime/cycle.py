"""The deployed controller's cycle as pure logic: no bus, no threads, time passed in. The controller
service and the offline simulation both run it, state by state.

- Deployments: ``prepare`` builds a deployment's controller (off the loop), ``deploy`` hands it
  over, and it is switched in at the next cycle boundary. The switch is bumpless: the rate limit
  starts from the last command (zero torque for a robot with another joint count); the robot holds
  at the next state (fresh integral and tuner) and, SETTLE_S later, a named trajectory that was
  running restarts. ``announce`` tells of a deployment message before its build: the states of a
  same-robot one are served at once, and for another robot the watchdog pauses (the plant
  reloads); ``refuse`` undoes that for a build that failed.
- State filters (``on_states``): the newest valid state of those given is answered; states of the
  wrong joint count or deployment id, from a plant in its safe stop, or out of order are dropped and
  counted by reason, and states passed over (superseded, or lost on the bus) count as "skipped".
  A state already answered (a lockstep plant re-publishing it) gets the same command again.
- Reference: hold; TrajectoryRequest "named" / "move" / "hold" (``on_trajectory``: one that comes
  before the first state waits for it; what became of each request with an id is in the diagnostics'
  ``motions``); streamed
  setpoints (``on_reference``: within the limits, hold when they stop for STREAM_TIMEOUT_S);
  ``follow`` a given trajectory (the offline runs).
- Command: the controller's step (eqs. 6-28, with the torque-rate limit inside it, so that the
  tuner sees the torque applied), then the final guard (finite, within the torque and rate limits).
  An exception in the cycle puts the controller into "fault" until the next deployment.
- State watchdog (``check_watchdog``): no valid state for ``watchdog_periods`` control periods ->
  mode "fault", flag "state_timeout", no command. The first valid state recovers: fresh integral
  and tuner, hold at its position, then a named trajectory that was running restarts.
- Diagnostics: mode, kappa, rho, tracking error, latency p50/p99 over the last LATENCY_WINDOW
  commands, missed deadlines (realtime clock only), drop counts, and flags: the cycle's events
  (``flag``) and the controller step's flags (once per cycle raising them), counted since start
  (``flag_counts``: a lost diagnostics sample loses none) and listed when raised since the last one.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from shared.control.controller import Controller, Deployment, make_controller
from shared.core.errors import InputError
from shared.model.robot import Limits, RobotModel, rest_configuration
from shared.runtime.deployment import DeploymentSpec
from shared.runtime.motion import move_to, named_trajectory
from shared.runtime.safety import guard_torque
from shared.runtime.trajectory import Reference, Trajectory
from shared.wire.messages import (MAX_MOTIONS, DeploymentMsg, Diagnostics, JointState, ReferenceSetpoint, TorqueCommand,
                                  TrajectoryRequest)

CLOCKS = ("realtime", "lockstep")
LATENCY_WINDOW = 1000  # commands
DEADLINE_PERIODS = 1.5  # a state later than this many periods after the previous one misses its deadline
STREAM_TIMEOUT_S = 0.1
SETTLE_S = 0.5
WARMUP_STEPS = 20  # controller steps run at build time, so that the first cycles on the bus are not slow
WATCHDOG_IDLE_S = 0.01  # how often to look again while the watchdog is not armed


def hold_at(q) -> Reference:
    n = len(q)
    return Reference(np.array(q, dtype=float), np.zeros(n), np.zeros(n))


def within_limits(ref: Reference, limits: Limits) -> bool:
    return bool(np.all((ref.q >= limits.position_lower) & (ref.q <= limits.position_upper))
                and np.all(np.abs(ref.qd) <= limits.velocity) and np.all(np.abs(ref.qdd) <= limits.acceleration))


@dataclass(frozen=True, eq=False)
class Active:
    """A deployment ready to run: its spec, design and controller (whose per-cycle state is its own)."""

    spec: DeploymentSpec
    deployment: Deployment
    controller: Controller
    max_step: np.ndarray  # (n,) N m, the largest torque change of one command from the previous one
    state_timeout_s: float  # the state watchdog's limit: watchdog_periods control periods

    @property
    def id(self) -> str:
        return self.spec.id

    @property
    def model(self) -> RobotModel:
        return self.deployment.model

    @property
    def period(self) -> float:
        return self.spec.period_s


def prepare(spec: DeploymentSpec, deployment: Deployment) -> Active:
    """The controller of ``deployment``, warmed up (first-call costs off the loop), then reset."""
    controller = make_controller(deployment)
    model = deployment.model
    q = rest_configuration(model.limits)
    for _ in range(WARMUP_STEPS):
        controller.step(q, np.zeros(model.dof), hold_at(q))
    controller.reset()
    return Active(spec, deployment, controller, controller.max_step.copy(),
                  spec.settings.watchdog_periods * spec.period_s)


class ControlCycle:
    """One robot's control cycle. Not thread-safe: the caller serialises the calls."""

    def __init__(self, named: dict, clock: str = "realtime", timer=None):
        if clock not in CLOCKS:
            raise InputError("--clock", f"must be one of {list(CLOCKS)}, got {clock!r}")
        self.named = named  # shared.runtime.motion.scenario_trajectories()
        self.timer = timer  # optional clock (stage timing): each command's step_s and guard_s are measured on it
        self.step_s = self.guard_s = 0.0
        self.realtime = clock == "realtime"
        self.active: Active | None = None
        self.cycles = 0
        self.missed_deadlines = 0
        self.trips = 0  # state watchdog trips
        self.dropped: dict[str, int] = {}
        self.notes: list[tuple[str, str]] = []  # (kind, text) for the service to log, oldest first
        self.latency_s = np.zeros(LATENCY_WINDOW)
        self.latency_count = 0
        self.flag_counts: dict[str, int] = {}  # how often each flag was raised since start
        self._reported: dict[str, int] = {}  # flag_counts at the last diagnostics
        self._accepted = frozenset()  # deployment ids whose states the active deployment serves
        self._ready: Active | None = None  # built, waiting for the next cycle boundary
        self._motion = None  # (Active, request | None, (mode, trajectory) | None: made at the first state), applied at the next state
        self._setpoint = None  # (Active, Reference): the latest valid streamed setpoint
        self._last_tau: np.ndarray | None = None  # the last command (the rate limit's start)
        self._last_valid: float | None = None  # time of the last valid state; None: watchdog not armed
        self._state_fault = False  # the watchdog fired; the next valid state recovers
        self._watch_paused = False  # a deployment for another robot is being built (the plant reloads)
        self._fault_resume: TrajectoryRequest | None = None  # what runs again after the recovery
        self.motions: list[dict[str, str]] = []  # what became of the latest requests with an id
        self._restart(None, 1)

    def _restart(self, resume: TrajectoryRequest | None, stream_timeout_cycles: int) -> None:
        """Hold at the next state's position, then resume ``resume``."""
        self.mode = "hold"
        self.hold: Reference | None = None  # set from the first state
        self.resume, self.resume_at = resume, None
        self.trajectory, self.request, self.t0 = None, None, 0.0
        self.stream, self.stream_age, self.stream_timeout = None, 0, stream_timeout_cycles
        self.last_seq, self.last_command, self.last_arrival = None, None, 0.0
        self.time, self.q, self.q_d = 0.0, [], []
        self.step = None  # shared.control.controller.StepResult of the last cycle

    # -- inputs other than states --------------------------------------------------------------
    def flag(self, name: str) -> None:
        self.flag_counts[name] = self.flag_counts.get(name, 0) + 1

    @property
    def rate_limited(self) -> int:
        """Cycles whose command the torque-rate limit changed."""
        return self.flag_counts.get("rate_limited", 0)

    def drop(self, reason: str, count: int = 1) -> None:
        self.dropped[reason] = self.dropped.get(reason, 0) + count

    def announce(self, msg: DeploymentMsg) -> bool:
        """A deployment message arrived; False if it is the active or ready one again (nothing to build)."""
        active, ready = self.active, self._ready
        if msg.id in (active.id if active else None, ready.id if ready else None):
            return False
        if active is not None and msg.assembly == active.spec.msg.assembly:
            self._accepted = frozenset({active.id, msg.id})  # same robot: the plant relabels at once
        elif active is not None:
            self._watch_paused = True  # another robot: the plant reloads (no states for a while)
        return True

    def refuse(self, deployment_id: str, reason: str, now: float) -> None:
        """The deployment could not be built (or its message not read): keep the active one."""
        active = self.active
        self.flag("deployment_rejected")
        self.drop("deployment_refused")
        kept = active.id if active else None
        self.notes.append(("deployment", f"deployment {deployment_id!r} refused, keeping {kept!r}: {reason}"))
        if active is not None:
            self._accepted = frozenset({active.id})  # the refused one's states are not served
        if self._watch_paused:
            self._last_valid, self._watch_paused = now, False  # watch the running one again

    def deploy(self, ready: Active) -> None:
        """A prepared deployment, switched in at the next cycle boundary."""
        self._ready = ready

    def switch(self) -> bool:
        """At a cycle boundary: switch to the deployment handed over, if any."""
        ready, self._ready = self._ready, None
        if ready is None:
            return False
        resume = self.request if self.mode == "trajectory" else self.resume if self.mode == "hold" else None
        ready.controller.reset()
        if self._last_tau is None or self._last_tau.size != ready.model.dof:
            self._last_tau = np.zeros(ready.model.dof)  # a new robot's plant starts from zero torque too
        ready.controller.start_from(self._last_tau)
        self.active, self._accepted = ready, frozenset({ready.id})
        self._last_valid, self._state_fault, self._watch_paused = None, False, False  # armed at the first state
        self._restart(resume if resume is not None and resume.kind == "named" else None,
                      max(1, round(STREAM_TIMEOUT_S / ready.period)))
        self.notes.append(("switch", f"switched to deployment {ready.id!r} ({ready.model.name!r}, "
                                     f"{ready.model.dof} joints)"))
        return True

    def on_trajectory(self, request: TrajectoryRequest) -> None:
        """A motion request, applied at the next state; before the first state, made at that state from
        its position. InputError (flagged, and reported ``refused``) if it cannot run."""
        active = self._ready or self.active
        try:
            if active is None:
                raise InputError("trajectory request", "no deployment is active")
            if request.target is not None and len(request.target) != active.model.dof:
                raise InputError("trajectory request target", f"needs {active.model.dof} joint positions")
            start = np.asarray(self.q_d if len(self.q_d) else self.q, dtype=float)
            planned = self._plan(request, active, start) if start.size == active.model.dof else None
        except InputError as e:
            self.flag("trajectory_refused")
            self._report(request, "refused", str(e))
            raise
        if self._motion is not None:
            self._report(self._motion[1], "superseded", "another motion request came before it started")
        self._motion = (active, request, planned)
        self._report(request, "waiting", "" if planned else "waiting for the first state")

    def _plan(self, request: TrajectoryRequest, active: Active, start: np.ndarray) -> tuple[str, Trajectory | None]:
        """(mode, trajectory) of ``request`` from ``start``; InputError if it cannot run."""
        if request.kind == "named":
            return "trajectory", named_trajectory(request.name, active.model, start, self.named)
        if request.kind == "move":
            return "move", move_to(start, request.target, active.model.limits, request.duration_s)
        return "hold", None

    def _report(self, request: TrajectoryRequest | None, status: str, reason: str = "") -> None:
        """What became of ``request`` (one with an id), for the diagnostics' ``motions``."""
        if request is None or not request.id:
            return
        self.motions = [m for m in self.motions if m["id"] != request.id][-(MAX_MOTIONS - 1):]
        self.motions.append({"id": request.id, "status": status, "reason": reason})

    def follow(self, trajectory: Trajectory) -> None:
        """Follow ``trajectory`` from the next state on (its time 0 at that state's time)."""
        self._motion = (self._ready or self.active, None, ("trajectory", trajectory))

    def on_reference(self, sp: ReferenceSetpoint) -> None:
        """A streamed setpoint: followed if within the limits of the active robot."""
        active = self.active
        if active is None:
            return
        ref = Reference(sp.q, sp.qd, sp.qdd)
        if sp.q.size == active.model.dof and within_limits(ref, active.model.limits):
            self._setpoint = (active, ref)
        else:
            self.flag("reference_out_of_limits")

    # -- the cycle ---------------------------------------------------------------------------
    def on_state(self, state: JointState, now: float) -> TorqueCommand | None:
        return self.on_states((state,), now)

    def on_states(self, states: Sequence[JointState], now: float) -> TorqueCommand | None:
        """One cycle: the command answering the newest valid of ``states`` (arrived at ``now``), or
        None (no valid state, or in fault)."""
        if self._ready is not None:
            self.switch()
        active = self.active
        if active is None:
            self.drop("no_deployment", len(states))
            return None
        state = None
        for candidate in states:
            if self._valid(candidate, active) and (state is None or candidate.seq > state.seq):
                state = candidate
        if state is None:
            return None
        try:
            return self._answer(state, active, now)
        except Exception as e:  # a bug: no command (the plant holds), fault until the next deployment
            if self.mode != "fault":
                self.notes.append(("fault", f"fault in the control cycle: {type(e).__name__}: {e}"))
            self.mode = "fault"
            return None

    def _valid(self, state: JointState, active: Active) -> bool:
        """Whether the active deployment serves ``state`` (else the drop is counted)."""
        if state.q.size != active.model.dof:
            self.drop("dof")
        elif state.status == "safe_stop":
            self.drop("plant_safe_stop")
        elif state.deployment_id not in self._accepted:
            self.drop("deployment")
        elif self.last_seq is not None and state.seq < self.last_seq:
            self.drop("out_of_order")
        else:
            return True
        return False

    def _answer(self, state: JointState, active: Active, now: float) -> TorqueCommand | None:
        self._last_valid = now
        if self._state_fault:
            self._recover(active)
        if self.mode == "fault":
            return None
        if state.seq == self.last_seq:  # a lockstep plant re-publishing a state already answered
            return self.last_command
        if self.last_seq is not None and state.seq > self.last_seq + 1:
            self.drop("skipped", state.seq - self.last_seq - 1)  # superseded, or lost on the bus
        elif self.realtime and self.last_seq is not None and now - self.last_arrival > DEADLINE_PERIODS * active.period:
            self.missed_deadlines += 1
        timer = self.timer
        t0 = timer() if timer else 0.0
        ref = self._reference(state, active)
        result = active.controller.step(state.q, state.qd, ref)
        t1 = timer() if timer else 0.0
        try:  # the final guard: finite, within the torque limits and the rate from the last command
            tau = guard_torque(result.tau, self._last_tau, active.model.limits.torque, active.max_step)
        except InputError as e:
            raise RuntimeError(f"controller produced an invalid torque {result.tau}: {e}") from None  # never sent
        if timer:
            self.step_s, self.guard_s = t1 - t0, timer() - t1
        for name in result.diagnostics.flags:
            self.flag(name)
        self._last_tau = tau
        self.last_command = TorqueCommand(state.seq, tau, active.id)
        self.cycles += 1
        self.last_seq, self.last_arrival, self.time = state.seq, now, state.time
        self.q, self.q_d, self.step = state.q, ref.q, result
        return self.last_command

    def sent(self, latency_s: float) -> None:
        """A command went out ``latency_s`` after its state arrived."""
        self.latency_s[self.latency_count % LATENCY_WINDOW] = latency_s
        self.latency_count += 1

    def _reference(self, state: JointState, active: Active) -> Reference:
        """The reference of this cycle, after applying the requests posted since the last one."""
        if self.hold is None:  # first state after a (re)deploy
            self.hold = hold_at(state.q)
            self.resume_at = state.time + SETTLE_S
        motion, self._motion = self._motion, None
        if motion is not None:
            self._start(motion, state, active)
        setpoint, self._setpoint = self._setpoint, None
        if setpoint is not None and setpoint[0] is active:
            self.mode, self.stream, self.stream_age, self.resume = "stream", setpoint[1], 0, None
        if self.mode == "stream":
            self.stream_age += 1
            if self.stream_age <= self.stream_timeout:
                return self.stream
            self.mode, self.hold = "hold", hold_at(self.stream.q)
            self.flag("stream_timeout")
        if self.mode in ("trajectory", "move"):
            t = state.time - self.t0
            if t < 0:  # the plant's clock restarted
                self.t0, t = state.time, 0.0
            if self.mode == "move":
                limit = self.trajectory.duration
            else:
                limit = self.request.duration_s if self.request is not None and self.request.duration_s else math.inf
            if t <= limit:
                return self.trajectory.sample(t)
            self.mode, self.hold = "hold", hold_at(self.trajectory.sample(limit).q)
        if self.resume is not None and state.time >= self.resume_at:
            request, self.resume = self.resume, None
            try:
                trajectory = named_trajectory(request.name, active.model, self.hold.q, self.named)
            except InputError as e:
                self.notes.append(("trajectory", f"cannot resume trajectory {request.name!r} on "
                                                 f"{active.model.name!r}: {e}"))
                self.flag("trajectory_refused")
            else:
                self.mode, self.trajectory, self.request, self.t0 = "trajectory", trajectory, request, state.time
                return trajectory.sample(0.0)
        return self.hold

    def _start(self, motion, state: JointState, active: Active) -> None:
        """Apply a motion posted since the last cycle (one made for another deployment is superseded)."""
        owner, request, planned = motion
        if owner is not active:
            self._report(request, "superseded", f"deployment {active.id!r} took over before it started")
            return
        if planned is None:  # posted before the first state: it starts here
            try:
                planned = self._plan(request, active, np.asarray(state.q))
            except InputError as e:
                self.flag("trajectory_refused")
                self.notes.append(("trajectory", f"trajectory request refused: {e}"))
                self._report(request, "refused", str(e))
                return
        mode, trajectory = planned
        self.resume = None
        if mode == "hold":
            self.mode = "hold"
            if len(self.q_d):
                self.hold = hold_at(self.q_d)
        else:
            self.mode, self.trajectory, self.request, self.t0 = mode, trajectory, request, state.time
        self._report(request, "started")

    # -- the state watchdog --------------------------------------------------------------------
    def check_watchdog(self, now: float) -> tuple[bool, float]:
        """(whether the watchdog fired now, seconds until it is to be checked again)."""
        active, last = self.active, self._last_valid
        if active is None or last is None or self._state_fault or self._watch_paused:
            return False, WATCHDOG_IDLE_S
        remaining = last + active.state_timeout_s - now
        if remaining > 0:
            return False, remaining
        self._fault_resume = self.request if self.mode == "trajectory" else self.resume if self.mode == "hold" else None
        self._state_fault = True
        self.mode = "fault"
        self.last_seq = None  # a restarted plant counts from 1 again
        self.trips += 1
        self.flag("state_timeout")
        self.notes.append(("fault", f"fault: no valid state for {active.state_timeout_s * 1e3:.0f} ms; no commands "
                                    "until the plant is back"))
        return True, WATCHDOG_IDLE_S

    def _recover(self, active: Active) -> None:
        """The plant is back: fresh integral and tuner, hold, then resume."""
        self._state_fault = False
        active.controller.reset()
        resume = self._fault_resume if self._fault_resume is not None and self._fault_resume.kind == "named" else None
        self._restart(resume, self.stream_timeout)
        self.flag("state_recovered")
        self.notes.append(("recovered", "the plant is back: holding its position"))

    # -- diagnostics ---------------------------------------------------------------------------
    def latency_percentiles_us(self) -> tuple[float, float]:
        n = min(self.latency_count, LATENCY_WINDOW)
        if n == 0:
            return 0.0, 0.0
        p50, p99 = np.percentile(self.latency_s[:n], (50, 99))
        return float(p50 * 1e6), float(p99 * 1e6)

    def diagnostics(self) -> Diagnostics:
        """The diagnostics message now: the flag counts since start, and the flags raised since the last call."""
        active, counts, reported = self.active, dict(self.flag_counts), self._reported
        self._reported = counts
        d = self.step.diagnostics if self.step is not None else None
        p50, p99 = self.latency_percentiles_us()
        q, q_d = list(map(float, self.q)), list(map(float, self.q_d))
        return Diagnostics(
            time=self.time, deployment_id=active.id if active else "", mode=self.mode if active else "idle",
            kappa_c=d.kappa_c if d else 0.0, kappa_eff=d.kappa_eff if d else 0.0,
            rho_norm=d.rho_norm if d else 0.0, psd_max=d.psd_max if d else None,
            error_norm=d.error_norm if d else 0.0, loop_us_p50=p50, loop_us_p99=p99,
            missed_deadlines=self.missed_deadlines, cycles=self.cycles, dropped=dict(self.dropped),
            flags=sorted(name for name, n in counts.items() if n != reported.get(name, 0)),
            dof=active.model.dof if active else 0,
            q=q if len(q) == len(q_d) else [], q_d=q_d if len(q) == len(q_d) else [],
            rate_limited=self.rate_limited, xi_bound=d.xi_bound if d else 0.0, flag_counts=counts,
            motions=[dict(m) for m in self.motions])
