"""``mrrctl identify RECORDING.mcap``: identify the robot of a recording (``mrrctl record`` or ``mrrctl sim
--record``) and check the premise of its guarantee, that the true robot lies in the interval box: the
base parameters with 95 % intervals beside their declared intervals, per module; the fraction of samples
whose torque leaves the enclosure rho is computed from; the module parameter most likely at fault; and a
proposed uncertainty side file (``--out``), put with ``--apply`` (PUT /libraries/{library}/uncertainty,
then the assembly deployed again through POST /assemblies). ``--live --robot NAME --seconds N`` follows
the bus instead and reports the conformance of each window, its rolling count on the live view's
``/identification`` channel (``mrrctl view``). Method: docs/identification.md."""
from __future__ import annotations

import argparse
import json
import math
import sys
import threading
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from shared.control import identification as idn
from shared.control.controller import ControlSettings
from shared.core.errors import InputError
from shared.model import linear_parameters as lp
from shared.model.assembly import assembly_from_dict, load_assembly
from shared.model.library_loader import load_library
from shared.wire.keys import robot_keys

WINDOW_S = 2.0  # the live check's window


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("identify", help="identify the robot from a recording and check its interval model",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("recording", nargs="?", type=Path, metavar="RECORDING.mcap", help="an MCAP recording")
    p.add_argument("--robot", help="the recording's robot (needed when it holds several), or the bus's with --live")
    p.add_argument("--library", help="the library the proposal is for (must be the recording's deployment's)")
    p.add_argument("--assembly", help="the assembly, for a recording without a deployment channel")
    p.add_argument("--condition-limit", type=float, default=idn.CONDITION_LIMIT, metavar="C",
                   help=f"refuse a recording whose base regressor's condition number is above C (default "
                        f"{idn.CONDITION_LIMIT:g})")
    p.add_argument("--out", type=Path, metavar="FILE", help="write the proposed uncertainty side file here")
    p.add_argument("--apply", action="store_true", help="PUT the proposal and deploy the assembly again")
    p.add_argument("--api", default="http://127.0.0.1:8000", help="config_api URL for --apply")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of tables")
    p.add_argument("--live", action="store_true", help="follow the bus instead of a file")
    p.add_argument("--seconds", type=float, default=10.0, metavar="N", help="with --live: how long (default 10)")
    p.add_argument("--window", type=float, default=WINDOW_S, metavar="S", help=f"with --live: window (default {WINDOW_S:g} s)")
    p.add_argument("--zenoh", metavar="CONFIG", help="with --live: Zenoh JSON5 config")


# ---------------------------------------------------------------------------------------------
# Reading a recording
# ---------------------------------------------------------------------------------------------
def read_recording(path: Path, robot: str | None) -> tuple[str, dict | None, np.ndarray, np.ndarray, np.ndarray]:
    """(robot, the deployment's inputs or None, t, q, tau) of the longest run of consecutive states that
    each have their command, of the recording's last deployment of ``robot``."""
    from mcap.reader import make_reader  # noqa: PLC0415 (mcap only when a recording is read)
    try:
        f = open(path, "rb")
    except OSError as e:
        raise InputError("RECORDING.mcap", f"cannot read {path}: {e.strerror}") from None
    with f:
        try:
            messages = [(c.topic, json.loads(m.data)) for _, c, m in make_reader(f).iter_messages()
                        if c.topic.startswith("mrrctl/")]
        except Exception as e:  # noqa: BLE001 (the mcap reader raises several kinds on a damaged file)
            raise InputError("RECORDING.mcap", f"{path.name} is not a readable MCAP file: {e}") from None
    robots = sorted({t.split("/")[1] for t, _ in messages if t.endswith("/state")})
    if robot is None:
        if len(robots) != 1:
            raise InputError("--robot", f"the recording holds the states of {robots or 'no robot'}: name one")
        robot = robots[0]
    keys = robot_keys(robot)
    states = [m for t, m in messages if t == keys.state]
    commands = [m for t, m in messages if t == keys.command]
    deployments = [m for t, m in messages if t == keys.deployment]
    if not states:
        raise InputError("recording", f"no states on {keys.state} (robots with states: {robots})")
    if not commands:
        raise InputError("recording", f"no commands on {keys.command}: the applied torque is not known "
                                      "(was the controller running?)")
    deployment_id = states[-1]["deployment_id"]
    deployment = next((d for d in reversed(deployments) if d["id"] == deployment_id), None)
    tau = {c["seq"]: c["tau"] for c in commands if c["deployment_id"] == deployment_id}
    runs, run = [], []
    for s in states:
        if s["deployment_id"] != deployment_id or s["seq"] not in tau or (run and s["seq"] != run[-1]["seq"] + 1):
            if run:
                runs.append(run)
            run = []
        if s["deployment_id"] == deployment_id and s["seq"] in tau:
            run.append(s)
    runs.append(run)
    best = max(runs, key=len)
    if not best:
        raise InputError("recording", f"no state of deployment {deployment_id!r} on {keys.state} has its command")
    return (robot, deployment, np.array([s["time"] for s in best]), np.array([s["q"] for s in best]),
            np.array([tau[s["seq"]] for s in best]))


def deployment_inputs(deployment: dict | None, assembly_ref: str | None, library: str | None):
    """(assembly, settings, uncertainty side file as deployed, its library loaded)."""
    if deployment is None:
        if assembly_ref is None:
            raise InputError("recording", "has no deployment channel (recorded before mrrctl identify): pass --assembly")
        assembly, settings, spec = load_assembly(assembly_ref), ControlSettings(), None
    else:
        assembly = assembly_from_dict(deployment["assembly"])
        settings = ControlSettings.from_dict(deployment["settings"], f"deployment {deployment['id']!r} settings")
        spec = deployment.get("uncertainty")
    if library is not None and library != assembly.library:
        raise InputError("--library", f"{library!r} does not match the recording's deployment "
                                      f"{'' if deployment is None else deployment['id']!r} (assembly {assembly.name!r}, "
                                      f"library {assembly.library!r})")
    lib = load_library(assembly.library, assembly.source_dir)
    return assembly, settings, spec if spec is not None else asdict(lib.uncertainty), lib


# ---------------------------------------------------------------------------------------------
# The report
# ---------------------------------------------------------------------------------------------
def analyse(assembly, settings: ControlSettings, spec: dict, library, t, q, tau, rate_hz: float,
            condition_limit: float = idn.CONDITION_LIMIT) -> dict:
    """Identification, conformance, the fault and the proposal, as one JSON-ready report."""
    from shared.model.library import with_uncertainty  # noqa: PLC0415
    from shared.model.robot import build_model  # noqa: PLC0415
    lib = with_uncertainty(library, spec, "deployed uncertainty")
    model = build_model(assembly, lib)
    if q.shape[1] != model.dof:
        raise InputError("recording", f"states of {q.shape[1]} joints; the deployment's assembly {assembly.name!r} "
                                      f"has {model.dof}")
    signals = idn.filtered(t, q, tau, rate_hz)
    ident = idn.identify(model, signals, condition_limit)
    conf = idn.conformance(model, settings, signals)
    outside_base = idn.base_excluded(ident, ident.declared_lo, ident.declared_hi)
    fault = None
    if conf.outside.any():
        found = idn.faults(ident, idn.module_parameters(assembly, lib, model, directions=idn.directions_of(assembly,
                                                                                                         library)))
        fault = asdict(found[0]) if found else None
    proposal = idn.propose(assembly, library, spec, ident, settings)
    std = ident.std
    rows = [{"module": ident.base.modules[i], "parameter": ident.base.names[i], "estimate": float(ident.estimate[i]),
             "ci": [float(ident.ci_lo[i]), float(ident.ci_hi[i])],
             "declared": [float(ident.declared_lo[i]), float(ident.declared_hi[i])],
             "nominal": float(ident.nominal[i]), "well_excited": bool(ident.well_excited[i]),
             "outside": bool(outside_base[i])} for i in range(ident.estimate.size)]
    params = lp.parameters(model)
    for row, j in enumerate(params.sigmoid):
        for k, name in enumerate(("phi1", "phi2", "phi3")):
            e, s = float(ident.sigmoid[row, k]), float(std[ident.estimate.size + 3 * row + k])
            rows.append({"module": model.joint_modules[j], "parameter": f"{model.joint_names[j]}.friction.{name}",
                         "estimate": e, "ci": [e - idn.Z95 * s, e + idn.Z95 * s],
                         "declared": [float(params.sigmoid_lo[row, k]), float(params.sigmoid_hi[row, k])],
                         "nominal": float(params.sigmoid_nominal[row, k]), "well_excited": False,
                         "outside": not params.sigmoid_lo[row, k] <= e <= params.sigmoid_hi[row, k]})
    new_model = build_model(assembly, with_uncertainty(library, proposal.uncertainty, "proposed uncertainty"))
    rho_new = idn.conformance(new_model, settings, signals).rho_norm
    return {"assembly": assembly.name, "library": assembly.library, "samples": int(signals.t.size),
            "fitted_samples": ident.samples, "duration_s": float(signals.t.size / rate_hz), "rate_hz": rate_hz,
            "condition_number": ident.condition, "condition_limit": condition_limit,
            "noise_nm": ident.noise.tolist(), "parameters": rows,
            "conformance": {"fraction_outside": dict(zip(model.joint_names, conf.fraction.tolist())),
                            "samples_outside": int(conf.outside.any(axis=1).sum()),
                            "max_excess_nm": float(conf.excess.max()) if conf.excess.size else 0.0},
            "fault": fault,
            "proposal": {"uncertainty": proposal.uncertainty, "changes": proposal.changes,
                         "still_outside": proposal.still_outside,
                         "rho_norm_mean": [float(conf.rho_norm.mean()), float(rho_new.mean())]},
            "ident": ident, "signals": signals}


def _cell(x) -> str:
    return f"{x:.5g}" if isinstance(x, float) else str(x)


def text_report(r: dict) -> str:
    lines = [f"{r['assembly']} ({r['library']}): {r['duration_s']:.1f} s at {r['rate_hz']:g} Hz, {r['fitted_samples']} "
             f"states fitted, condition number {r['condition_number']:.3g} (limit {r['condition_limit']:g})", "",
             f"{'module':<8} {'parameter':<32} {'estimate':>12} {'95 % CI':>26} {'declared':>26}"]
    for p in r["parameters"]:
        mark = " OUTSIDE" if p["outside"] else (" well excited" if p["well_excited"] else "")
        lines.append(f"{p['module']:<8} {p['parameter']:<32} {_cell(p['estimate']):>12} "
                     f"{'[' + _cell(p['ci'][0]) + ', ' + _cell(p['ci'][1]) + ']':>26} "
                     f"{'[' + _cell(p['declared'][0]) + ', ' + _cell(p['declared'][1]) + ']':>26}{mark}")
    c = r["conformance"]
    lines += ["", "samples outside the enclosure per joint: " + ", ".join(
        f"{j} {100 * f:.2f} %" for j, f in c["fraction_outside"].items())]
    f = r["fault"]
    if f is not None:
        lines.append(f"most likely at fault: module {f['module']!r} {f['parameter']} = {f['estimate']:.5g} "
                     f"(declared [{f['lo']:.5g}, {f['hi']:.5g}], {f['outside_half_widths']:.3g} half-widths outside)")
    p = r["proposal"]
    lines.append(f"proposal: {len(p['changes'])} change(s); mean ||rho|| {p['rho_norm_mean'][0]:.4g} -> "
                 f"{p['rho_norm_mean'][1]:.4g} N m")
    lines += [f"  {ch['module']} {ch['parameter']}: {ch['from']} -> {ch['to']}: {ch['reason']}" for ch in p["changes"]]
    return "\n".join(lines)


def proposal_file(report: dict) -> dict:
    """The body of PUT /libraries/{library}/uncertainty, its description naming the changes."""
    spec = dict(report["proposal"]["uncertainty"])
    spec.pop("description", None)
    spec["description"] = (f"proposed by mrrctl identify from {report['duration_s']:.0f} s of {report['assembly']}: "
                           + "; ".join(f"{c['module']} {c['parameter']} {c['reason'].split(':')[0]}"
                                       for c in report["proposal"]["changes"]))[:2000]
    return spec


def apply(api: str, library: str, spec: dict, assembly) -> dict:
    """PUT the side file, then POST the assembly again and wait until it runs (the usual path's checks);
    if the deployment is refused, the side file before is put back (or the override dropped): InputError
    or DeployFailed, nothing applied."""
    import httpx  # noqa: PLC0415
    from services.config_api.auth import auth_headers  # noqa: PLC0415

    from services.config_api.client import DeployFailed, deploy_and_wait  # noqa: PLC0415
    with httpx.Client(base_url=api, timeout=30.0, headers=auth_headers()) as client:
        before = client.get(f"/libraries/{library}/uncertainty").raise_for_status().json()
        answer = client.put(f"/libraries/{library}/uncertainty", json=spec)
        if answer.status_code == 422:
            detail = answer.json()["detail"]
            raise InputError(f"proposed uncertainty: {detail['where']}", detail["reason"])
        answer.raise_for_status()
        try:
            return deploy_and_wait(api, assembly.to_dict(), 120.0, "mrrctl identify --apply")
        except (InputError, DeployFailed):
            if before["source"] == "shipped":
                client.delete(f"/libraries/{library}/uncertainty").raise_for_status()
            else:
                client.put(f"/libraries/{library}/uncertainty", json=before["uncertainty"]).raise_for_status()
            raise


def run(args: argparse.Namespace) -> int:
    if args.live:
        return live(args)
    if args.recording is None:
        raise InputError("RECORDING.mcap", "name a recording (or --live)")
    robot, deployment, t, q, tau = read_recording(args.recording, args.robot)
    assembly, settings, spec, library = deployment_inputs(deployment, args.assembly, args.library)
    rate = settings.rate_hz if deployment is not None else 1.0 / float(np.median(np.diff(t)))
    report = analyse(assembly, settings, spec, library, t, q, tau, rate, args.condition_limit)
    body = proposal_file(report)
    if args.out is not None:
        args.out.write_text(json.dumps(body, indent=2) + "\n")
    applied = None
    if args.apply:
        from services.config_api.client import DeployFailed  # noqa: PLC0415
        try:
            record = apply(args.api, assembly.library, body, assembly)
        except DeployFailed as e:
            print(f"mrrctl identify: not applied (the side file before is back): {e}", file=sys.stderr)
            return 1
        applied = {"deployment_id": record["id"], "status": record["status"]}
    report = {k: v for k, v in report.items() if k not in ("ident", "signals")}
    if args.json:
        print(json.dumps({"robot": robot, **report, "applied": applied}, default=float))
    else:
        print(text_report(report))
        if applied is not None:
            print(f"applied: deployment {applied['deployment_id']} {applied['status']}")
    sys.stdout.flush()
    return 0


# ---------------------------------------------------------------------------------------------
# Live
# ---------------------------------------------------------------------------------------------
def live(args: argparse.Namespace) -> int:
    """Follow the robot's states, commands and deployments on the bus (as mrrctl record), and check each
    window of ``--window`` seconds against the enclosure; the rolling count on /identification."""
    from services.bus import Mailbox, close_session, follow_deployments, open_session, stop_on_signals  # noqa
    from shared.runtime.deployment import deployment_spec  # noqa: PLC0415
    from shared.wire.messages import DeploymentMsg, JointState, TorqueCommand, decode  # noqa: PLC0415
    if args.robot is None:
        raise InputError("--robot", "name the robot to follow with --live")
    if not (math.isfinite(args.seconds) and args.seconds > 0):
        raise InputError("--seconds", f"must be a positive number, got {args.seconds}")
    if not (math.isfinite(args.window) and 0.5 <= args.window <= args.seconds):
        raise InputError("--window", f"must be at least 0.5 s and at most --seconds, got {args.window}")
    keys = robot_keys(args.robot)
    lock, stop = threading.Lock(), threading.Event()
    states, commands = {}, {}
    session = open_session(args.zenoh)

    def take(kind, cls, into, key):
        def received(sample) -> None:
            try:
                msg = decode(sample.payload.to_bytes(), cls)
            except InputError:
                return
            with lock:
                into[msg.seq] = msg
        return session.declare_subscriber(key, received)

    subscribers = [take("state", JointState, states, keys.state), take("command", TorqueCommand, commands, keys.command)]
    deployments = Mailbox()
    subscribers += follow_deployments(session, keys, deployments)
    stop_on_signals(stop)
    publisher = session.declare_publisher(keys.identification)
    spec, windows, outside_windows, report_windows = None, 0, 0, []
    deadline = time.monotonic() + args.seconds
    next_window = time.monotonic() + args.window
    try:
        while not stop.is_set() and time.monotonic() < deadline:
            data = deployments.take(0.1)
            if data is not None:
                try:
                    spec = deployment_spec(decode(data, DeploymentMsg))
                except InputError as e:
                    print(f"mrrctl identify: deployment refused: {e}", file=sys.stderr, flush=True)
            if time.monotonic() < next_window or spec is None:
                continue
            next_window += args.window
            with lock:
                seqs = sorted(s for s in states if s in commands and states[s].deployment_id == spec.id)
                window = [(states[s], commands[s]) for s in seqs]
                states.clear()
                commands.clear()
            result = live_window(spec, window)
            if result is None:
                continue
            windows += 1
            outside_windows += result["outside"]
            result.update(windows=windows, windows_outside=outside_windows, time=time.time())
            report_windows.append(result)
            publisher.put(json.dumps(result).encode())
            if not args.json:
                print(f"window {windows}: {result['samples']} samples, outside per joint "
                      f"{[round(100 * f, 2) for f in result['fraction_outside']]} %, windows outside "
                      f"{outside_windows}/{windows}", flush=True)
    finally:
        close_session(session, publisher, *subscribers)
    if args.json:
        print(json.dumps({"robot": args.robot, "windows": windows, "windows_outside": outside_windows,
                          "reports": report_windows}))
    return 0


def live_window(spec, window: list) -> dict | None:
    """The conformance of one window of (state, command) pairs of deployment ``spec``; None if too few."""
    rate = spec.settings.rate_hz
    if len(window) < int(2 * rate):  # the filter trims half a second at each end
        return None
    t = np.array([s.time for s, _ in window])
    q = np.array([s.q for s, _ in window])
    tau = np.array([c.tau for _, c in window])
    signals = idn.filtered(t, q, tau, rate)
    conf = idn.conformance(spec.model, spec.settings, signals)
    return {"deployment_id": spec.id, "samples": int(signals.t.size), "fraction_outside": conf.fraction.tolist(),
            "outside": bool(conf.outside.any()), "rho_norm_mean": float(conf.rho_norm.mean())}
