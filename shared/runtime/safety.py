"""The plant's side of the bus contract as pure per-cycle logic (docs/plant-contract.md): the
command gate with its watchdogs (counted in published states, or on a wall clock passed in) and safe
state, and the final torque guard (limits and rate). No I/O and no clock of its own: used by every
plant through services.plant_adapter (MuJoCo, ROS 2, Franka) and, for the guard, by the controller.

The torque-rate limit is the modules' own ``limits.torque_rate`` times the control period; a joint
whose module gives none (inf) is unlimited in rate and only the torque limit applies. There is no
fallback rate."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import pinocchio as pin

from shared.core.errors import InputError
from shared.model.dynamics import gravity_torque, pinocchio_model
from shared.model.robot import RobotModel
from shared.wire.messages import TorqueCommand

DEFAULT_WATCHDOG_PERIODS = 20
# the safe state's hold torque damps each joint with this fraction of its torque limit at its velocity limit
HOLD_DAMPING_FRACTION = 0.5
# the gate's mode as JointState.status (shared.wire.messages.PLANT_STATUSES)
WIRE_STATUS = {"idle": "waiting", "waiting": "waiting", "running": "ok", "safe": "safe_stop"}


@dataclass(frozen=True, eq=False)
class PlantDeployment:
    """What a plant keeps of a deployment: id, model, control period, the nominal Pinocchio model
    (for the safe state's hold torque), the adapter's own context (e.g. a joint-name mapping, the
    simulated robot), whether the robot starts afresh with it (``restart``: a simulator rebuilt at
    rest; no hand-over from the previous deployment) and its own watchdog (periods; None: the gate's)."""

    id: str
    model: RobotModel
    period_s: float
    pin_model: pin.Model
    context: Any = None
    restart: bool = False
    watchdog_periods: int | None = None


def plant_deployment(spec, context: Any = None, **kw) -> PlantDeployment:
    """What a plant keeps of ``spec`` (a ``DeploymentSpec``: its id, nominal model and control period;
    read by attribute, so the gate does not import the controller's settings), with the adapter's
    ``context``; ``kw``: the other PlantDeployment fields."""
    return PlantDeployment(spec.id, spec.model, spec.period_s, pinocchio_model(spec.model), context, **kw)


def guard_torque(tau: np.ndarray, last: np.ndarray, limit: np.ndarray, max_step: np.ndarray) -> np.ndarray:
    """``tau`` within ``max_step`` of ``last`` (torque rate), then within ``±limit``; the torque limit
    wins where both cannot hold. InputError if the result is not finite or not within the limits."""
    # eq. 4: the input u a plant really applies, bounded in value and in rate
    u = np.asarray(tau, dtype=float)
    if u.shape != limit.shape:
        raise InputError("plant torque guard", f"torque of shape {u.shape}, the robot has {limit.size} joints")
    u = np.maximum(u, last - max_step)  # one new array, then in place (NaN propagates to the check)
    np.minimum(u, last + max_step, out=u)
    np.minimum(u, limit, out=u)
    np.maximum(u, -limit, out=u)
    if not (np.isfinite(u).all() and (np.abs(u) <= limit).all()):
        raise InputError("plant torque guard", "torque is not finite or not within the torque limits")
    return u


def _check_watchdog(periods) -> None:
    if isinstance(periods, bool) or not isinstance(periods, int) or periods < 1:
        raise InputError("plant watchdog_periods", f"must be a positive integer, got {periods!r}")


class CommandGate:
    """The command side of one plant: per-cycle state, no I/O, not thread-safe (PlantAdapter locks).

    Modes: ``idle`` (no deployment yet), ``waiting`` (deployed, no valid command yet: nothing is
    applied and the watchdog is not armed), ``running`` (valid commands arrive), ``safe`` (the
    watchdog fired: the stale command is no longer applied, the plant holds; only a fresh deployment
    or ``resume()`` leaves it). In ``idle`` and ``safe`` the published states echo deployment id "".

    Two watchdogs, both pure: ``state_published`` counts the states published without a valid command
    (a plant that publishes once per period), ``wall_clock_watchdog(now, min_s)`` compares the time
    passed in with that of the last valid ``offer`` (a plant that publishes only in answer to commands).
    """

    def __init__(self, watchdog_periods: int = DEFAULT_WATCHDOG_PERIODS, limit_rate: bool = True):
        _check_watchdog(watchdog_periods)
        self.default_watchdog_periods = watchdog_periods
        self.watchdog_periods = watchdog_periods  # the current deployment's, else the default
        self.limit_rate = limit_rate
        self.deployment: PlantDeployment | None = None
        self.mode = "idle"
        self.latest_seq = 0  # seq of the latest published state (seqs start at 1)
        self.last_command_seq = 0
        self.last_command_time = 0.0  # the ``now`` of the last valid offer (the wall-clock watchdog)
        self.periods_without_command = 0
        self.applied: np.ndarray | None = None  # the last torque let through (or hold torque)
        self.dropped: dict[str, int] = {}  # refused commands by reason
        self.trips = 0
        self.trip_reason = ""
        self._grace_id: str | None = None  # the previous deployment, accepted until the new one commands
        self._pin_data: pin.Data | None = None
        self._max_step: np.ndarray | None = None  # torque change allowed per period, set at deploy

    @property
    def dof(self) -> int | None:
        return None if self.deployment is None else self.deployment.model.dof

    @property
    def echo_id(self) -> str:
        """The deployment id the published states carry."""
        return "" if self.mode in ("idle", "safe") else self.deployment.id

    @property
    def status(self) -> str:
        """The JointState.status the published states carry."""
        return WIRE_STATUS[self.mode]

    def deploy(self, deployment: PlantDeployment) -> None:
        """Switch to a fresh deployment (this leaves the safe state). With the same joint count a
        running plant keeps running, and the previous deployment's commands stay valid until the
        first command of the new one arrives; otherwise, and always for a ``restart`` (the robot
        rebuilt at rest), the plant waits for its first command, from zero torque, and a restart
        refuses commands answering states published before it (they were another robot's)."""
        if deployment.watchdog_periods is not None:
            _check_watchdog(deployment.watchdog_periods)
        old = self.deployment
        same_joints = old is not None and old.model.dof == deployment.model.dof and not deployment.restart
        keep_running = same_joints and self.mode == "running"
        self._grace_id = old.id if keep_running else None
        if not same_joints or self.applied is None:
            self.applied = np.zeros(deployment.model.dof)
        if deployment.restart:
            self.last_command_seq = self.latest_seq
        self.deployment = deployment
        self.watchdog_periods = deployment.watchdog_periods or self.default_watchdog_periods
        self._pin_data = deployment.pin_model.createData()
        limits = deployment.model.limits
        # the modules' own rate limit; inf (a module without one) stays inf: unlimited in rate
        self._max_step = (limits.torque_rate * deployment.period_s if self.limit_rate
                          else np.full(limits.torque.shape, np.inf))
        self.periods_without_command = 0
        self.mode = "running" if keep_running else "waiting"

    @property
    def max_step(self) -> np.ndarray | None:
        """The torque change the guard allows per period (rate limit times period; inf: unlimited)."""
        return None if self._max_step is None else self._max_step.copy()

    def resume(self) -> bool:
        """Leave the safe state for ``waiting`` (explicit operator resume); False if not in it."""
        if self.mode != "safe":
            return False
        self.mode = "waiting"
        self.periods_without_command = 0
        return True

    def state_published(self, seq: int) -> str | None:
        """One control period: the state ``seq`` went out. The trip reason if the watchdog fires now."""
        self.latest_seq = seq
        if self.mode != "running":
            return None
        self.periods_without_command += 1
        if self.periods_without_command > self.watchdog_periods:
            return self.trip(f"no valid command for {self.watchdog_periods} control periods")
        return None

    def wall_clock_watchdog(self, now: float, min_s: float = 0.0) -> str | None:
        """The watchdog on a wall clock, for a plant that publishes states only in answer to commands
        (a lockstep simulator): while running, trip when no valid command came for ``watchdog_periods``
        control periods, and for at least ``min_s``, before ``now`` (the clock of ``offer``'s ``now``).
        The trip reason if it fires now."""
        if self.mode != "running":
            return None
        limit = max(self.watchdog_periods * self.deployment.period_s, min_s)
        if now - self.last_command_time > limit:
            return self.trip(f"no valid command for {self.watchdog_periods} control periods "
                             f"(wall clock, {limit:g} s)")
        return None

    def trip(self, reason: str) -> str:
        """Enter the safe state."""
        self.mode = "safe"
        self.trips += 1
        self.trip_reason = reason
        self._grace_id = None
        return reason

    def reject(self, reason: str) -> None:
        self.dropped[reason] = self.dropped.get(reason, 0) + 1

    def refusal(self, cmd: TorqueCommand) -> str | None:
        """Why ``cmd`` is not valid now, or None."""
        if self.mode == "idle":
            return "no_deployment"
        if self.mode == "safe":
            return "safe_state"
        if cmd.deployment_id != self.deployment.id and (self._grace_id is None or cmd.deployment_id != self._grace_id):
            return "deployment_id"
        if cmd.tau.shape != (self.deployment.model.dof,):
            return "dof"
        if cmd.seq > self.latest_seq:
            return "seq_ahead"
        if cmd.seq <= self.last_command_seq:
            return "seq_repeated"
        if self.latest_seq - cmd.seq >= self.watchdog_periods:
            return "stale"
        return None

    def offer(self, cmd: TorqueCommand, now: float = 0.0) -> tuple[np.ndarray | None, str | None]:
        """(the guarded torque to apply, None) for a valid command, else (None, the refusal reason).
        ``now``: when it arrived, on the clock of ``wall_clock_watchdog`` (unused otherwise)."""
        reason = self.refusal(cmd)
        if reason is None:
            try:
                u = guard_torque(cmd.tau, self.applied, self.deployment.model.limits.torque, self._max_step)
            except InputError:
                reason = "not_finite"
        if reason is not None:
            self.reject(reason)
            return None, reason
        self.applied = u
        self.last_command_seq = cmd.seq
        self.last_command_time = now
        self.periods_without_command = 0
        self.mode = "running"
        if cmd.deployment_id == self.deployment.id:
            self._grace_id = None
        return u, None

    def torque(self) -> np.ndarray | None:
        """The torque to apply this period (zero-order hold of the last valid command) while running."""
        return self.applied.copy() if self.mode == "running" else None

    def hold_torque(self, q, qd) -> np.ndarray:
        """The safe state's torque: nominal gravity minus joint damping, guarded like a command."""
        # eq. 4 at the reference qdd = 0 with nominal g0: u = g0(q) - D qd brakes the arm and holds it
        d = self.deployment
        limits = d.model.limits
        damping = HOLD_DAMPING_FRACTION * limits.torque / limits.velocity
        u = gravity_torque(d.pin_model, self._pin_data, np.asarray(q, dtype=float)) - damping * np.asarray(qd, float)
        self.applied = guard_torque(u, self.applied, limits.torque, self._max_step)
        return self.applied.copy()
