"""Live reconfiguration of the simulated robot (``mrrctl plant reconfigure``, key ``Keys.reconfigure``).

A ReconfigureRequest names the new chain (module IDs, optionally another library). The plant builds
it first, from the module library, mounted as the chain it replaces (``shared.model.topology.remounted``)
and perturbed by the running plant spec; one it cannot build (an unknown module, connectors that do
not mate) is refused, logged and counted, and the running chain is not touched. Otherwise the plant
stops safely: the safe state, braking (the gate's hold torque) until no joint moves faster than
STOPPED_RAD_S (at most STOP_TIMEOUT_S), then swaps to the new chain and stays in its safe state
(states "safe_stop", deployment id "") until a deployment for it arrives. Its first state shows the
new topology (SimPlant publishes it).
"""
from __future__ import annotations

import time

import numpy as np

from services.bus import Mailbox
from services.runtime import LimitedLog, background_thread
from shared.core.errors import InputError
from shared.model.topology import chain_of, remounted
from shared.runtime.deployment import DeploymentSpec, deployment_spec
from shared.wire.messages import DeploymentMsg, ReconfigureRequest, decode

STOPPED_RAD_S = 0.01  # the old chain counts as stopped when no joint moves faster (true velocity)
STOP_TIMEOUT_S = 2.0  # braking takes at most this long; then the chain is swapped anyway (at rest)
POLL_S = 0.2  # the worker checks this often whether the plant stopped


class Reconfigurer:
    """The reconfiguration input of a ``SimPlant``: requests are handled one at a time on a worker."""

    def __init__(self, sim, log):
        self.sim, self._log = sim, log
        self._refusal_log = LimitedLog(log)  # hostile requests must not flood the log
        self.dropped: dict[str, int] = {}  # refused requests by reason: invalid, refused
        self._requests = Mailbox()
        adapter = sim.adapter
        self._sub = adapter.session.declare_subscriber(adapter.keys.reconfigure,
                                                       lambda sample: self._requests.put(sample.payload.to_bytes()))
        background_thread(self._work, "plant-reconfigure")  # a rebuild must not hold the plant's CPU from its loop

    def entities(self) -> tuple:
        return (self._sub,)

    def _work(self) -> None:
        while not self.sim.stop.is_set():
            data = self._requests.take(timeout=POLL_S)
            if data is not None:
                self.handle(data)

    def handle(self, data: bytes) -> bool:
        """One request: decoded, built, then the stop and the swap; False (logged, counted) if refused."""
        try:
            request = decode(data, ReconfigureRequest)
        except InputError as e:
            return self._refuse("invalid", f"reconfiguration request refused: {e}")
        try:
            spec = self._new_chain(request)
        except InputError as e:
            return self._refuse("refused", f"reconfiguration refused, keeping the running chain: {e}")
        self._stop_safely()
        self._swap(spec)
        return True

    def _refuse(self, reason: str, text: str) -> bool:
        self.dropped[reason] = self.dropped.get(reason, 0) + 1
        self._refusal_log(reason, text)
        return False

    def _new_chain(self, request: ReconfigureRequest) -> DeploymentSpec:
        """The plant-side deployment (id "") of the requested chain, built; InputError if it cannot be."""
        robot = self.sim.robot
        if robot is None:
            raise InputError("reconfigure", "the plant runs no chain yet")
        mounted, plant = robot.key
        library = request.library or mounted["library"]
        if chain_of(mounted) == (library, tuple(request.modules)):
            raise InputError("reconfigure.modules", f"{request.modules} is the running chain")
        body = remounted(mounted, library, request.modules, "reconfigured")
        return deployment_spec(DeploymentMsg("", body, {"rate_hz": plant["rate_hz"]}, plant))

    def _stop_safely(self) -> None:
        """The safe state, braking until the chain stands (or STOP_TIMEOUT_S)."""
        adapter = self.sim.adapter
        with adapter.lock:
            adapter.gate.trip("reconfiguring: braking before the chain is swapped")
        self._log("safe state: reconfiguring; braking before the chain is swapped")
        deadline = time.monotonic() + STOP_TIMEOUT_S
        while time.monotonic() < deadline and not self.sim.stop.wait(0.01):
            with adapter.lock:
                robot = self.sim.robot
                if robot is None or np.max(np.abs(robot.plant.true_state()[1])) < STOPPED_RAD_S:
                    return

    def _swap(self, spec: DeploymentSpec) -> None:
        """The new chain, built, then at rest in the safe state: under the lock, so that no deployment
        comes between."""
        adapter = self.sim.adapter
        prepared = adapter.prepare(spec)
        with adapter.lock:
            adapter.install(prepared)
            adapter.gate.trip(f"reconfigured to {list(spec.assembly.modules)}: waiting for a deployment of it")
        self._log(f"reconfigured to {spec.assembly.library} {list(spec.assembly.modules)}; safe state until "
                  "a deployment for it arrives")
