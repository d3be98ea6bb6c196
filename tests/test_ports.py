"""The tests' port choice survives a bind race: a port taken between free_port() and the bind (here
held on purpose by a listening socket of this test) is given up for another, for the test session's
Zenoh anchor (stacks.anchored_session) and for config_api's HTTP port (stacks.started_stack)."""
from __future__ import annotations

import socket
from contextlib import contextmanager
from pathlib import Path

import httpx

import stacks
from services.bus import close_session
from stacks import PrivateBus, started_stack, wait_gone


@contextmanager
def taken_then_free(monkeypatch):
    """stacks.free_port() answers a port this test listens on first, then free ones: yields the list
    of its answers (the taken port first)."""
    with socket.socket() as held:
        held.bind(("127.0.0.1", 0))
        held.listen()
        taken, answered, real = held.getsockname()[1], [], stacks.free_port

        def answer() -> int:
            answered.append(real() if answered else taken)
            return answered[-1]
        monkeypatch.setattr(stacks, "free_port", answer)
        yield answered


def test_the_anchor_session_takes_another_port_when_its_first_is_taken(monkeypatch):
    with taken_then_free(monkeypatch) as answered:
        session, port = stacks.anchored_session()
        try:
            assert len(answered) == 2 and port == answered[1] != answered[0]
            with socket.socket() as probe:  # the session listens on the port it returned
                assert probe.connect_ex(("127.0.0.1", port)) == 0
        finally:
            close_session(session)


def test_config_api_is_started_again_on_another_port_when_its_first_is_taken(tmp_path, monkeypatch):
    bus = PrivateBus()
    try:
        with taken_then_free(monkeypatch) as answered:
            # (the first attempt is given up only on uvicorn's "address already in use")
            stack, out, port = started_stack(bus, "ports", tmp_path / "p.sqlite3", only=("config_api",))
            pids = stack.pids
            try:
                assert len(answered) == 2 and port == answered[1] != answered[0]
                assert httpx.get(f"http://127.0.0.1:{port}/health").json()["robot"] == "ports"
            finally:
                stack.stop()
                assert wait_gone(pids), out.getvalue()
    finally:
        bus.close()


def test_free_ports_lie_below_the_ephemeral_range_and_never_repeat():
    """Outgoing connections and port-0 binds take ephemeral ports: a port from below that range cannot
    be taken by one of those between free_port() and the service's bind."""
    from services import compose
    ports = [compose.free_port() for _ in range(300)]
    assert len(set(ports)) == len(ports)
    ephemeral_low = int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])  # Linux's own
    assert all(1024 <= p < ephemeral_low for p in ports)
    for port in ports[:20]:  # free now
        with socket.socket() as s:
            s.bind(("127.0.0.1", port))
