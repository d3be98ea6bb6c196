"""services/plant_sim paths the plant contract does not reach: the lockstep plant's wall-clock
watchdog (its minimum time, on an injected command clock) and its braking in the safe state, the
realtime clock's catch-up skip after a stall (MAX_LAG_PERIODS), and the rebuild at rest when only the
plant spec of a deployment changes. The plant runs in this process on a private bus; the test calls
its cycle and offers its commands."""
from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from services.plant_sim import loop as plant_sim
from shared.model.assembly import load_assembly
from shared.model.plant_spec import PlantSpec
from shared.wire.messages import DeploymentMsg, TorqueCommand
from stacks import PrivateBus
from waiting import wait_for

RATE_HZ = 1000.0
PANDA = load_assembly("panda").to_dict()


@pytest.fixture
def sim_on_bus():
    """A factory of SimPlants on one private bus; all closed at the end."""
    bus, sims = PrivateBus(), []

    def make(clock: str) -> plant_sim.SimPlant:
        log: list[str] = []
        sim = plant_sim.SimPlant("sim-paths", clock, PlantSpec(), zenoh_port=bus.port, log=log.append)
        sim.log = log
        sims.append(sim)
        return sim
    try:
        yield make
    finally:
        for sim in sims:
            sim.close()
        bus.close()


def _deploy(sim, dep_id: str, plant: dict | None = None) -> None:
    sim.adapter.deploy(DeploymentMsg(dep_id, PANDA, {"rate_hz": RATE_HZ}, plant or {}))


def _answer(sim, dep_id: str, now: float) -> None:
    """A zero-torque command for the latest state, arriving at ``now`` (monotonic clock); must be taken."""
    state = sim.adapter.last_state
    assert sim.adapter.offer(TorqueCommand(state.seq, np.zeros(7), dep_id), now) is None


def test_lockstep_watchdog_waits_its_minimum_then_the_plant_brakes_to_rest(sim_on_bus):
    sim = sim_on_bus("lockstep")
    _deploy(sim, "d-lw")
    assert sim.cycle()  # the new robot's first state
    for _ in range(300):  # 0.3 s under zero torque: the arm falls (each command steps one period)
        _answer(sim, "d-lw", time.monotonic())
    plant = sim.robot.plant
    falling = np.abs(plant.true_state()[1]).max()
    assert falling > 0.5, falling
    # the command clock is injected: the last command 'arrived' half the minimum ago -> still running
    _answer(sim, "d-lw", time.monotonic() - 0.5 * plant_sim.LOCKSTEP_WATCHDOG_MIN_S)
    sim.cycle()
    assert sim.adapter.mode == "running"
    # ... and well beyond the minimum (20 periods are 20 ms, far less): the watchdog fires at once
    _answer(sim, "d-lw", time.monotonic() - 2.0 * plant_sim.LOCKSTEP_WATCHDOG_MIN_S)
    stepped = plant.time
    sim.cycle()
    assert sim.adapter.mode == "safe" and sim.adapter.status()["trips"] == 1
    assert any("safe state: no valid command for 20 control periods (wall clock" in line for line in sim.log)
    # braking: without commands the lockstep plant advances one period per cycle under the hold torque
    for _ in range(1000):
        sim.cycle()
    assert plant.time == pytest.approx(stepped + 1001 / RATE_HZ)
    assert np.abs(plant.true_state()[1]).max() < 0.02 * falling
    state = sim.adapter.last_state
    assert (state.status, state.deployment_id) == ("safe_stop", "")
    assert sim.adapter.offer(TorqueCommand(state.seq, np.zeros(7), "d-lw"), time.monotonic()) == "safe_state"


