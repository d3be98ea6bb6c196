"""One deployment, read in one place: a ``DeploymentMsg`` -> ``DeploymentSpec`` (assembly, settings,
plant spec, uncertainty and the model built from them, once per receiver).

The controller design (the Monte Carlo gains of Sec. III.B and, for the classical controller, its
constants) is made once, by whoever publishes the deployment (config_api), and travels in the
message as ``design``, stamped with the digest of the inputs it was made from (assembly, settings,
uncertainty and the bytes of the library's files). A receiver recomputes the digest from its own
copy of the inputs and refuses a design made for others, so a controller whose library differs
from config_api's never runs gains designed for another robot. A message without a design (a
hand-published one) is designed by its receiver.
"""
from __future__ import annotations

import copy
import hashlib
import json
from dataclasses import dataclass, fields, replace
from functools import cached_property

import numpy as np

from shared.control.controller import ClassicalConstants, ControlSettings, Deployment, Gains, make_deployment
from shared.core.errors import InputError
from shared.core.recent import Recent
from shared.model.assembly import Assembly, assembly_from_dict
from shared.model.library import ModuleLibrary, resolve_library
from shared.model.plant_spec import PlantSpec
from shared.model.robot import RobotModel, build_model, model_for
from shared.wire.messages import DeploymentMsg

# 2: constant Q weights q_diag, lambda_min_min, omega_requested; design warnings
# 3: the coupled gain cap (coupling, coupling_min, kappa_max_decoupled), inertia_row_sum; the guarantee
DESIGN_VERSION = 3
_GAIN_ARRAYS = ("kp", "ki", "kd", "p_unit", "integral_limit", "q_diag", "inertia_row_sum")
# process-wide caches (forget_recent() empties them)
_models = Recent()  # inputs_digest(assembly, uncertainty=...) -> RobotModel (checked)
_designs = Recent()  # design digest -> (Deployment, design field)


def forget_recent() -> None:
    """Drop the recent models and designs: the next deployment builds and designs anew (to measure it)."""
    _models.clear()
    _designs.clear()


@dataclass(frozen=True, eq=False)
class DeploymentSpec:
    """What a deployment message describes, parsed and built once."""

    id: str
    assembly: Assembly
    settings: ControlSettings
    plant: PlantSpec | None  # None: the plant's own spec
    uncertainty: dict | None  # the uncertainty side file replacing the library's, if any
    model: RobotModel  # nominal + interval box (the uncertainty applied)
    design: dict | None  # the shipped design (see the module docstring), None: design it here
    msg: DeploymentMsg

    @property
    def period_s(self) -> float:
        return 1.0 / self.settings.rate_hz

    @cached_property
    def digest(self) -> str:
        return design_digest(self.assembly, self.settings, self.uncertainty)


def deployment_spec(msg: DeploymentMsg) -> DeploymentSpec:
    """Parse and build everything ``msg`` describes (a recent model of the same inputs reused);
    InputError names the deployment and the field."""
    where = f"deployment {msg.id!r}"
    assembly = assembly_from_dict(msg.assembly)
    settings = ControlSettings.from_dict(msg.settings, f"{where} settings")
    plant = PlantSpec.from_dict(msg.plant, f"{where} plant") if msg.plant else None
    if plant is not None and "rate_hz" in msg.plant and plant.rate_hz != settings.rate_hz:
        raise InputError(f"{where} plant.rate_hz", f"{plant.rate_hz} Hz differs from the control rate "
                                                   f"settings.rate_hz = {settings.rate_hz} Hz")
    key = inputs_digest(assembly, uncertainty=msg.uncertainty)
    model = _models.get_or_make(key, lambda: _with_torque_limits(model_for(assembly, msg.uncertainty), where))
    if msg.design is not None and not isinstance(msg.design, dict):
        raise InputError(f"{where} design", "must be an object")
    return DeploymentSpec(msg.id, assembly, settings, plant, msg.uncertainty, model, msg.design, msg)


def local_spec(deployment_id: str, assembly: Assembly, settings: ControlSettings, plant: PlantSpec | None = None,
               library: ModuleLibrary | None = None) -> DeploymentSpec:
    """A deployment made in this process (the offline runs), as a receiver would read its message."""
    msg = DeploymentMsg(deployment_id, assembly.to_dict(), settings.to_dict(), plant.to_dict() if plant else {})
    model = _with_torque_limits(build_model(assembly, library), f"deployment {deployment_id!r}")
    return DeploymentSpec(deployment_id, assembly, settings, plant, None, model, None, msg)


def _with_torque_limits(model: RobotModel, where: str) -> RobotModel:
    torque = model.limits.torque
    if not np.all(np.isfinite(torque)) or np.any(torque <= 0):
        raise InputError(f"{where} model {model.name!r} limits.torque",
                         "every joint needs a finite positive torque limit")
    return model


