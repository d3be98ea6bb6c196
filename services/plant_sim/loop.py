"""The simulated robot on the bus: a MuJoCo plant (``shared.sim.plant.Plant``) as a plant adapter.

It runs on ``services.plant_adapter.PlantAdapter``, the base of every plant (ROS 2 and Franka too):
the command gate (checks, refusals counted by reason and logged every DROP_LOG_S), the torque guard
(torque limits and the modules' own ``limits.torque_rate`` times the period; no rate limit where a
module gives none), the watchdogs and the safe state, the deployment echo and the resume are the
base's. This module steps MuJoCo and keeps the time:

``realtime``: every control period (wall clock) the latest command is applied (zero-order hold) and
the next state published; the physics waits (brakes on, the state re-published) until the first
command for the current robot; more than MAX_LAG_PERIODS behind, it skips ahead. ``lockstep``: one
period per valid command answering the current state (stepped on the receiving thread), the waiting
state re-published every REPUBLISH_S; the watchdog runs on the wall clock (the gate's
``wall_clock_watchdog``: no valid command for ``watchdog_periods`` periods and at least
LOCKSTEP_WATCHDOG_MIN_S). A deployment whose assembly or plant spec differs from what runs rebuilds
the plant at rest (a gate restart: waiting for a first command, from zero torque); otherwise it only
relabels. The plant spec's ``watchdog_periods`` is the deployment's watchdog.

In the safe state (states: "safe_stop", deployment id "") the plant advances at the wall-clock rate
under the gate's hold torque g0(q) - D qd (D = 0.5 tau_max / qd_max; D dt / M_ii < 0.5 for the
shipped robots at 1 kHz: a stable brake) until a fresh deployment or a ResumeRequest.

The chain the plant runs is its topology (services/topology_publisher.py), published with the first
state of every robot whose modules differ; ``mrrctl plant reconfigure`` swaps it live (reconfigure.py).

``--control co-located``: the controller runs in this process (services.cycle_host.CycleHost,
the controller service's own message handling): each state published is answered in-process, its
command published and offered to the gate at once, with no hop; deployments, trajectories, streamed
references and diagnostics travel on the usual keys. In lockstep the plant then steps as soon as the
command is made.
"""
from __future__ import annotations

import json
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from services.bus import end_process, stop_on_signals
from services.cycle_host import CycleHost
from services.plant_adapter import Accepted, PlantAdapter
from services.plant_sim.reconfigure import Reconfigurer
from services.runtime import tune_for_latency
from services.topology_publisher import TopologyPublisher
from shared.core.errors import InputError
from shared.core.recent import Recent
from shared.model.assembly import load_assembly
from shared.model.plant_spec import PlantSpec
from shared.model.topology import chain_of
from shared.runtime.deployment import DeploymentSpec, inputs_digest, plant_spec_of
from shared.sim.plant import Plant
from shared.wire.keys import robot_keys
from shared.wire.messages import DeploymentMsg

CLOCKS = ("realtime", "lockstep")
CONTROLS = ("networked", "co-located")  # where the controller runs: its own service on the bus, or here
REPUBLISH_S = 0.1  # lockstep: re-publish the waiting state this often (late joiners, lost samples)
# lockstep: the plant does not advance without a command, so no stale command is ever applied; the
# watchdog only has to notice a dead or hung controller, and must not latch on a scheduler stall of a
# loaded simulation machine: at least this long on the wall clock
LOCKSTEP_WATCHDOG_MIN_S = 0.5
MAX_LAG_PERIODS = 10  # realtime: when this far behind the wall clock, skip ahead instead of catching up
DROP_LOG_S = 1.0  # refused-command counts are logged at most this often, when they changed
IDLE_S = 0.005  # without a robot yet, the loop looks again this often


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
    parser.add_argument("--control", choices=CONTROLS, default="networked",
                        help="networked: the controller service answers the states over the bus; co-located: "
                             "the same control cycle runs in this process (default networked)")


