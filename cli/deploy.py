"""``mrrctl deploy FILE [--api URL] [--trajectory NAME]``: POST an assembly to the config_api and wait
until the controller runs it (exit 0) or it fails (exit 1; 2 for an assembly the API rejects, naming
the fault: e.g. a setting outside its range, shared/core/ranges.py). The deployment's warnings
(shared/control/feasibility.py) are printed after it. With ``--trajectory``, the named trajectory then
follows, reported only once the controller has started it (else its reason, and exit 1)."""
from __future__ import annotations

import argparse
import getpass
import json
import socket
from pathlib import Path

import httpx

from services.config_api.auth import auth_headers
from services.config_api.client import DeployFailed, deploy_and_wait
from services.config_api.schemas import MOTION_WAIT_S
from shared.core.errors import InputError
from shared.model.assembly import resolve_assembly
from shared.runtime.motion import paper_scenario, resolve_scenario, scenario_trajectories

DEFAULT_API = "http://127.0.0.1:8000"


def read_json(path: Path, flag: str) -> dict:
    try:
        data = json.loads(path.read_text())
    except OSError as e:
        raise InputError(flag, f"cannot read {path}: {e.strerror}") from None
    except json.JSONDecodeError as e:
        raise InputError(flag, f"{path.name} is not valid JSON: {e}") from None
    if not isinstance(data, dict):
        raise InputError(flag, f"{path.name} must hold a JSON object")
    return data


def scenario_band(body: dict) -> dict:
    """The torque-noise band (sigma_u_min, sigma_u_max) of the scenario ``paper`` names for the assembly
    named in ``body`` (shared.runtime.motion.paper_scenario), {} if none runs it: the Panda's is not
    the defaults' IMPROV band, at which its design is refused (docs/guarantee.md)."""
    name = paper_scenario(body.get("name"), scenario_trajectories())
    if name is None:
        return {}
    control = json.loads(resolve_scenario(name).read_text()).get("control", {})
    return {k: control[k] for k in ("sigma_u_min", "sigma_u_max") if k in control}


def start_motion(api: str, request: dict, requested_by: str) -> dict:
    """POST /trajectory and wait until the controller has started the motion: the answer. DeployFailed
    with the controller's reason if it refused it, another request took over, or it did not start."""
    headers = {"X-Requested-By": requested_by, **auth_headers()}
    with httpx.Client(base_url=api, timeout=MOTION_WAIT_S + 30.0, headers=headers) as client:
        answer = client.post("/trajectory", json=request)
    if answer.status_code in (409, 422, 504):
        raise DeployFailed(f"the motion {request} did not start: {answer.json()['detail']['reason']}")
    answer.raise_for_status()
    return answer.json()


def guarantee_lines(g: dict) -> list[str]:
    """The robust design's verdicts (a summary's ``guarantee``) as lines of text; [] for the baselines."""
    if not g:
        return []
    sampled = g["sampled"]
    radius = ", ".join(f"{r:.6f} ({d.replace('_', ' ')})" for d, r in sampled["spectral_radius"].items())
    return [f"coupling mu {g['mu']:.4g}: kappa_max {g['kappa_max']:.4g} (coupled), {g['kappa_max_decoupled']:.4g} "
            f"(decoupled, III.C)",
            f"sampled loop over kappa in [{sampled['kappa_range'][0]:.4g}, {sampled['kappa_range'][1]:.4g}]: spectral "
            f"radius {radius}, gain margin {sampled['gain_margin']:.3g} (needs {sampled['required_gain_margin']:g}): "
            + ("stable" if sampled["stable"] else "NOT stable"),
            f"ultimate bound ||xi|| <= {g['xi_bound']:.4g} at max ||rho|| {g['rho_max']:.4g} (noise floor "
            f"{g['xi_bound_noise_floor']:.4g}, least {g['xi_bound_at_kappa_best']:.4g} at kappa {g['kappa_best']:.4g}); "
            f"the paper's formula (eq. 22): {g['paper_formula_eq22']:.4g}"]