def test_realtime_plant_skips_ahead_after_a_stall_instead_of_catching_up(sim_on_bus):
    sim = sim_on_bus("realtime")
    ticks: list[float] = []
    cycle = sim.cycle

    def timed_cycle() -> bool:
        robot = cycle()
        ticks.append(time.monotonic())
        return robot
    sim.cycle = timed_cycle
    _deploy(sim, "d-rt")
    runner = threading.Thread(target=sim.run)
    runner.start()
    try:
        period = 1.0 / RATE_HZ
        wait_for(lambda: len(ticks) > 200, "the realtime plant ticking")
        stall_s = 100 * plant_sim.MAX_LAG_PERIODS * period
        with sim.adapter.lock:  # the plant's loop is held up on purpose for a stall of 1 s
            time.sleep(stall_s)
        resumed = len(ticks)
        wait_for(lambda: len(ticks) > resumed + 100 and ticks[-1] - ticks[resumed] > 0.1, "ticks after the stall")
    finally:
        sim.stop.set()
        runner.join(10)
    stalled = int(np.argmax(np.diff(ticks))) + 1  # the tick that waited for the lock
    assert ticks[stalled] - ticks[stalled - 1] >= 0.9 * stall_s
    after = np.array(ticks[stalled:])
    burst = int(np.sum(after <= after[0] + 0.1))
    # without the skip the loop would work off the 1000 periods it is behind back to back
    print(f"{burst} ticks within 0.1 s after a {stall_s:g} s stall (the clock: {0.1 / period:g})")
    assert burst <= 0.1 / period + plant_sim.MAX_LAG_PERIODS + 1, burst


def test_a_new_plant_spec_rebuilds_the_robot_at_rest_and_the_same_one_relabels(sim_on_bus):
    sim = sim_on_bus("lockstep")
    _deploy(sim, "d-a", {"payload_kg": 1.0})
    sim.cycle()
    for _ in range(100):
        _answer(sim, "d-a", time.monotonic())
    first = sim.robot
    assert first.plant.time == pytest.approx(0.1) and np.abs(first.plant.true_state()[1]).max() > 0.1
    # the same assembly and plant spec under a new id: relabelled, the physics goes on
    _deploy(sim, "d-b", {"payload_kg": 1.0})
    assert sim.robot is first and sim.adapter.mode == "running"
    assert any("deployment 'd-b': same robot, relabelled" in line for line in sim.log)
    _answer(sim, "d-b", time.monotonic())
    assert first.plant.time == pytest.approx(0.101)
    # only the plant spec differs: a new MuJoCo robot, at rest from time 0, waiting for its first command
    seq_before = sim.adapter.last_state.seq
    _deploy(sim, "d-c", {"payload_kg": 2.0})
    rebuilt = sim.robot
    assert rebuilt is not first and rebuilt.key[1]["payload_kg"] == 2.0
    assert rebuilt.plant.time == 0.0 and not np.any(rebuilt.plant.true_state()[1])
    assert sim.adapter.mode == "waiting"
    assert any("running 'panda' (7 joints)" in line and "deployment 'd-c'" in line for line in sim.log)
    # a command answering the old robot's state is refused; the rebuilt robot's first state is answered
    assert sim.adapter.offer(TorqueCommand(seq_before, np.zeros(7), "d-c"), time.monotonic()) == "seq_repeated"
    sim.cycle()
    _answer(sim, "d-c", time.monotonic())
    assert sim.adapter.mode == "running" and rebuilt.plant.time == pytest.approx(0.001)


def test_a_robot_deployed_again_starts_anew_on_its_model_built_before(sim_on_bus):
    """Back to an earlier robot (another one ran in between): a new plant at rest from time 0, its
    compiled MuJoCo model reused (not built again), the earlier plant's state left as it was."""
    sim = sim_on_bus("lockstep")
    _deploy(sim, "d-1")
    sim.cycle()
    for _ in range(50):
        _answer(sim, "d-1", time.monotonic())
    first = sim.robot
    _deploy(sim, "d-2", {"payload_kg": 2.0})  # another robot in between
    sim.cycle()
    _deploy(sim, "d-3")  # the first robot again
    again = sim.robot
    assert again is not first and again.key == first.key and again.plant is not first.plant
    assert again.plant._mj is first.plant._mj  # not compiled again
    assert again.plant.time == 0.0 and not np.any(again.plant.true_state()[1]) and sim.adapter.mode == "waiting"
    assert first.plant.time == pytest.approx(0.05)
    sim.cycle()  # its first state, then it runs as a new robot does
    _answer(sim, "d-3", time.monotonic())
    assert sim.adapter.mode == "running" and again.plant.time == pytest.approx(0.001)
