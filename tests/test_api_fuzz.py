"""The config_api's input handling: schemathesis generates requests from its OpenAPI spec and sends
them to a real uvicorn server with a real SQLite file, with and without the bearer token; no answer
may be a 5xx and every answer must conform to the spec. And the body-size limit (413).

The spec is taken from the application object at collection time (schemathesis' lazy fixture loader
does not work with pytest 9); a test checks that the live server serves the same spec."""
from __future__ import annotations

import json

import httpx
import pytest
import schemathesis
from hypothesis import HealthCheck, settings
from schemathesis.specs.openapi.checks import positive_data_acceptance

from services.config_api.app import create_app
from services.config_api.auth import Tokens
from services.config_api.limits import MAX_BODY_BYTES
from stacks import ROOT, running_config_api

ROBOT = "fuzz"
SECRET = "fuzz-secret-0123456789abcdef"
FUZZ = settings(max_examples=30, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])


@pytest.fixture(scope="module")
def api(tmp_path_factory):
    with running_config_api(ROBOT, tmp_path_factory.mktemp("fuzz") / "fuzz.sqlite3", f"fuzzer:{SECRET}\n") as (url, out):
        yield {"url": url, "out": out}
    assert "Traceback" not in out.getvalue(), out.getvalue()[-5000:]


SPEC = create_app(None, Tokens((), "")).openapi()  # routes and schemas only: no deployer needed
schema = schemathesis.openapi.from_dict(SPEC)


def test_live_server_serves_the_fuzzed_spec(api):
    assert httpx.get(f"{api['url']}/openapi.json").json() == SPEC


# A request the schema allows may still be refused (422): e.g. a module ID the library does not
# have. Every other check runs: no 5xx, status codes, content types, headers and bodies as documented.
@schema.parametrize()
@FUZZ
def test_fuzz_with_token(api, case):
    case.call_and_validate(base_url=api["url"], headers={"Authorization": f"Bearer {SECRET}"},
                           excluded_checks=[positive_data_acceptance])


@schema.parametrize()
@FUZZ
def test_fuzz_without_token(api, case):
    response = case.call_and_validate(base_url=api["url"], excluded_checks=[positive_data_acceptance])
    if case.method in ("POST", "PUT", "DELETE") and response.status_code < 400:
        pytest.fail(f"{case.method} {case.formatted_path} changed something without a token")


def test_body_larger_than_the_limit_is_refused_before_parsing(api):
    url, auth = api["url"], {"Authorization": f"Bearer {SECRET}"}
    # declared: refused on the Content-Length alone (the body is not JSON, so a parser would say 400/422)
    answer = httpx.post(f"{url}/assemblies", content=b"x" * (MAX_BODY_BYTES + 1), headers=auth)
    assert answer.status_code == 413 and answer.json()["detail"]["where"] == "body", answer.text

    # chunked, without Content-Length: counted while it streams
    def chunks(total: int, size: int = 64 * 1024):
        sent = 0
        while sent < total:
            n = min(size, total - sent)
            sent += n
            yield b" " * n

    answer = httpx.post(f"{url}/assemblies", content=chunks(MAX_BODY_BYTES + 1), headers=auth)
    assert "content-length" not in {k.lower() for k in answer.request.headers}
    assert answer.status_code == 413, answer.text
    # the same without a token: 413 too (the limit comes before anything else)
    assert httpx.post(f"{url}/trajectory", content=chunks(2 * MAX_BODY_BYTES)).status_code == 413
    # at the limit, chunked: the body reaches the schema check, which names the field at fault
    padding = MAX_BODY_BYTES - len(b'{"kind": "jump"}')

    def at_limit():
        yield b'{"kind": "jump"'
        yield from chunks(padding)
        yield b"}"

    answer = httpx.post(f"{url}/trajectory", content=at_limit(), headers={**auth, "Content-Type": "application/json"})
    assert answer.status_code == 422 and answer.json()["detail"]["where"] == "body.kind", answer.text


PAPER_2 = json.loads((ROOT / "deploy" / "assemblies" / "paper-2.json").read_text())
# inputs the schema lets through into the free-form settings / plant objects that once gave a 500 (or
# a 202: out-of-range values)
EDGES = [
    ({"settings": {"mc_samples": 10 ** 30}}, "body.settings", "64 bits"),
    ({"settings": {"mc_samples": 10 ** 12}}, "settings.mc_samples", "1..1000000"),
    ({"settings": {"tuner_window": 2 ** 40}}, "settings.tuner_window", "8..65536"),
    ({"settings": {"rate_hz": 1e308}}, "settings.rate_hz", "[1, 10000] Hz, got 1e+308"),  # once deployed
    ({"plant": {"watchdog_periods": 1}}, "plant.watchdog_periods", "2..1000000"),
    ({"plant": {"seed": 2 ** 70}}, "body.plant", "64 bits"),
    ({"plant": {"model_error": {"mass": [2 ** 64]}}}, "body.plant", "64 bits"),
    ({"modules": ["1", 2 ** 70]}, "assembly.modules[1]", "unknown module ID"),
]


@pytest.mark.parametrize("change, where, words", EDGES, ids=[str(e[0]) for e in EDGES])
def test_edge_values_are_refused_naming_the_field(api, change, where, words):
    answer = httpx.post(f"{api['url']}/assemblies", json={**PAPER_2, **change},
                        headers={"Authorization": f"Bearer {SECRET}"}, timeout=60)
    assert answer.status_code == 422, answer.text
    detail = answer.json()["detail"]
    assert detail["where"].startswith(where) and words in detail["reason"], detail
