"""``mrrctl model ASSEMBLY``: the generated robot model (nominal values and interval bounds), the
nominal gravity torque and mass matrix at a configuration, and URDF / MJCF export."""
from __future__ import annotations

import argparse
import json
import math
import os
from dataclasses import asdict
from pathlib import Path

import numpy as np

from cli.deploy import guarantee_lines, read_json
from shared.control.controller import ControlSettings, make_deployment
from shared.core.errors import InputError
from shared.model.assembly import load_assembly
from shared.model.dynamics import gravity_torque, mass_matrix, pinocchio_model
from shared.model.inertia import INERTIA_ORDER
from shared.model.library import FRICTION_MODELS, ModelErrorSpec, perturbed_library
from shared.model.library_loader import load_library
from shared.model.robot import RobotModel, build_model
from shared.model.urdf import urdf_string
from shared.sim.mjcf import mjcf_string

STANDARD_PARAMETER_NAMES = ("m", "mcx", "mcy", "mcz") + tuple(f"I{'xyz'[i]}{'xyz'[j]}" for i, j in INERTIA_ORDER)
LIMIT_FIELDS = (("position_lower", "position_lower_rad"), ("position_upper", "position_upper_rad"),
                ("velocity", "velocity_rad_s"), ("acceleration", "acceleration_rad_s2"),
                ("torque", "torque_Nm"), ("torque_rate", "torque_rate_Nm_s"))


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "model", help="show the generated robot model; export URDF / MJCF",
        description="Build the robot model of an assembly: nominal parameters with their interval "
                    "bounds, and at --q the nominal gravity torque and mass matrix.")
    p.add_argument("assembly", metavar="ASSEMBLY", help="assembly JSON file, or a shipped name (paper-5, panda)")
    p.add_argument("--q", metavar="Q1,Q2,...",
                   help="joint configuration in rad, one value per joint (a negative first value: --q=-0.5,...)")
    p.add_argument("--urdf", metavar="OUT", type=Path, help="write the URDF (nominal parameters)")
    p.add_argument("--mjcf", metavar="OUT", type=Path, help="write the MuJoCo MJCF")
    p.add_argument("--model-error", metavar="SPEC.json", type=Path,
                   help="write the MJCF with 'true' parameters perturbed by this model-error spec (needs --mjcf, --seed)")
    p.add_argument("--seed", type=int, help="seed of the model-error draw")
    p.add_argument("--settings", metavar="JSON", type=Path,
                   help="control settings (ControlSettings fields) of the design shown (default: the defaults)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of a table")


def parse_q(text: str, dof: int) -> np.ndarray:
    """``q1,q2,...`` -> an array of ``dof`` finite numbers."""
    parts = [s.strip() for s in text.split(",")]
    try:
        q = np.array([float(s) for s in parts])
    except ValueError:
        raise InputError("--q", f"not a comma-separated list of numbers: {text!r}") from None
    if q.size != dof:
        raise InputError("--q", f"expected {dof} values (one per joint), got {q.size}")
    if not np.all(np.isfinite(q)):
        raise InputError("--q", f"values must be finite, got {text!r}")
    return q


def read_model_error(path: Path) -> ModelErrorSpec:
    where = f"--model-error {path.name}"
    try:
        data = json.loads(path.read_text())
    except OSError as e:
        raise InputError("--model-error", f"cannot read {path}: {e.strerror}") from None
    except json.JSONDecodeError as e:
        raise InputError(where, f"not valid JSON: {e}") from None
    return ModelErrorSpec.from_dict(data, where)


def _bounds(nominal, box) -> list:
    """[lower, nominal, upper] along a new last axis."""
    return np.stack([box.lo, np.asarray(nominal, dtype=float), box.hi], axis=-1).tolist()


def _finite_or_none(x: float):
    return float(x) if math.isfinite(x) else None


