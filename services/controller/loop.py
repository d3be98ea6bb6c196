"""The controller service: ``shared.runtime.cycle.ControlCycle`` on the bus (JointState in, TorqueCommand out).

What the controller decides is the cycle's, and how its messages are handled is ``services.cycle_host.CycleHost``'s
(shared with a co-located plant); this shell only receives the states: the cycle thread answers the
states waiting in a ring, newest valid first, and hands the decoded states to the host.
"""
from __future__ import annotations

import threading
import time

import zenoh

from services import bus, stages
from services.cycle_host import CycleHost
from services.runtime import tune_for_latency
from shared.core.errors import InputError
from shared.runtime.cycle import CLOCKS
from shared.wire.keys import robot_keys
from shared.wire.messages import JointState, decode

STATE_QUEUE = 64  # states kept for the cycle thread (a flood of invalid ones must not push out the valid one)


def add_arguments(parser) -> None:
    parser.add_argument("--robot", required=True, help="robot name: keys mrrctl/<robot>/...")
    parser.add_argument("--zenoh", metavar="CONFIG", help="Zenoh JSON5 config (path or deploy/zenoh name)")
    parser.add_argument("--clock", choices=CLOCKS, default="realtime",
                        help="the plant's clock; missed deadlines are counted in realtime only")


class ControllerService(CycleHost):
    """A CycleHost whose states come from the bus."""

    def __init__(self, session: zenoh.Session, robot: str, clock: str = "realtime"):
        super().__init__(session, robot, clock)
        self._state_sub = session.declare_subscriber(self.keys.state, zenoh.handlers.RingChannel(STATE_QUEUE))
        threading.Thread(target=self._answer_states, name="control-cycle", daemon=True).start()  # ends at close

    def entities(self) -> tuple:
        return (self._state_sub, *super().entities())

    def _answer_states(self) -> None:
        """The cycle thread: the states waiting -> one command, until the session closes."""
        times = self.times
        while not self.stop.is_set():
            try:
                waiting = [self._state_sub.recv()]
            except zenoh.ZError:  # the session closed
                return
            while (sample := self._state_sub.try_recv()) is not None:
                waiting.append(sample)
            arrival = time.perf_counter()
            states, invalid = [], 0
            for sample in waiting:
                try:
                    states.append(decode(sample.payload.to_bytes(), JointState))
                except InputError:
                    invalid += 1
            if times is not None:
                times.record("decode", time.perf_counter() - arrival)
                sent = stages.sent_at(waiting[-1])
                if sent is not None:
                    times.record("wake", arrival - sent)
            self.answer(states, arrival, invalid)


def run(args) -> int:
    """The service process: runs until SIGINT / SIGTERM, then closes its session and ends the process."""
    robot_keys(args.robot)  # a bad name fails before the session opens
    session = bus.open_session(args.zenoh)
    service = ControllerService(session, args.robot, args.clock)
    tune_for_latency()
    bus.stop_on_signals(service.stop)
    service.start()
    try:
        while not service.stop.wait(0.5):
            pass
    finally:
        service.join()
        bus.close_session(session, *service.entities())
    bus.end_process(0)
