"""A Franka arm (Panda, FR3) as an mrrctl plant, through Franka's Python bindings ``pylibfranka``.

1 kHz torque control, as in the paper's Sec. V experiment: every period the adapter reads the robot
state, publishes it as mrrctl JointState, and writes the latest valid TorqueCommand. All robot I/O
is in ``FrankaIO``; ``FrankaAdapter`` is the loop around it.

Two things of the Franka Control Interface (FCI) shape what is sent:
- the FCI adds gravity compensation itself, so the torque sent is the command minus libfranka's
  gravity vector (its friction compensation is the robot's own and is not modelled here);
- pylibfranka 0.21's active torque control (``start_torque_control``/``writeOnce``) does not rate
  limit: libfranka's ``limit_rate`` belongs to its callback control loop, which the bindings do not
  expose. The adapter applies the same limit, libfranka's ``kMaxTorqueRate`` against the last
  desired torque ``tau_J_d``, before every write.
A robot error (any franka exception) stops the adapter: reported, the robot stopped, no further command.

By default the controller runs in this process (``--control co-located``: 1 kHz leaves no room for a
network hop): each state read is answered in-process by the controller's own cycle and message
handling (services.cycle_host.CycleHost) and its command written in the same period; state,
command and diagnostics are still published, and deployments, trajectories and streamed references
still come over the bus. ``--control networked`` takes the commands of a controller service instead.

    python -m services.adapters.franka --robot NAME --address 172.16.0.2
"""
from __future__ import annotations

import argparse
import json
import threading
import time

import numpy as np
import pylibfranka

from services.bus import end_process, service_main, stop_on_signals
from services.cycle_host import CycleHost
from services.plant_adapter import DEFAULT_WATCHDOG_PERIODS, PlantAdapter, log_stderr
from services.runtime import CPU_LATENCY_DEVICE, request_cpu_latency
from services.topology_publisher import TopologyPublisher
from shared.core.errors import InputError
from shared.model.assembly import load_assembly
from shared.model.topology import chain_of
from shared.runtime.deployment import DeploymentSpec

CONTROLS = ("co-located", "networked")  # where the controller runs: here (default), or its own service
FRANKA_DOF = 7
FRANKA_RATE_HZ = 1000.0
FRANKA_PERIOD_S = 1e-3  # libfranka kDeltaT
FRANKA_MAX_TORQUE_RATE = 1000.0 - 1e-3  # N m/s, libfranka kMaxTorqueRate (rate_limiting.h)
# a torque within the limits up to rounding of the gravity subtraction
LIMIT_TOLERANCE_NM = 1e-9
FRANKA_ERRORS = (pylibfranka.FrankaException, pylibfranka.ControlException, pylibfranka.CommandException,
                 pylibfranka.NetworkException, pylibfranka.RealtimeException, pylibfranka.InvalidOperationException)


class FrankaIO:
    """The robot: everything mrrctl does through pylibfranka, and nothing else."""

    def __init__(self, address: str, realtime: bool = True):
        config = pylibfranka.RealtimeConfig.kEnforce if realtime else pylibfranka.RealtimeConfig.kIgnore
        self.robot = pylibfranka.Robot(address, config)
        self.model = self.robot.load_model()
        self._control = None

    @property
    def torque_control(self) -> bool:
        return self._control is not None

    def read(self):
        """The next robot state (the robot sends one per millisecond)."""
        return self._control.readOnce()[0] if self._control is not None else self.robot.read_once()

    def gravity(self, state) -> np.ndarray:
        return np.asarray(self.model.gravity(state), dtype=float)

    def start_torque_control(self) -> None:
        self._control = self.robot.start_torque_control()

    def write(self, tau: np.ndarray) -> None:
        self._control.writeOnce(pylibfranka.Torques(tau.tolist()))

    def finish(self) -> None:
        """End torque control with a zero torque: the robot's own controller holds the pose."""
        command = pylibfranka.Torques([0.0] * FRANKA_DOF)
        command.motion_finished = True
        control, self._control = self._control, None
        control.writeOnce(command)

    def stop(self) -> None:
        self._control = None
        self.robot.stop()