def describe(record: dict) -> str:
    s = record["summary"]
    gains = s["gains"]
    took = record["activated"] - record["created"]
    return (f"deployment {record['id']} of {record['assembly_name']} is active after {took:.2f} s: "
            f"{s['dof']} joints, {s['total_mass_kg']:.4g} kg, kp {gains['kp'][0]:.4g} ki {gains['ki'][0]:.4g} "
            f"kd {gains['kd'][0]:.4g}, kappa_C {s['kappa_init']:.4g} (max {s['kappa_max']:.4g})"
            + "".join(f"\n{line}" for line in guarantee_lines(s.get("guarantee") or {}))
            + "".join(f"\nwarning: {w}" for w in s.get("warnings", [])))


def dry_run(api: str, body: dict, requested_by: str) -> dict:
    """POST /assemblies with dry_run: the design and its verdicts, nothing deployed; InputError on a 422."""
    headers = {"X-Requested-By": requested_by, **auth_headers()}
    with httpx.Client(base_url=api, timeout=60.0, headers=headers) as client:
        answer = client.post("/assemblies", json={**body, "dry_run": True})
        if answer.status_code == 422:
            detail = answer.json()["detail"]
            raise InputError(detail["where"], detail["reason"])
        if answer.status_code == 401:
            raise DeployFailed(f"the config_api refused the request: {answer.json()['detail']['reason']}")
        return answer.raise_for_status().json()


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("deploy", help="deploy an assembly through the config_api and wait for it",
                              description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("assembly", metavar="FILE", help="assembly JSON file, or a shipped name (paper-5, panda)")
    p.add_argument("--api", default=DEFAULT_API, help=f"config_api URL (default {DEFAULT_API})")
    p.add_argument("--settings", type=Path, metavar="JSON", help="control settings overrides (ControlSettings fields; "
                                                                 "default: the torque-noise band of the shipped "
                                                                 "scenario that runs the assembly, if any)")
    p.add_argument("--plant", type=Path, metavar="JSON", help="simulated-plant overrides (PlantSpec fields)")
    p.add_argument("--timeout", type=float, default=60.0, metavar="S", help="how long to wait for it (default 60)")
    p.add_argument("--trajectory", metavar="NAME", help="then follow this named trajectory (e.g. paper)")
    p.add_argument("--json", action="store_true", help="print the deployment record as JSON")
    p.add_argument("--dry-run", action="store_true", help="only design it: print the design and its verdicts, "
                                                          "deploy nothing")


def run(args: argparse.Namespace) -> int:
    auth_headers()  # a bad token file: InputError before anything is sent
    body = read_json(resolve_assembly(args.assembly), "assembly")
    if args.settings is not None:
        body["settings"] = read_json(args.settings, "--settings")
    elif "settings" not in body and (band := scenario_band(body)):
        body["settings"] = band
    if args.plant is not None:
        body["plant"] = read_json(args.plant, "--plant")
    requested_by = f"mrrctl deploy ({getpass.getuser()}@{socket.gethostname()})"
    try:
        if args.dry_run:
            answer = dry_run(args.api, body, requested_by)
            s = answer["summary"]
            print(json.dumps(answer, indent=2) if args.json else "\n".join(
                [f"dry run (nothing deployed): {s['dof']} joints, kp {s['gains']['kp'][0]:.4g} ki "
                 f"{s['gains']['ki'][0]:.4g} kd {s['gains']['kd'][0]:.4g}, kappa_C {s['kappa_init']:.4g} "
                 f"(max {s['kappa_max']:.4g})"] + guarantee_lines(s.get("guarantee") or {})
                + [f"warning: {w}" for w in s["warnings"]]))
            return 0
        record = deploy_and_wait(args.api, body, args.timeout, requested_by)
        print(json.dumps(record, indent=2) if args.json else describe(record))
        if args.trajectory:
            started = start_motion(args.api, {"kind": "named", "name": args.trajectory}, requested_by)
            print(f"following the named trajectory {args.trajectory!r} (request {started['id']}, started by the "
                  "controller)")
    except DeployFailed as e:
        print(f"mrrctl deploy: {e}")
        return 1
    except httpx.HTTPError as e:
        print(f"mrrctl deploy: cannot reach the config_api at {args.api}: {e}")
        return 1
    return 0