def model_report(model: RobotModel, q: np.ndarray | None = None) -> dict:
    """The model as a JSON-ready dict: per link and joint, [lower, nominal, upper] of every
    uncertain parameter; at ``q``, the nominal gravity torque and mass matrix (armature included)."""
    links, std = [], model.inertial
    for i in range(model.dof):
        links.append({
            "index": i + 1, "joint": model.joint_names[i], "module": model.joint_modules[i],
            "mass_kg": _bounds(model.mass.nominal[i], model.mass.box[i]),
            "com_m": _bounds(model.com.nominal[i], model.com.box[i]),
            "inertia_com_kgm2": dict(zip((n[1:] for n in STANDARD_PARAMETER_NAMES[4:]), [
                _bounds(model.inertia_com.nominal[i][a, b], model.inertia_com.box[i][a, b])
                for a, b in INERTIA_ORDER])),
            "standard_parameters": dict(zip(STANDARD_PARAMETER_NAMES, _bounds(std.nominal[i], std.box[i]))),
        })
    friction = {}
    for group in model.friction:
        names = FRICTION_MODELS[group.kind].names
        for row, j in enumerate(group.joints):
            friction[int(j)] = {"kind": group.kind, "params": dict(zip(names, _bounds(
                group.params.nominal[row], group.params.box[row])))}
    joints = [{
        "name": name, "module": model.joint_modules[i],
        "limits": {key: _finite_or_none(getattr(model.limits, f)[i]) for f, key in LIMIT_FIELDS},
        "gear_ratio": float(model.gear_ratio[i]),
        "armature_kgm2": _bounds(model.armature.nominal[i], model.armature.box[i]),
        "friction": friction[i],
    } for i, name in enumerate(model.joint_names)]
    report = {"assembly": model.name, "library": model.library, "modules": list(model.module_ids),
              "dof": model.dof, "joint_names": list(model.joint_names), "total_mass_kg": model.total_mass,
              "gravity_m_s2": model.gravity.tolist(), "tool_placement": model.tool_placement.tolist(),
              "links": links, "joints": joints}
    if q is not None:  # g0(q) and M0(q) of eq. 4, nominal parameters
        pm = pinocchio_model(model)
        data = pm.createData()
        report.update(q_rad=q.tolist(), gravity_torque=gravity_torque(pm, data, q).tolist(),
                      mass_matrix=mass_matrix(pm, data, q).tolist())
    return report


def design_report(model: RobotModel, settings: ControlSettings) -> dict:
    """The controller design at ``settings``: gains, kappa_init, and the robust design's verdicts
    (``guarantee``: mu, kappa_max coupled and decoupled, the sampled-loop margin, the ultimate bound), or
    the refusal (``refused``: where, reason)."""
    try:
        dep = make_deployment(model, settings)
    except InputError as e:
        return {"controller": settings.controller, "rate_hz": settings.rate_hz,
                "refused": {"where": e.where, "reason": e.reason}}
    g = dep.gains
    return {"controller": settings.controller, "rate_hz": settings.rate_hz, "kp": float(g.kp[0]),
            "ki": float(g.ki[0]), "kd": float(g.kd[0]), "kappa_init": g.kappa_init, "kappa_max": g.kappa_max,
            "guarantee": dep.guarantee, "warnings": list(dep.warnings)}


def _fmt(values) -> str:
    return " ".join(f"{v:.6g}" for v in np.ravel(values))


