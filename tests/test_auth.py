"""Bearer-token authentication of the config_api: a real server (uvicorn, SQLite, private bus) with
named tokens in a 0600 file; the token helpers of the server and the CLIs; refusing to bind beyond
the loopback without a token."""
from __future__ import annotations

import os
import stat
import subprocess
import sys

import httpx
import pytest

from cli.up import api_token
from services.config_api.auth import (Tokens, check_binding, client_token, ensure_token_file, is_loopback,
                                      load_tokens, parse_tokens)
from shared.core.errors import InputError
from stacks import ROOT, free_port, running_config_api

ROBOT = "auth-test"
ALICE, BARE = "alice-secret-0123456789", "bare-secret-abcdefghijk"
READ_ONLY = ["/health", "/deployment", "/deployments", "/modules", "/libraries/improv/uncertainty", "/openapi.json",
             "/docs"]
HOLD = {"kind": "hold"}
SPEC = {"relative": {"mass": 0.1, "inertia": 0.1, "com": 0.05, "friction": 0.2, "motor_inertia": 0.1}}


@pytest.fixture(scope="module")
def api(tmp_path_factory):
    with running_config_api(ROBOT, tmp_path_factory.mktemp("auth") / "auth.sqlite3",
                            f"# tokens of the test\nalice:{ALICE}\n\n{BARE}\n") as (url, _):
        yield url


def bearer(secret: str) -> dict:
    return {"Authorization": f"Bearer {secret}"}


@pytest.mark.parametrize("headers", [{}, bearer("wrong-secret-0123456789"), bearer(ALICE[:-1]), bearer(ALICE + "x"),
                                     {"Authorization": f"Basic {ALICE}"}, {"Authorization": ALICE},
                                     {"Authorization": "Bearer caf\u00e9-\u00e9t\u00e9".encode("utf-8")}],
                         ids=["none", "wrong", "prefix", "longer", "basic", "no-scheme", "non-ascii"])
def test_changes_without_a_valid_token_are_refused(api, headers):
    for method, path, body in (("POST", "/trajectory", HOLD), ("POST", "/assemblies", {}),
                               ("PUT", "/libraries/improv/uncertainty", SPEC),
                               ("DELETE", "/libraries/improv/uncertainty", None)):
        answer = httpx.request(method, f"{api}{path}", json=body, headers=headers)
        assert answer.status_code == 401, (method, path, answer.text)
        assert answer.headers["www-authenticate"] == "Bearer"
        detail = answer.json()["detail"]
        assert detail["where"] == "Authorization" and "token" in detail["reason"]
    assert httpx.get(f"{api}/libraries/improv/uncertainty").json()["source"] == "shipped"  # nothing changed


def test_read_only_endpoints_are_open(api):
    for path in READ_ONLY:
        assert httpx.get(f"{api}{path}").status_code == 200, path


def test_the_right_token_passes_and_names_the_requester(api):
    # past the check: no deployment is active on this bus, so the trajectory has nowhere to go
    answer = httpx.post(f"{api}/trajectory", json=HOLD, headers=bearer(BARE))
    assert answer.status_code == 409, answer.text
    answer = httpx.put(f"{api}/libraries/improv/uncertainty", json=SPEC, headers=bearer(ALICE))
    assert answer.status_code == 200, answer.text
    stored = answer.json()
    assert stored["source"] == "override" and stored["updated_by"] == "alice" and stored["uncertainty"] == SPEC
    assert httpx.get(f"{api}/libraries/improv/uncertainty").json() == stored
    answer = httpx.delete(f"{api}/libraries/improv/uncertainty", headers=bearer(BARE))
    assert answer.status_code == 200 and answer.json()["source"] == "shipped"


def test_refuses_to_bind_beyond_the_loopback_without_a_token(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "MRRCTL_TOKEN"}
    env["MRRCTL_TOKEN_FILE"] = str(tmp_path / "absent")
    port = free_port()
    run = subprocess.run([sys.executable, "-m", "services.config_api", "--robot", "x", "--host", "0.0.0.0",
                          "--port", str(port), "--db", str(tmp_path / "x.sqlite3")],
                         env=env, cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert run.returncode == 2, run.stdout + run.stderr
    assert "--host" in run.stderr and "requires a token" in run.stderr
    assert not (tmp_path / "x.sqlite3").exists()  # refused before anything was opened
    # a token file other users can read is refused as well
    loose = tmp_path / "loose"
    loose.write_text(ALICE + "\n")
    loose.chmod(0o644)
    env["MRRCTL_TOKEN_FILE"] = str(loose)
    run = subprocess.run([sys.executable, "-m", "services.config_api", "--robot", "x", "--port", str(port),
                          "--db", str(tmp_path / "x.sqlite3")], env=env, cwd=ROOT, capture_output=True, text=True,
                         timeout=60)
    assert run.returncode == 2 and "chmod 600" in run.stderr, run.stderr


def test_token_file_helpers(tmp_path, monkeypatch):
    monkeypatch.delenv("MRRCTL_TOKEN", raising=False)
    monkeypatch.setenv("MRRCTL_TOKEN_FILE", str(tmp_path / "conf" / "token"))
    assert load_tokens().pairs == () and client_token() is None
    note = api_token()  # what `mrrctl up` does on first use
    path = tmp_path / "conf" / "token"
    assert str(path) in note and "created" in note
    assert stat.S_IMODE(path.stat().st_mode) == 0o600 and stat.S_IMODE(path.parent.stat().st_mode) == 0o700
    secret = path.read_text().strip()
    assert len(secret) >= 32 and client_token() == secret
    assert ensure_token_file() == (path, False) and path.read_text().strip() == secret  # kept on later runs
    assert "read from" in api_token()
    assert load_tokens().name_of(secret) == "default" and load_tokens().name_of(secret[:-1]) is None
    monkeypatch.setenv("MRRCTL_TOKEN", f"ci:{BARE}")  # the variable wins over the file
    assert client_token() == BARE and load_tokens().name_of(BARE) == "ci"
    assert parse_tokens(f"a:{ALICE}\n# c\n{BARE}", "t") == (("a", ALICE.encode()), ("default", BARE.encode()))
    for bad in ("short", f"bad name:{ALICE}", f"{ALICE[:8]} {ALICE}"):
        with pytest.raises(InputError):
            parse_tokens(bad, "t")


def test_loopback_detection():
    assert all(is_loopback(h) for h in ("127.0.0.1", "127.0.0.2", "::1", "[::1]", "localhost"))
    assert not any(is_loopback(h) for h in ("0.0.0.0", "::", "192.168.1.2", "example.org", ""))
    none, some = Tokens((), ""), Tokens(parse_tokens(ALICE, "t"), "t")
    check_binding("127.0.0.1", none)
    check_binding("0.0.0.0", some)
    with pytest.raises(InputError, match="requires a token"):
        check_binding("0.0.0.0", none)