def robot_state(state) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """q, dq, tau_J_d and time (s) of a pylibfranka RobotState, checked."""
    arrays = []
    for name in ("q", "dq", "tau_J_d"):
        v = np.asarray(getattr(state, name), dtype=float)
        if v.shape != (FRANKA_DOF,) or not np.all(np.isfinite(v)):
            raise InputError(f"franka robot state.{name}", f"must be {FRANKA_DOF} finite numbers, got {v.tolist()}")
        arrays.append(v)
    t = float(state.time.to_sec())
    if not np.isfinite(t):
        raise InputError("franka robot state.time", f"must be finite, got {t}")
    return arrays[0], arrays[1], arrays[2], t


def franka_torque(tau: np.ndarray, gravity: np.ndarray, last_desired: np.ndarray, limit: np.ndarray,
                  torque_rate: np.ndarray) -> np.ndarray:
    """The FCI torque for the joint torque ``tau``: without the gravity the robot adds, at most
    ``torque_rate`` (and kMaxTorqueRate) times one period from ``last_desired`` (libfranka's
    limitRate), the total ``sent + gravity`` within ``±limit`` (which wins if both cannot hold)."""
    # eq. 4: u = tau_FCI + g(q), the FCI supplying g(q); rate limited as libfranka's limitRate
    step = np.minimum(torque_rate, FRANKA_MAX_TORQUE_RATE) * FRANKA_PERIOD_S
    sent = np.clip(tau - gravity, last_desired - step, last_desired + step)
    sent = np.clip(sent, -limit - gravity, limit - gravity)
    if not np.all(np.isfinite(sent)) or np.any(np.abs(sent + gravity) > limit + LIMIT_TOLERANCE_NM):
        raise InputError("franka torque", f"{sent.tolist()} is not finite or not within the torque limits")
    return sent


def accept_franka(spec: DeploymentSpec) -> None:
    model, settings = spec.model, spec.settings
    if model.dof != FRANKA_DOF:
        raise InputError(f"franka: assembly {model.name!r}", f"has {model.dof} joints, a Franka arm {FRANKA_DOF}")
    if settings.rate_hz != FRANKA_RATE_HZ:
        raise InputError("franka: settings.rate_hz",
                         f"is {settings.rate_hz:g} Hz, the FCI runs at {FRANKA_RATE_HZ:g} Hz")