def _table(report: dict) -> str:
    r = report
    jw = max(len("joint"), *(len(n) for n in r["joint_names"]))
    mw = max(len("module"), *(len(link["module"]) for link in r["links"]))
    lines = [f"{r['assembly']}: {r['dof']} joints, library {r['library']!r}, modules {', '.join(r['modules'])}",
             f"total mass {r['total_mass_kg']:.6g} kg (nominal), gravity [{_fmt(r['gravity_m_s2'])}] m/s^2", "",
             f"{'link':>4}  {'joint':<{jw}}  {'module':<{mw}}  {'mass kg [lower nominal upper]':<30}  com m (nominal)"]
    for link in r["links"]:
        lines.append(f"{link['index']:>4}  {link['joint']:<{jw}}  {link['module']:<{mw}}  "
                     f"{_fmt(link['mass_kg']):<30}  {_fmt([c[1] for c in link['com_m']])}")
    lines += ["", f"{'joint':<{jw}}  {'q range rad':<18} {'qd max':>7} {'tau max':>8} {'gear':>6}  "
                  f"{'armature kg m^2 [lo nom hi]':<30}  friction (nominal)"]
    for j in r["joints"]:
        lim = j["limits"]
        fric = ", ".join(f"{k} {v[1]:.6g}" for k, v in j["friction"]["params"].items())
        lines.append(f"{j['name']:<{jw}}  {_fmt([lim['position_lower_rad'], lim['position_upper_rad']]):<18} "
                     f"{lim['velocity_rad_s']:>7.4g} {lim['torque_Nm']:>8.4g} {j['gear_ratio']:>6.4g}  "
                     f"{_fmt(j['armature_kgm2']):<30}  {j['friction']['kind']}: {fric}")
    if "q_rad" in r:
        lines += ["", f"at q = [{_fmt(r['q_rad'])}] rad (nominal, no friction):",
                  f"gravity torque N m: [{_fmt(r['gravity_torque'])}]", "mass matrix kg m^2 (armature included):"]
        lines += [f"  {' '.join(f'{v:>11.5g}' for v in row)}" for row in r["mass_matrix"]]
    d = r["design"]
    lines += ["", f"design ({d['controller']} at {d['rate_hz']:g} Hz):"]
    if "refused" in d:
        lines.append(f"  refused: {d['refused']['where']}: {d['refused']['reason']}")
    else:
        lines.append(f"  kp {d['kp']:.4g} ki {d['ki']:.4g} kd {d['kd']:.4g}, kappa_C {d['kappa_init']:.4g} "
                     f"(max {d['kappa_max']:.4g})")
        lines += [f"  {line}" for line in guarantee_lines(d["guarantee"])]
        lines += [f"  warning: {w}" for w in d["warnings"]]
    return "\n".join(lines)


def _write_all(outputs: list[tuple[str, Path, str]]) -> None:
    """Write every output or none: each goes to a temporary file beside its target, and the
    targets are replaced only once all temporary files are written."""
    temps: list[Path] = []
    flag, path = "", Path()
    try:
        for flag, path, text in outputs:
            tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)  # mode as umask allows
            temps.append(tmp)
            with os.fdopen(fd, "w") as f:
                f.write(text)
        for (flag, path, _), tmp in zip(outputs, temps):
            os.replace(tmp, path)
    except OSError as e:
        for tmp in temps:
            tmp.unlink(missing_ok=True)
        raise InputError(flag, f"cannot write {path}: {e.strerror}") from None


def run(args: argparse.Namespace) -> int:
    if args.model_error is not None and (args.mjcf is None or args.seed is None):
        raise InputError("--model-error", "needs --mjcf OUT (the perturbed plant is an MJCF) and --seed N")
    if args.seed is not None and args.model_error is None:
        raise InputError("--seed", "only used with --model-error")
    if args.seed is not None and args.seed < 0:
        raise InputError("--seed", f"must be a non-negative integer, got {args.seed}")
    if args.urdf is not None and args.mjcf is not None and args.urdf.resolve() == args.mjcf.resolve():
        raise InputError("--mjcf", "same file as --urdf")
    assembly = load_assembly(args.assembly)
    library = load_library(assembly.library, assembly.source_dir)
    model = build_model(assembly, library)
    q = None if args.q is None else parse_q(args.q, model.dof)
    outputs = []
    if args.urdf is not None:
        outputs.append(("--urdf", args.urdf, urdf_string(model)))
    if args.mjcf is not None:
        plant, note = model, "nominal parameters"
        if args.model_error is not None:
            spec = read_model_error(args.model_error)
            plant = build_model(assembly, perturbed_library(library, spec, args.seed))
            note = (f"true parameters drawn from model-error spec {args.model_error.name} "
                    f"{json.dumps(asdict(spec))} with seed {args.seed}").replace("--", "- -")
        outputs.append(("--mjcf", args.mjcf, mjcf_string(plant, note=note)))
    settings = ControlSettings.from_dict(read_json(args.settings, "--settings"), "--settings") \
        if args.settings is not None else ControlSettings()
    report = model_report(model, q)
    report["design"] = design_report(model, settings)
    _write_all(outputs)
    if args.json:
        report["written"] = {flag.lstrip("-"): str(path) for flag, path, _ in outputs}
        print(json.dumps(report, indent=2, allow_nan=False))
    else:
        print(_table(report))
        for flag, path, _ in outputs:
            print(f"wrote {flag.lstrip('-')}: {path}")
    return 0
