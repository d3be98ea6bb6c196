"""What the loop, multihost and soak benchmarks share: an assembly's deployment body with a scenario's
settings, and a recorder of one key's arrivals."""
from __future__ import annotations

import json
import time
from pathlib import Path

from services.bus import on_network_thread
from shared.wire.messages import decode

ROOT = Path(__file__).resolve().parents[1]


def assembly_body(name: str, scenario: str, watchdog_periods: int | None = None) -> dict:
    """An assembly body for POST /assemblies with the scenario's plant and control settings, and
    with both watchdogs (controller and plant) at ``watchdog_periods`` if given."""
    body = json.loads((ROOT / "deploy" / "assemblies" / f"{name}.json").read_text())
    data = json.loads((ROOT / "deploy" / "scenarios" / f"{scenario}.json").read_text())
    settings, plant = dict(data["control"]), dict(data["plant"])
    if watchdog_periods is not None:
        settings["watchdog_periods"] = plant["watchdog_periods"] = watchdog_periods
    return {**body, "settings": settings, "plant": plant}


class Arrivals:
    """The samples of one key with their arrival times (perf_counter), kept raw while ``recording``:
    decoding waits for the end, so that the observer loads the machine as little as it can."""

    def __init__(self, session, key: str):
        self.raw: list[tuple[float, bytes]] = []
        self.recording = False
        self._sub = session.declare_subscriber(key, on_network_thread(self._arrived))

    def _arrived(self, sample) -> None:
        if self.recording:
            self.raw.append((time.perf_counter(), sample.payload.to_bytes()))

    def first_by_seq(self, cls) -> dict[int, float]:
        """seq -> first arrival time (a lockstep plant re-publishes a state it waits on)."""
        times: dict[int, float] = {}
        for t, data in self.raw:
            times.setdefault(decode(data, cls).seq, t)
        return times

    def close(self) -> None:
        self._sub.undeclare()
