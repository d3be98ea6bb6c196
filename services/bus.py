"""The one place a Zenoh session is opened.

The config is a JSON5 file: the ``config`` argument (a path, or the name of a file in deploy/zenoh/),
else env ``MRRCTL_ZENOH_CONFIG``, else deploy/zenoh/peer-loopback.json5. The well-known port (the
anchor / router port of the connect and listen endpoints) is the ``port`` argument, else env
``MRRCTL_ZENOH_PORT``, else the file's.
"""
from __future__ import annotations

import json
import os
import re
import signal
import sys
import threading
import time
from pathlib import Path

import json5
import zenoh

from shared.core.errors import InputError

ZENOH_DIR = Path(__file__).resolve().parents[1] / "deploy" / "zenoh"
DEFAULT_CONFIG = "peer-loopback"
CONFIG_ENV = "MRRCTL_ZENOH_CONFIG"
PORT_ENV = "MRRCTL_ZENOH_PORT"
# proto/host:port, then optional ?metadata and #config; host may be [ipv6]
_ENDPOINT = re.compile(r"^(?P<head>[a-z0-9-]+/(?:\[[^\]]*\]|[^:/?#\[]+):)(?P<port>\d+)(?P<tail>[?#].*)?$")
_log_started = False


def resolve_config(config: str | Path | None = None) -> Path:
    ref = config if config is not None else os.environ.get(CONFIG_ENV) or DEFAULT_CONFIG
    path = Path(ref)
    if not path.exists() and path.suffix != ".json5" and "/" not in str(ref):
        path = ZENOH_DIR / f"{ref}.json5"
    if not path.is_file():
        raise InputError("zenoh config", f"file not found: {path}")
    return path


def _check_port(port) -> int:
    try:
        value = int(port)
    except (TypeError, ValueError):
        value = -1
    if not 0 < value < 65536:
        raise InputError(PORT_ENV, f"{port!r} is not a TCP port (1-65535)")
    return value


def _with_port(endpoints, port: int):
    """Endpoints with every fixed (non-zero) port replaced by ``port``; ephemeral ones kept."""
    if isinstance(endpoints, dict):  # mode-dependent {router: [...], peer: [...], client: [...]}
        return {mode: _with_port(e, port) for mode, e in endpoints.items()}
    out = []
    for e in endpoints:
        m = _ENDPOINT.match(e)
        out.append(e if m is None or m["port"] == "0" else f"{m['head']}{port}{m['tail'] or ''}")
    return out


def load_config(config: str | Path | None = None, port: int | None = None) -> dict:
    """The parsed JSON5 config with the well-known port applied."""
    path = resolve_config(config)
    try:
        data = json5.loads(path.read_text())
    except ValueError as e:
        raise InputError(f"zenoh config {path.name}", f"not valid JSON5: {e}") from None
    if not isinstance(data, dict):
        raise InputError(f"zenoh config {path.name}", "must be a JSON5 object")
    if port is None and os.environ.get(PORT_ENV):
        port = os.environ[PORT_ENV]
    if port is not None:
        port = _check_port(port)
        for section in ("listen", "connect"):
            if isinstance(data.get(section), dict) and "endpoints" in data[section]:
                data[section]["endpoints"] = _with_port(data[section]["endpoints"], port)
    return data


def zenoh_config(config: str | Path | None = None, port: int | None = None) -> zenoh.Config:
    data = load_config(config, port)
    try:
        return zenoh.Config.from_json5(json.dumps(data))
    except zenoh.ZError as e:
        raise InputError(f"zenoh config {resolve_config(config).name}", str(e)) from None


def open_session(config: str | Path | None = None, port: int | None = None) -> zenoh.Session:
    """A Zenoh session on the configured bus (Zenoh's own log: errors only, unless RUST_LOG is set)."""
    global _log_started
    if not _log_started:
        zenoh.init_log_from_env_or("error,zenoh_transport::unicast::establishment::open=off")
        _log_started = True
    return zenoh.open(zenoh_config(config, port))


def on_network_thread(callback) -> zenoh.handlers.Callback:
    """A subscriber callback run on the Zenoh thread that received the sample, not handed over to a
    Python thread first (zenoh-python's default): one thread wake-up less per sample, for the
    per-cycle inputs (states, commands). The callback must be short: it holds up its link's input."""
    return zenoh.handlers.Callback(callback, indirect=False)


