"""Zenoh TLS with mutual authentication and the access-control policy (issue 6, security).

Real Zenoh sessions over TLS on private loopback ports, with certificates made by
services.security.certs in a temporary folder. The services' sessions (plant, controller) run in
this process; the peers that try to connect or put run as separate processes: this file run as a
script (``python test_zenoh_security.py probe|send ...``).

Determinism: each sending process has one link to each receiver, and on one link Zenoh delivers in
order. A sender puts on every key and then puts ``done`` on a key it may put, so once a receiver has
``done`` from a sender, every earlier put of that sender has either arrived or been dropped.
"""
from __future__ import annotations

import json
import os
import select
import socket
import subprocess
import sys
import time
from pathlib import Path

import zenoh

ROOT = Path(__file__).resolve().parents[1]

# What the brief asks of the policy, written out here (not read from acl.json5): who may put each key.
MAY_PUT = {
    "command": {"controller"},
    "diagnostics": {"controller"},
    "state": {"plant"},
    "deployment": {"config_api"},
    "reference": {"config_api", "client"},
    "trajectory": {"config_api", "client"},
}
SERVICES = ("controller", "plant", "config_api")  # each may hold only its own alive/<service> token
DONE_KEY = {"controller": "command", "plant": "state", "config_api": "deployment", "client": "reference"}


# ---------------------------------------------------------------- child processes (script mode)

def _child_probe(config_path: str) -> None:
    """Try to open a session; print one JSON line saying whether it connected."""
    start = time.monotonic()
    try:
        session = zenoh.open(zenoh.Config.from_json5(Path(config_path).read_text()))
    except zenoh.ZError as e:
        print(json.dumps({"connected": False, "error": str(e)}), flush=True)
        return
    print(json.dumps({"connected": True, "peers": len(list(session.info.peers_zid())),
                      "open_s": time.monotonic() - start}), flush=True)
    session.close()


def _child_send(plan_path: str) -> None:
    """One session per receiver: declare tokens and a queryable, put on every key, then ``done``;
    close on stdin EOF."""
    plan = json.loads(Path(plan_path).read_text())
    sessions, entities, matched = [], [], []
    answer = plan["queryable_key"]
    for config in plan["configs"]:
        session = zenoh.open(zenoh.Config.from_json5(json.dumps(config)))
        sessions.append(session)
        entities += [session.liveliness().declare_token(key) for key in plan["tokens"]]
        entities.append(session.declare_queryable(answer, lambda query: query.reply(answer, b"answer")))
        publisher = session.declare_publisher(plan["done_key"], congestion_control=zenoh.CongestionControl.BLOCK)
        deadline = time.monotonic() + plan["match_timeout_s"]
        while not publisher.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.01)
        matched.append(publisher.matching_status.matching)
        for key in plan["keys"]:
            session.put(key, b"put", congestion_control=zenoh.CongestionControl.BLOCK)
        publisher.put(b"done")
    print(json.dumps({"matched": matched}), flush=True)
    sys.stdin.read()
    for entity in entities:
        entity.undeclare()
    for session in sessions:
        session.close()


if __name__ == "__main__":
    zenoh.init_log_from_env_or("off")
    {"probe": _child_probe, "send": _child_send}[sys.argv[1]](sys.argv[2])
    sys.stdout.flush()
    os._exit(0)  # skip interpreter finalisation: nothing is left to do, and Zenoh's exit-time cleanup may abort


# ---------------------------------------------------------------- test side

import pytest  # noqa: E402  (the child processes above need only zenoh)

from services.bus import load_config  # noqa: E402
from services.security.certs import CertPair, IDENTITIES, issue_certificate, make_ca, make_demo_pki  # noqa: E402
from services.security.certs import main as certs_main, render_config  # noqa: E402
from shared.core.errors import InputError  # noqa: E402
from shared.wire.keys import robot_keys  # noqa: E402

# a Zenoh call blocked in native code never returns to Python for a signal: end the run from a thread,
# far above the tests' own waits (it ends the whole run)
pytestmark = pytest.mark.timeout(300, method="thread")
CONNECT_TIMEOUT_MS = 20_000  # a peer that should connect: as long as a busy machine needs (it returns at once)
REFUSED_MARGIN = 5  # a refused peer tries this many times as long as the rightful ones took here...
REFUSED_MIN_MS = 1500  # ...and at least this long (a TLS handshake on loopback takes milliseconds)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _point_to_point(config: dict, listen: list[str], connect: list[str]) -> dict:
    """The identity's TLS and ACL, but exactly the links given: no anchor, no gossiped links."""
    config["listen"] = {"endpoints": listen}
    config["connect"] = {"endpoints": connect, "timeout_ms": CONNECT_TIMEOUT_MS if connect else 0,
                         "exit_on_failure": True}
    config["scouting"]["gossip"]["autoconnect"] = {"router": [], "peer": []}
    return config


