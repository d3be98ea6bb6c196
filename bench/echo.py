"""The loop benchmark's transport floor: a process that answers every sample on ``<key>/ping`` at once
with the same bytes on ``<key>/pong``, on the same bus and the same receive path as the controller
(a queue emptied by one Python thread). ``python -m bench.echo KEY``; MRRCTL_ZENOH_PORT picks the
bus; SIGTERM / SIGINT end it."""
from __future__ import annotations

import sys
import threading

import zenoh

from services import bus


def answer(pings, pongs) -> None:
    try:
        while True:
            pongs.put(pings.recv().payload.to_bytes())
    except zenoh.ZError:  # the session closed
        pass


def main(key: str) -> int:
    stop = threading.Event()
    bus.stop_on_signals(stop)
    session = bus.open_session()
    pongs = session.declare_publisher(f"{key}/pong", express=True, priority=zenoh.Priority.REAL_TIME)
    pings = session.declare_subscriber(f"{key}/ping", zenoh.handlers.RingChannel(64))
    token = session.liveliness().declare_token(f"{key}/alive")
    threading.Thread(target=answer, args=(pings, pongs), daemon=True).start()
    stop.wait()
    bus.close_session(session, token, pongs)
    return 0


if __name__ == "__main__":
    bus.end_process(main(sys.argv[1]))