def wait_alive(session: zenoh.Session, key: str, timeout_s: float) -> bool:
    """Whether a liveliness token matching ``key`` appears on the bus within ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while True:
        replies = session.liveliness().get(key, timeout=0.5)
        if any(r.ok is not None for r in replies):
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.05)


class LivelinessWatch:
    """Which liveliness tokens are on the bus now, answered at once (no query): the first ``alive(key)``
    of a key declares a liveliness subscriber for it (with history: tokens already there count), whose
    callbacks keep the answer current. ``close`` undeclares them."""

    def __init__(self, session: zenoh.Session):
        self._session, self._lock = session, threading.Lock()
        self._alive: dict[str, set[str]] = {}  # key asked for -> the token keys alive under it
        self._subscribers: list = []

    def alive(self, key: str) -> bool:
        with self._lock:
            known = key in self._alive
            if not known:
                self._alive[key] = set()
        if not known:  # (outside the lock: the history may be delivered before the declaration returns)
            subscriber = self._session.liveliness().declare_subscriber(
                key, lambda sample: self._changed(key, sample), history=True)
            with self._lock:
                self._subscribers.append(subscriber)
        with self._lock:
            return bool(self._alive[key])

    def _changed(self, key: str, sample) -> None:
        with self._lock:
            tokens = self._alive[key]
            if sample.kind == zenoh.SampleKind.PUT:
                tokens.add(str(sample.key_expr))
            else:
                tokens.discard(str(sample.key_expr))

    def close(self) -> None:
        for subscriber in self._subscribers:
            subscriber.undeclare()
        self._subscribers = []


def wait_matching(publisher: zenoh.Publisher, timeout_s: float) -> bool:
    """Whether a subscriber of ``publisher``'s key is known to its session within ``timeout_s`` (a
    put from a session just opened is lost before that)."""
    deadline = time.monotonic() + timeout_s
    while not publisher.matching_status.matching:
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.01)
    return True


class Mailbox:
    """A single-slot mailbox between a Zenoh callback and a loop thread: ``put`` replaces the held
    item (the latest wins), ``take`` waits for one."""

    def __init__(self):
        self._ready = threading.Condition()
        self._item = None

    def put(self, item) -> None:
        with self._ready:
            self._item = item
            self._ready.notify()

    def take(self, timeout: float | None = None):
        """The held item (emptying the slot), waiting up to ``timeout`` s; None if there is none."""
        with self._ready:
            if self._item is None and timeout != 0:
                self._ready.wait(timeout)
            item, self._item = self._item, None
            return item


def fetch_into(session: zenoh.Session, key: str, box: Mailbox, timeout_s: float = 2.0) -> None:
    """Ask the queryables on ``key`` for the current value; replies land in ``box`` like samples."""
    def on_reply(reply) -> None:
        if reply.ok is not None:
            box.put(reply.ok.payload.to_bytes())
    session.get(key, on_reply, timeout=timeout_s)


def follow_latest(session: zenoh.Session, key: str, publisher_alive: str, box) -> tuple:
    """What is published on ``key`` lands in ``box`` (anything with ``put(bytes)``), and so does the
    current value, which the publisher answers queries for, each time its liveliness token
    ``publisher_alive`` appears (already there at our start, or reachable later, e.g. once the peers
    have meshed). Returns the subscribers to keep (and undeclare at close)."""
    published = session.declare_subscriber(key, lambda sample: box.put(sample.payload.to_bytes()))

    def on_liveliness(sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            fetch_into(session, key, box)

    appeared = session.liveliness().declare_subscriber(publisher_alive, on_liveliness, history=True)
    return published, appeared


def follow_deployments(session: zenoh.Session, keys, box: Mailbox) -> tuple:
    """A service's deployment input (``follow_latest``): config_api publishes them and answers queries."""
    return follow_latest(session, keys.deployment, keys.alive("config_api"), box)


def stop_on_signals(stop: threading.Event) -> None:
    """SIGTERM and SIGINT set ``stop`` (a service then closes its session cleanly)."""
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())


def close_session(session: zenoh.Session, *entities, timeout_s: float = 0.5) -> None:
    """Undeclare ``entities`` (subscribers first: no callback starts after this), then close,
    waiting at most ``timeout_s``. Zenoh's close waits (up to 10 s, then "close operation timed
    out") for its background tasks, e.g. a listener retry, which it cannot cancel; the shipped
    configs retry no listener, but a user's config may. So the close runs on a daemon thread (it
    releases the GIL); leaving it unfinished at process exit is harmless."""
    for entity in entities:
        try:
            entity.undeclare()
        except (zenoh.ZError, RuntimeError):  # RuntimeError "Already borrowed": in use by a callback
            pass  # the session close below undeclares it
    closer = threading.Thread(target=_close_quietly, args=(session,), daemon=True, name="zenoh-close")
    closer.start()
    closer.join(timeout_s)


def _close_quietly(session: zenoh.Session) -> None:
    try:
        session.close()
    except zenoh.ZError as e:  # e.g. a close timeout while a peer is gone: nothing left to do
        print(f"zenoh session close: {e}", file=sys.stderr)


def service_main(prog: str, description: str, add_arguments, run, argv: list[str] | None = None) -> int:
    """A service's command line: parse, run, and exit code 2 with the fault named on bad input."""
    import argparse  # only the entry points need it
    parser = argparse.ArgumentParser(prog=f"python -m {prog}", description=description)
    add_arguments(parser)
    args = parser.parse_args(argv)
    try:
        return run(args)
    except InputError as e:
        print(f"{prog.rsplit('.', 1)[-1]}: error: {e}", file=sys.stderr, flush=True)
        return 2


def end_process(code: int) -> None:
    """End a service process after its session is closed, skipping interpreter finalisation: Zenoh's
    exit-time runtime cleanup aborts the process now and then ("FATAL: exception not rethrown",
    SIGABRT; seen in about one of five test runs with zenoh 1.10.2) although nothing is left to do."""
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)