def _peer(pki, identity: str, connect: list[str], **tls) -> dict:
    """A connect-only session config of ``identity``, with some TLS fields replaced."""
    config = _point_to_point(load_config(pki["configs"][identity]), [], connect)
    config["transport"]["link"]["tls"].update(tls)
    return config


def _shows(pair: CertPair) -> dict:
    """The TLS fields that make a connecting peer show ``pair``."""
    return {"connect_certificate": str(pair.certificate), "connect_private_key": str(pair.private_key)}


def _child(mode: str, arg: Path, tmp: Path, name: str) -> subprocess.Popen:
    """This file as a script in a new process; its Zenoh log (if any) goes to tmp/<name>.stderr."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    with open(tmp / f"{name}.stderr", "w") as err:
        return subprocess.Popen([sys.executable, __file__, mode, str(arg)], cwd=ROOT, env=env, text=True,
                                stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=err)


def _read_report(proc: subprocess.Popen, timeout_s: float, name: str) -> dict:
    ready, _, _ = select.select([proc.stdout], [], [], timeout_s)
    line = proc.stdout.readline() if ready else ""
    assert line, f"{name}: no report within {timeout_s} s (exit code {proc.poll()})"
    return json.loads(line)


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    """The demo PKI, plus a certificate from another CA (CN controller) and one of ours with CN intruder."""
    root = tmp_path_factory.mktemp("pki")
    configs = make_demo_pki(root / "demo")
    foreign = issue_certificate(make_ca(root / "foreign", "rogue CA"), root / "foreign", "controller")
    ours = CertPair(root / "demo" / "ca.pem", root / "demo" / "ca-key.pem")
    intruder = issue_certificate(ours, root / "intruder", "intruder")
    return {"configs": configs, "foreign": foreign, "foreign_ca": root / "foreign" / "ca.pem", "intruder": intruder}


class Inbox:
    """A session's subscription to every mrrctl key, drained on demand (no callback threads to leak)."""

    def __init__(self, session: zenoh.Session):
        self.subscriber = session.declare_subscriber("mrrctl/**")
        self.samples: list[tuple[str, bytes]] = []

    def drain(self) -> list[tuple[str, bytes]]:
        """Everything received so far (drain often: a full channel blocks the session delivering to it)."""
        while (sample := self.subscriber.try_recv()) is not None:
            self.samples.append((str(sample.key_expr), sample.payload.to_bytes()))
        return self.samples

    def wait_for(self, wanted: set, timeout_s: float) -> set:
        """The subset of ``wanted`` (key, payload) pairs not seen within ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while (missing := wanted - set(self.drain())) and time.monotonic() < deadline:
            time.sleep(0.02)
        return missing


def _settled(read, expected: set, timeout_s: float = 5.0) -> set:
    """``read()`` again until it holds ``expected`` (declarations spread in the background) or time is up."""
    deadline = time.monotonic() + timeout_s
    while not expected <= (seen := read()) and time.monotonic() < deadline:
        time.sleep(0.05)
    return seen


def _receiver(pki, identity: str, port: int) -> tuple[zenoh.Session, Inbox]:
    config = _point_to_point(load_config(pki["configs"][identity]), [f"tls/127.0.0.1:{port}"], [])
    session = zenoh.open(zenoh.Config.from_json5(json.dumps(config)))
    return session, Inbox(session)


def test_rendered_configs_use_tls_mtls_and_the_deny_by_default_policy(pki):
    demo = pki["configs"]["plant"].parent
    assert set(pki["configs"]) == set(IDENTITIES)
    for identity, path in pki["configs"].items():
        config = load_config(path)
        tls = config["transport"]["link"]["tls"]
        assert tls["enable_mtls"] is True and config["transport"]["link"]["protocols"] == ["tls"]
        assert tls["listen_certificate"] == tls["connect_certificate"] == str(demo / f"{identity}.pem")
        assert tls["root_ca_certificate"] == str(demo / "ca.pem")
        endpoints = config["listen"]["endpoints"] + config["connect"]["endpoints"]
        assert endpoints and all(e.startswith("tls/127.0.0.1:") for e in endpoints)
        assert config["access_control"]["enabled"] is True
        assert config["access_control"]["default_permission"] == "deny"
        assert os.stat(demo / f"{identity}-key.pem").st_mode & 0o077 == 0  # private key readable by owner only
        zenoh.Config.from_json5(json.dumps(config))  # Zenoh itself accepts every field


def test_certificates_name_their_identity_and_chain_to_the_demo_ca(pki):
    demo = pki["configs"]["plant"].parent
    for identity in IDENTITIES:
        cert = demo / f"{identity}.pem"
        verify = subprocess.run(["openssl", "verify", "-CAfile", str(demo / "ca.pem"), str(cert)],
                                capture_output=True, text=True)
        assert verify.returncode == 0, verify.stderr
        text = subprocess.run(["openssl", "x509", "-in", str(cert), "-noout", "-subject", "-ext",
                               "subjectAltName,extendedKeyUsage"], capture_output=True, text=True, check=True).stdout
        assert f"CN = {identity}" in text or f"CN={identity}" in text
        assert "DNS:localhost" in text and "IP Address:127.0.0.1" in text
        assert "TLS Web Server Authentication" in text and "TLS Web Client Authentication" in text
    foreign = subprocess.run(["openssl", "verify", "-CAfile", str(demo / "ca.pem"), str(pki["foreign"].certificate)],
                             capture_output=True, text=True)
    assert foreign.returncode != 0


def test_only_peers_with_a_certificate_of_the_demo_ca_can_connect(pki, tmp_path):
    port = _free_port()
    plant, inbox = _receiver(pki, "plant", port)
    target = [f"tls/127.0.0.1:{port}"]
    plain_tcp = _peer(pki, "client", [f"tcp/127.0.0.1:{port}"])
    plain_tcp["transport"]["link"].update(protocols=None, tls={})
    cases = {  # name: (config, connects?)
        "client certificate": (_peer(pki, "client", target), True),
        "intruder (our CA, unknown CN)": (_peer(pki, "client", target, **_shows(pki["intruder"])), True),
        "no certificate": (_peer(pki, "client", target, connect_certificate=None, connect_private_key=None,
                                 enable_mtls=False), False),
        "controller CN from another CA": (_peer(pki, "client", target, **_shows(pki["foreign"])), False),
        "another CA altogether": (_peer(pki, "client", target, **_shows(pki["foreign"]),
                                        root_ca_certificate=str(pki["foreign_ca"])), False),
        "plain tcp to the TLS port": (plain_tcp, False),
    }
    procs, reports = {}, {}

    def probe(names, timeout_ms: float) -> None:
        for name in names:
            path = tmp_path / f"probe{len(procs)}.json5"
            config = cases[name][0]
            config["connect"]["timeout_ms"] = int(timeout_ms)
            path.write_text(json.dumps(config))
            procs[name] = _child("probe", path, tmp_path, f"probe{len(procs)}")
        for name in names:
            reports[name] = _read_report(procs[name], timeout_ms / 1000 + 20, name)
    try:
        # the rightful peers first, with all the time a busy machine needs; the refused ones then try
        # REFUSED_MARGIN times as long as the slowest rightful handshake took here (at least REFUSED_MIN_MS)
        rightful = [name for name, (_, connects) in cases.items() if connects]
        probe(rightful, CONNECT_TIMEOUT_MS)
        slowest_s = max(reports[name].get("open_s", 0.0) for name in rightful)
        probe([name for name in cases if name not in rightful], max(REFUSED_MIN_MS, REFUSED_MARGIN * 1000 * slowest_s))
        for name, (_, should_connect) in cases.items():
            report = reports[name]
            assert report["connected"] is should_connect, f"{name}: {report}"
            if should_connect:
                assert report["peers"] == 1
            else:
                assert "Unable to connect" in report["error"], f"{name}: refused for another reason: {report}"
        for proc in procs.values():
            assert proc.wait(timeout=10) == 0
        assert inbox.drain() == []  # nothing was put, and nothing leaked in from the refused peers
    finally:
        for proc in procs.values():
            proc.kill()
        plant.close()


def test_only_the_rightful_identity_puts_each_key_holds_each_token_and_answers_queries(pki, tmp_path):
    """Plant and controller sessions receive only what the policy table allows, from every sender."""
    ports = {"plant": _free_port(), "controller": _free_port()}
    receivers = {name: _receiver(pki, name, port) for name, port in ports.items()}
    senders = (*IDENTITIES, "intruder")
    procs = {}
    try:
        for sender in senders:
            keys = robot_keys(f"from_{sender}")
            configs = [_peer(pki, "client", [f"tls/127.0.0.1:{port}"], **_shows(pki["intruder"]))
                       if sender == "intruder" else _peer(pki, sender, [f"tls/127.0.0.1:{port}"])
                       for port in ports.values()]
            plan = {
                "configs": configs,
                "keys": [getattr(keys, k) for k in MAY_PUT],
                "tokens": [keys.alive(service) for service in SERVICES],
                "queryable_key": keys.deployment,
                "done_key": getattr(keys, DONE_KEY.get(sender, "reference")),
                # the intruder never learns of a subscriber (the receivers do not tell it): do not wait long
                "match_timeout_s": 1.0 if sender == "intruder" else 10.0,
            }
            path = tmp_path / f"{sender}.plan.json"
            path.write_text(json.dumps(plan))
            procs[sender] = _child("send", path, tmp_path, sender)

        reports = {sender: _read_report(procs[sender], 30, sender) for sender in senders}
        for sender, report in reports.items():
            expect = [sender != "intruder"] * len(ports)
            assert report["matched"] == expect, f"{sender} saw the receivers' subscriptions: {report}"

        dones = {(getattr(robot_keys(f"from_{s}"), DONE_KEY[s]), b"done") for s in DONE_KEY}
        for name, (_, inbox) in receivers.items():
            missing = inbox.wait_for(dones, 15)
            assert not missing, f"{name} is missing done markers: {sorted(missing)}"

        allowed = {getattr(robot_keys(f"from_{s}"), k) for s in senders for k, who in MAY_PUT.items() if s in who}
        allowed_tokens = {robot_keys(f"from_{s}").alive(s) for s in SERVICES}
        for name, (session, inbox) in receivers.items():
            assert {key for key, _ in inbox.drain()} == allowed, name
            tokens = _settled(lambda: {str(r.ok.key_expr) for r in session.liveliness().get("mrrctl/**", timeout=1)
                                       if r.ok}, allowed_tokens)
            assert tokens == allowed_tokens, name
            answers = _settled(lambda: {str(r.ok.key_expr) for r in session.get(
                "mrrctl/*/deployment", target=zenoh.QueryTarget.ALL, timeout=1) if r.ok},
                {robot_keys("from_config_api").deployment})
            assert answers == {robot_keys("from_config_api").deployment}, name  # config_api alone answers
    finally:
        for proc in procs.values():
            if proc.stdin:
                proc.stdin.close()
        for proc in procs.values():
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
        for session, _ in receivers.values():
            session.close()


def test_the_four_rendered_configs_form_a_working_secure_mesh(pki):
    """As rendered (anchor port + gossip, over TLS): each service hears what it needs from the others."""
    port = _free_port()
    keys = robot_keys("mesh")
    sessions, inboxes = {}, {}
    try:
        for identity in IDENTITIES:
            config = load_config(pki["configs"][identity], port)  # the anchor port, as services/bus.py applies it
            sessions[identity] = zenoh.open(zenoh.Config.from_json5(json.dumps(config)))
            inboxes[identity] = Inbox(sessions[identity])
        # puts repeat until heard: the mesh forms and subscriptions spread in the background
        wanted = {("plant", keys.command): "controller", ("controller", keys.state): "plant",
                  ("controller", keys.deployment): "config_api", ("plant", keys.deployment): "config_api",
                  ("controller", keys.reference): "client", ("client", keys.state): "plant"}
        deadline = time.monotonic() + 15
        while True:
            heard = {name: set(inbox.drain()) for name, inbox in inboxes.items()}  # drain all: a full one blocks
            missing = {(r, k): s for (r, k), s in wanted.items() if (k, b"x") not in heard[r]}
            if not missing or time.monotonic() > deadline:
                break
            for (_, key), sender in missing.items():
                sessions[sender].put(key, b"x")
            time.sleep(0.1)
        assert not missing, f"not heard: {missing}"
        deadline = time.monotonic() + 10  # gossip links every pair, config_api and client included
        while (peers := {n: len(list(s.info.peers_zid())) for n, s in sessions.items()}) \
                != {n: len(IDENTITIES) - 1 for n in sessions} and time.monotonic() < deadline:
            time.sleep(0.05)
        assert peers == {n: len(IDENTITIES) - 1 for n in sessions}
    finally:
        for session in sessions.values():
            session.close()


def test_bad_certificate_requests_are_input_errors(pki, tmp_path):
    ca = CertPair(pki["configs"]["plant"].parent / "ca.pem", pki["configs"]["plant"].parent / "ca-key.pem")
    with pytest.raises(InputError, match="certs common name: 'plant/../x'"):
        issue_certificate(ca, tmp_path, "plant/../x")
    with pytest.raises(InputError, match="certs days"):
        issue_certificate(ca, tmp_path, "plant", days=0)
    with pytest.raises(InputError, match="secure config identity: unknown 'robot'"):
        render_config("robot", tmp_path)
    assert certs_main([str(tmp_path / "out"), "--days", "-1"]) == 2
    assert not (tmp_path / "out" / "ca.pem").exists()