def load_plant_spec(path: Path | None) -> PlantSpec:
    if path is None:
        return PlantSpec()
    try:
        return PlantSpec.from_dict(json.loads(path.read_text()), f"plant spec {path.name}")
    except FileNotFoundError:
        raise InputError("--plant-spec", f"file not found: {path}") from None
    except json.JSONDecodeError as e:
        raise InputError(f"plant spec {path.name}", f"not valid JSON: {e}") from None


@dataclass(frozen=True, eq=False)
class SimRobot:
    """A deployment's context: the MuJoCo plant and what it was built from (assembly, plant spec)."""

    plant: Plant
    key: tuple


class SimPlant:
    """The MuJoCo robot on a PlantAdapter. Every plant access holds ``adapter.lock``: the lockstep
    step runs in the command callback (a Zenoh thread), the clock on the thread calling ``run``."""

    def __init__(self, robot: str, clock: str, default_spec: PlantSpec, *, control: str = "networked",
                 zenoh_config=None, zenoh_port: int | None = None, log=log):
        if clock not in CLOCKS:
            raise InputError("--clock", f"must be one of {list(CLOCKS)}, got {clock!r}")
        if control not in CONTROLS:
            raise InputError("--control", f"must be one of {list(CONTROLS)}, got {control!r}")
        self.clock, self.default_spec, self._log = clock, default_spec, log
        self.stop = threading.Event()
        self._shown: SimRobot | None = None  # the robot whose states are on the bus
        self._q = self._qd = None  # its latest measured state
        self._built = Recent()  # plants built, by inputs_digest: a new one of the same is built like it
        networked = control == "networked"
        self.adapter = PlantAdapter(robot, accept=self._accept, watchdog_periods=default_spec.watchdog_periods,
                                    on_torque=self._lockstep_step if clock == "lockstep" and networked else None,
                                    networked=networked, zenoh_config=zenoh_config, zenoh_port=zenoh_port, log=log)
        self.host = None if networked else CycleHost(self.adapter.session, robot, clock,
                                                     plant=self.adapter)
        self.topology = TopologyPublisher(self.adapter.session, self.adapter.keys, "plant_sim")
        self.reconfigurer = Reconfigurer(self, self._log)

    @property
    def robot(self) -> SimRobot | None:
        d = self.adapter.deployment
        return None if d is None else d.context

    def _accept(self, spec: DeploymentSpec) -> Accepted:
        """(deployment worker) The same robot: relabel; another assembly or plant spec: rebuild at rest."""
        plant_spec = plant_spec_of(spec, self.default_spec)  # the plant samples at the control rate
        key = (spec.assembly.to_dict(), plant_spec.to_dict())
        current = self.robot
        if current is not None and current.key == key:
            self._log(f"deployment {spec.id!r}: same robot, relabelled")
            return Accepted(current, watchdog_periods=plant_spec.watchdog_periods)
        digest = inputs_digest(spec.assembly, plant=key[1])
        built = self._built.get(digest)
        plant = Plant(spec.assembly, plant_spec, like=built)
        if built is None:
            self._built.put(digest, plant)
        robot = SimRobot(plant, key)
        tune_for_latency()
        self._log(f"running {spec.assembly.name!r} ({robot.plant.dof} joints) at {plant_spec.rate_hz:g} Hz, "
                  f"deployment {spec.id!r}, clock {self.clock}")
        return Accepted(robot, restart=True, watchdog_periods=plant_spec.watchdog_periods)

    def _publish(self, robot: SimRobot) -> None:
        self._shown = robot
        self._q, self._qd = robot.plant.measure()
        self.adapter.publish_state(self._q, self._qd, robot.plant.time)
        if self.host is not None:
            self._answer_here()

    def _answer_here(self) -> None:
        """Co-located: the cycle answers the state just published; its command goes to the gate."""
        command = self.host.answer((self.adapter.last_state,), time.perf_counter())
        if command is not None:
            self.adapter.offer(command, time.monotonic())

    def _answered(self) -> bool:
        """Co-located: the latest state's command is in (lockstep: step now)."""
        gate = self.adapter.gate
        return self.host is not None and gate.mode == "running" and gate.last_command_seq == gate.latest_seq

    def _step(self, robot: SimRobot, tau) -> None:
        times = self.adapter.times
        start = time.perf_counter() if times is not None else 0.0
        robot.plant.step(tau)
        if times is not None:
            times.record("step", time.perf_counter() - start)
        self._publish(robot)

    def _lockstep_step(self, tau, robot: SimRobot) -> None:
        if robot is self._shown:  # a command for a rebuilt robot's first state comes after it is shown
            self._step(robot, tau)

    def cycle(self) -> bool:
        """One wall-clock control period; False if there is no robot yet."""
        a = self.adapter
        with a.lock:
            robot = self.robot
            if robot is None:
                return False
            if robot is not self._shown:  # a new robot, at rest: its first state
                self._publish(robot)
                self.topology.update(*chain_of(robot.key[0]))  # the chain it detects, if it changed
                return True
            if self.clock == "lockstep":
                a.wall_clock_watchdog(LOCKSTEP_WATCHDOG_MIN_S)
            tau = a.torque() if self.clock == "realtime" or self._answered() else None
            if tau is not None:
                self._step(robot, tau)
            elif a.mode == "safe":
                self._step(robot, a.hold_torque(self._q, self._qd))  # brake
            elif (self.clock == "realtime" or a.state_outdated
                  or time.monotonic() - a.last_publish >= REPUBLISH_S):
                a.republish()  # waiting: brakes on until the first command for this robot
                if self.host is not None:
                    self._answer_here()
            elif self.host is not None:
                self._answer_here()  # the cycle may have switched to the deployment it waits for
            return True

    def run(self) -> None:
        if self.host is not None:
            self.host.start()
        times = self.adapter.times
        next_tick = next_drop_log = time.monotonic()
        while not self.stop.is_set():
            shown = self._shown
            if not self.cycle():  # no robot yet
                if self.host is not None:
                    self.host.poll()  # a first deployment handed over
                self.adapter.installed.wait(IDLE_S)
                self.adapter.installed.clear()
                continue
            now = time.monotonic()
            if now >= next_drop_log:
                self.adapter.log_dropped()
                next_drop_log = now + DROP_LOG_S
            period = self.adapter.deployment.period_s
            if self.clock == "lockstep" and self.adapter.mode != "safe":
                if self.host is None:  # the plant steps on the commands' thread; a new robot shows at once
                    self.adapter.installed.wait(min(0.02, self.adapter.gate.watchdog_periods * period / 4))
                    self.adapter.installed.clear()
                elif not self._answered():
                    self.stop.wait(period)  # e.g. the controller is switching deployments
                continue
            # a new robot, or after lockstep waiting or a lag of MAX_LAG_PERIODS: the clock restarts now
            late = now - next_tick
            next_tick = (now if self._shown is not shown or late > MAX_LAG_PERIODS * period else next_tick) + period
            if next_tick > now:
                time.sleep(next_tick - now)
                if times is not None:
                    times.record("tick_late", time.monotonic() - next_tick)
        self.adapter.log_dropped()

    def close(self) -> None:
        self.stop.set()
        if self.host is not None:
            self.host.join()
        self.adapter.close(*self.reconfigurer.entities(), *self.topology.entities(),
                           *(self.host.entities() if self.host is not None else ()))


def run(args) -> int:
    """The service process: runs until SIGINT / SIGTERM, then closes its session and ends the process."""
    robot_keys(args.robot)  # bad input fails before the session opens
    spec = load_plant_spec(args.plant_spec)
    assembly = load_assembly(args.assembly) if args.assembly else None
    sim = SimPlant(args.robot, args.clock, spec, control=args.control, zenoh_config=args.zenoh)
    stop_on_signals(sim.stop)
    try:
        tune_for_latency()
        if assembly is not None:  # deployment id "": the states carry none until a deployment arrives
            sim.adapter.deploy(DeploymentMsg("", assembly.to_dict(), {"rate_hz": spec.rate_hz}, spec.to_dict()))
        sim.run()
    finally:
        sim.close()
    end_process(0)