class FrankaAdapter:
    """The 1 kHz loop between a ``FrankaIO`` and a ``PlantAdapter``. Before the first valid command
    of a deployment, and in the safe state, the robot is not torque controlled: its own controller
    holds the pose, and the adapter only publishes its state."""

    def __init__(self, robot: str, io, *, control: str = "co-located",
                 watchdog_periods: int = DEFAULT_WATCHDOG_PERIODS, zenoh_config=None, zenoh_port: int | None = None,
                 log=log_stderr):
        if control not in CONTROLS:
            raise InputError("--control", f"must be one of {list(CONTROLS)}, got {control!r}")
        self.io = io
        self._log = log
        networked = control == "networked"
        # the torque rate is limited here, on the torque sent (gravity-free), not on the command
        self.plant = PlantAdapter(robot, accept=accept_franka, limit_rate=False, watchdog_periods=watchdog_periods,
                                  networked=networked, zenoh_config=zenoh_config, zenoh_port=zenoh_port, log=log)
        self.host = None if networked else CycleHost(self.plant.session, robot, "realtime",
                                                     plant=self.plant,
                                                     log=lambda text: log(f"controller: {text}"))
        if self.host is not None:
            self.host.start()
        self.topology = TopologyPublisher(self.plant.session, self.plant.keys, "franka")
        self.topology.update(*chain_of(load_assembly("panda").to_dict()))  # its fixed chain: the panda assembly

    def cycle(self) -> None:
        """One period: read, publish (co-located: and answer), then command the robot or leave it to
        its own controller."""
        state = self.io.read()
        q, dq, last_desired, t = robot_state(state)
        self.plant.publish_state(q, dq, t)
        if self.host is not None:
            command = self.host.answer((self.plant.last_state,), time.perf_counter())
            if command is not None:
                self.plant.offer(command, time.monotonic())
        tau = self.plant.torque()
        if tau is None:
            if self.io.torque_control:
                self.io.finish()
            return
        if not self.io.torque_control:
            self.io.start_torque_control()  # the first command goes out next period
            return
        limits = self.plant.deployment.model.limits
        self.io.write(franka_torque(tau, self.io.gravity(state), last_desired, limits.torque, limits.torque_rate))

    def run(self, stop: threading.Event) -> int:
        """Cycle until ``stop`` is set (0) or the robot fails (1: reported, robot stopped)."""
        try:
            while not stop.is_set():
                self.cycle()
            if self.io.torque_control:
                self.io.finish()
            return 0
        except (*FRANKA_ERRORS, InputError) as e:
            self._log(f"franka {self.plant.keys.robot}: stopped on {type(e).__name__}: {e}")
            try:
                self.io.stop()
            except FRANKA_ERRORS as again:
                self._log(f"franka {self.plant.keys.robot}: stopping the robot failed too: {again}")
            return 1

    def close(self) -> None:
        if self.host is not None:
            self.host.join()
        self.plant.close(*self.topology.entities(), *(self.host.entities() if self.host is not None else ()))


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--robot", required=True, help="robot name on the mrrctl bus (keys mrrctl/NAME/...)")
    p.add_argument("--address", required=True, help="the robot's FCI address (IP or host name)")
    p.add_argument("--no-realtime", action="store_true",
                   help="do not require a real-time kernel (libfranka RealtimeConfig.kIgnore)")
    p.add_argument("--watchdog", type=int, default=DEFAULT_WATCHDOG_PERIODS, metavar="N",
                   help=f"periods without a valid command before the safe state (default {DEFAULT_WATCHDOG_PERIODS})")
    p.add_argument("--zenoh", metavar="CONFIG", help="Zenoh JSON5 config (default: services.bus's)")
    p.add_argument("--control", choices=CONTROLS, default="co-located",
                   help="co-located: the control cycle runs in this process, in the 1 kHz loop (default); "
                        "networked: commands come from a controller service over the bus")
    p.add_argument("--cpu-latency-us", type=int, default=0, metavar="US",
                   help="while it runs, keep every CPU out of idle states that take longer than US to leave "
                        "(a PM QoS request on /dev/cpu_dma_latency; default 0: idle CPUs poll; -1: none)")


def run(args) -> int:
    try:
        io = FrankaIO(args.address, realtime=not args.no_realtime)
    except FRANKA_ERRORS as e:
        log_stderr(f"franka {args.robot}: cannot connect to {args.address}: {type(e).__name__}: {e}")
        return 1
    adapter = FrankaAdapter(args.robot, io, control=args.control, watchdog_periods=args.watchdog,
                            zenoh_config=args.zenoh)
    if args.cpu_latency_us >= 0 and request_cpu_latency(args.cpu_latency_us) is None:  # held until the end
        log_stderr(f"franka {args.robot}: --cpu-latency-us {args.cpu_latency_us}: not permitted here (needs write "
                   f"access to {CPU_LATENCY_DEVICE}), running without")
    stop = threading.Event()
    stop_on_signals(stop)
    try:
        code = adapter.run(stop)
    finally:
        status = adapter.plant.status()
        adapter.close()
    log_stderr(f"franka {args.robot}: stopped: {json.dumps(status)}")
    return code


def main(argv: list[str] | None = None) -> int:
    return service_main("services.adapters.franka", __doc__.splitlines()[0], add_arguments, run, argv)


if __name__ == "__main__":
    end_process(main())