def plant_spec_of(spec: DeploymentSpec, default: PlantSpec) -> PlantSpec:
    """The plant spec a simulated plant runs: the deployment's, else ``default``, at the control rate."""
    return replace(spec.plant or default, rate_hz=spec.settings.rate_hz)


# ---------------------------------------------------------------------------------------------
# The design, made once and checked by digest
# ---------------------------------------------------------------------------------------------
def _library_bytes_digest(assembly: Assembly) -> str:
    """sha256 over the names and bytes of the library's files (a folder, or a file and its side file)."""
    path = resolve_library(assembly.library, assembly.source_dir)
    files = sorted(p for p in path.iterdir() if p.is_file()) if path.is_dir() else \
        [p for p in (path, path.parent / "uncertainty.json") if p.is_file()]
    h = hashlib.sha256()
    for p in files:
        h.update(p.name.encode() + b"\0" + hashlib.sha256(p.read_bytes()).digest())
    return h.hexdigest()


def inputs_digest(assembly: Assembly, **inputs) -> str:
    """sha256 of an assembly, the bytes of its library's files and further ``inputs`` (JSON values):
    the key of whatever is built from them."""
    inputs.update(assembly=assembly.to_dict(), library=_library_bytes_digest(assembly))
    return hashlib.sha256(json.dumps(inputs, sort_keys=True, allow_nan=True).encode()).hexdigest()


def design_digest(assembly: Assembly, settings: ControlSettings, uncertainty: dict | None) -> str:
    """The digest of every input of the design."""
    return inputs_digest(assembly, version=DESIGN_VERSION, settings=settings.to_dict(), uncertainty=uncertainty)


def design_of(deployment: Deployment, digest: str) -> dict:
    """The design of ``deployment`` as a message field: gains and classical constants, exact floats
    (without the Monte Carlo curve, which no receiver needs: a message's size stays apart from it)."""
    g = deployment.gains
    gains = {f.name: (getattr(g, f.name).tolist() if f.name in _GAIN_ARRAYS else float(getattr(g, f.name)))
             for f in fields(Gains) if f.name != "mc_curve"}
    c = deployment.classical
    classical = None if c is None else {f.name: float(getattr(c, f.name)) for f in fields(ClassicalConstants)}
    return {"version": DESIGN_VERSION, "digest": digest, "gains": gains, "classical": classical,
            "warnings": list(deployment.warnings), "xi_bound": deployment.xi_bound,
            "guarantee": copy.deepcopy(deployment.guarantee)}


def _gains_from(d: dict, where: str) -> Gains:
    try:
        kw = {f.name: (np.asarray(d[f.name], dtype=float) if f.name in _GAIN_ARRAYS else float(d[f.name]))
              for f in fields(Gains) if f.name != "mc_curve"}
    except (KeyError, TypeError, ValueError) as e:
        raise InputError(f"{where}.gains", f"incomplete or not numeric: {e}") from None
    return Gains(**kw, mc_curve=np.empty(0))


def build_deployment(spec: DeploymentSpec) -> Deployment:
    """The controller's deployment of ``spec``: the shipped design when its digest matches these
    inputs (InputError when it does not), designed here when the message carries none."""
    if spec.design is None:
        return make_deployment(spec.model, spec.settings, spec.id)
    where = f"deployment {spec.id!r} design"
    d = spec.design
    if d.get("version") != DESIGN_VERSION:
        raise InputError(f"{where}.version", f"{d.get('version')!r} is not supported (expected {DESIGN_VERSION})")
    if d.get("digest") != spec.digest:
        raise InputError(f"{where}.digest", "was made from other inputs than this receiver's (assembly, "
                                            "settings, uncertainty or the library's files differ)")
    gains = _gains_from(d.get("gains") or {}, where)
    n = spec.model.dof
    if any(getattr(gains, name).shape != (n,) for name in ("kp", "ki", "kd", "integral_limit", "q_diag",
                                                                 "inertia_row_sum")):
        raise InputError(f"{where}.gains", f"needs {n} values per joint gain")
    classical = None
    if spec.settings.controller == "classical":
        try:
            classical = ClassicalConstants(**{f.name: float(d["classical"][f.name])
                                              for f in fields(ClassicalConstants)})
        except (KeyError, TypeError, ValueError) as e:
            raise InputError(f"{where}.classical", f"incomplete or not numeric: {e}") from None
    return make_deployment(spec.model, spec.settings, spec.id, gains=gains, classical=classical)


def designed(spec: DeploymentSpec) -> tuple[Deployment, dict]:
    """Design ``spec`` here (the publisher's side): the deployment and its design field. A recent
    design of the same digest is reused (the deployment relabelled, its bound's buffers shared:
    to describe it; a controller builds its own, ``build_deployment``)."""
    digest = spec.digest

    def make() -> tuple[Deployment, dict]:
        deployment = make_deployment(spec.model, spec.settings, spec.id)
        return deployment, design_of(deployment, digest)
    deployment, design = _designs.get_or_make(digest, make)
    return replace(deployment, id=spec.id), copy.deepcopy(design)
