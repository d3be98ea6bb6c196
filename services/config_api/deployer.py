"""What the config_api does, apart from HTTP: validate a request as every receiver reads a deployment
(``shared.runtime.deployment.deployment_spec``) and check that it can hold itself (``shared.control.feasibility``:
refused beyond ``max_joints`` or when gravity exceeds a torque limit at rest, warned when it does
elsewhere in the joint range: the summary's ``warnings``), store it, make its controller design once
off the event loop (``designed``: the Monte Carlo gains), store the design and publish the deployment with it, and follow
the controller's diagnostics to know when it runs. One deployment request is handled at a time; one of the
same inputs as a recent one reuses its model, hold check and design (``shared.runtime.deployment``).

After a restart the stored design is published again as it was (no new Monte Carlo); a stored
deployment whose design no longer matches its inputs (the library's files changed) is failed, and
one whose design is of an older ``DESIGN_VERSION`` (this release designs differently) is designed
again from its stored inputs (logged; failed if the new design refuses it)."""
from __future__ import annotations

import asyncio
import re
import secrets
import threading
from dataclasses import dataclass

import numpy as np

from shared.control.controller import Deployment
from shared.control.feasibility import MAX_JOINTS, hold_check
from shared.core.errors import InputError
from shared.core.recent import Recent
from shared.model.assembly import assembly_from_dict
from shared.model.library import LIBRARIES_ROOT, with_uncertainty
from shared.model.library_loader import load_library
from shared.model.robot import RobotModel, rest_configuration
from shared.runtime.deployment import DESIGN_VERSION, DeploymentSpec, build_deployment, deployment_spec, designed
from shared.runtime.motion import move_to, named_trajectory, scenario_trajectories
from shared.wire.messages import DeploymentMsg, Diagnostics, TrajectoryRequest, flags_raised, motion_outcome

from .bus_link import BusLink
from .schemas import AssemblyIn, TrajectoryIn
from .store import DeploymentRow, Store, UncertaintyRow

_LIBRARY_NAME = re.compile(r"[A-Za-z0-9_-]{1,64}")
_DRAFT = "request"  # the id of a request's message while it is checked, before it is stored


def log(text: str) -> None:
    print(f"config_api: {text}", flush=True)


@dataclass(frozen=True, eq=False)
class Built:
    """A deployment row with the model it was built from."""

    row: DeploymentRow
    model: RobotModel


def summary(deployment: Deployment, design: dict) -> dict:
    """What GET /deployment shows of a deployment: small (the design's Monte Carlo curve stays out)."""
    model, gains = deployment.model, deployment.gains
    mass = model.mass
    return {"dof": model.dof, "joint_names": list(model.joint_names), "total_mass_kg": model.total_mass,
            "link_mass_kg": {"nominal": mass.nominal.tolist(), "lo": mass.box.lo.tolist(), "hi": mass.box.hi.tolist()},
            "gains": {"kp": gains.kp.tolist(), "ki": gains.ki.tolist(), "kd": gains.kd.tolist()},
            "kappa_init": gains.kappa_init, "kappa_max": gains.kappa_max, "lambda_m_max": gains.lambda_m_max,
            "design_digest": design["digest"], "warnings": list(deployment.warnings),
            "xi_bound": deployment.xi_bound, "guarantee": design.get("guarantee", {})}


def shipped_library_names() -> list[str]:
    return sorted(p.name for p in LIBRARIES_ROOT.iterdir() if (p / "library.json").is_file())


def check_library(name: str, where: str = "assembly.library") -> None:
    """Over HTTP an assembly names a shipped library: no file paths on the server."""
    if not _LIBRARY_NAME.fullmatch(name) or name not in shipped_library_names():
        raise InputError(where, f"{name!r} is not a library under deploy/libraries; known: {shipped_library_names()}")


def checked(msg: DeploymentMsg) -> DeploymentSpec:
    """``deployment_spec(msg)`` of a request's draft message: the same checks as every receiver's,
    the InputError naming the field of the request (``settings.rate_hz``, not ``deployment 'request'
    settings.rate_hz``)."""
    try:
        return deployment_spec(msg)
    except InputError as e:
        prefix = f"deployment {msg.id!r} "
        if e.where.startswith(prefix):
            raise InputError(e.where[len(prefix):], e.reason) from None
        raise


def design_for(msg: DeploymentMsg) -> tuple[Deployment, dict]:
    """The deployment and the design of the message to publish, parsed as its receivers will parse
    it (the model of its checked draft reused); InputError if it cannot be designed."""
    return designed(deployment_spec(msg))


class Deployer:
    """The store, the bus link and the deployments they describe."""

    def __init__(self, store: Store, link: BusLink, max_joints: int = MAX_JOINTS):
        self.store, self.link, self.max_joints = store, link, max_joints
        self._lock = asyncio.Lock()  # one deployment request at a time
        self._state_lock = threading.Lock()  # the three below, shared with the Zenoh thread
        self._pending: Built | None = None
        self._active: Built | None = None
        self._diagnostics: Diagnostics | None = None  # the latest sample (its flag counts: what was raised since)
        self._named = scenario_trajectories()  # the named trajectories the controller knows
        self._held = Recent()  # design digest -> hold_check's warnings (its refusals are not kept)
        link.on_diagnostics = self.diagnostics_arrived
        self._restore()

    def _restore(self) -> None:
        """After a restart (or a crash): fail what was being computed, rebuild the active and the
        pending deployment from their stored inputs and design (checked against its digest as the
        controller checks it, no new Monte Carlo), publish the newest as it was published."""
        self.store.fail_interrupted()
        for status in ("active", "pending"):
            row = self.store.with_status(status)
            if row is None:
                continue
            try:
                check_library(self.store.assembly(row.assembly_id).body.get("library", ""))
                spec = deployment_spec(self.message(row))
                if row.design is not None and row.design.get("version") != DESIGN_VERSION:
                    row = self._redesign(row, spec)
                elif row.design is not None:  # its digest checked as the controller checks it, no Monte
                    build_deployment(spec)  # Carlo (a row stored before designs were: its controller designs it)
                built = Built(row, spec.model)
            except InputError as e:  # the library changed under a stored assembly or design
                self.store.mark_failed(row.id, f"cannot be rebuilt after a restart: {e}")
                log(f"deployment {row.id} ({row.status}) failed after the restart: {e}")
                continue
            if status == "active":
                self._active = built
            else:
                self._pending = built
        newest = self._pending or self._active
        if newest is not None:
            self.link.publish_deployment(self.message(newest.row))

    def _redesign(self, row: DeploymentRow, spec: DeploymentSpec) -> DeploymentRow:
        """A stored design of an older DESIGN_VERSION: designed again from the stored inputs, its
        summary and design stored in place (the status kept); InputError if refused now."""
        old = row.design.get("version")
        log(f"deployment {row.id} ({row.status}) has a design of version {old!r}, this release designs version "
            f"{DESIGN_VERSION}: designing it again from its stored inputs")
        deployment, design = designed(spec)
        described = summary(deployment, design)
        described["warnings"] += hold_check(spec.model, spec.settings, self.max_joints)
        self.store.set_design(row.id, described, design)
        log(f"deployment {row.id} redesigned (digest {design['digest'][:12]})")
        return self.store.deployment(row.id)

    def message(self, row: DeploymentRow) -> DeploymentMsg:
        body = self.store.assembly(row.assembly_id).body
        return DeploymentMsg(id=row.id, assembly=assembly_from_dict(body).to_dict(), settings=row.settings,
                             plant=row.plant, created=row.created, uncertainty=row.uncertainty, design=row.design)

    async def dry_run(self, request: AssemblyIn) -> tuple[dict, dict]:
        """(summary, design) of ``request`` as ``deploy`` would make them (InputError as it would refuse),
        nothing stored, nothing published."""
        body = request.assembly_dict()
        check_library(body["library"])
        override = self.store.uncertainty(body["library"])
        draft = DeploymentMsg(id=_DRAFT, assembly=body, settings=dict(request.settings or {}),
                              plant=dict(request.plant or {}), uncertainty=None if override is None else override.spec)
        spec, holding = await asyncio.to_thread(self._checked, draft)
        deployment, design = await asyncio.to_thread(designed, spec)
        described = summary(deployment, design)
        described["warnings"] += holding
        return described, design

    async def deploy(self, request: AssemblyIn, requested_by: str, client: str = "") -> tuple[int, DeploymentRow]:
        """Validate, store, design, publish. A bad assembly, settings or plant spec: InputError, nothing
        stored, nothing changed; a controller design that fails (InputError): stored as failed,
        InputError, nothing changed on the bus."""
        body = request.assembly_dict()
        check_library(body["library"])
        override = self.store.uncertainty(body["library"])
        uncertainty = None if override is None else override.spec
        plant = dict(request.plant or {})  # {}: the plant's own spec
        draft = DeploymentMsg(id=_DRAFT, assembly=body, settings=dict(request.settings or {}), plant=plant,
                              uncertainty=uncertainty)
        spec, holding = await asyncio.to_thread(self._checked, draft)
        async with self._lock:
            assembly_id, deployment_id = self.store.add_request(body["name"], body, spec.settings.to_dict(), plant,
                                                                requested_by, uncertainty, client)
            try:  # the message as it will be published, designed once for every receiver
                deployment, design = await asyncio.to_thread(
                    design_for, self.message(self.store.deployment(deployment_id)))
            except Exception as e:  # InputError (422), or a numerical failure of the design (500)
                self.store.mark_failed(deployment_id, str(e) if isinstance(e, InputError) else
                                       f"the design failed: {type(e).__name__}: {e}")
                raise
            with self._state_lock:
                described = summary(deployment, design)
                described["warnings"] += holding
                self.store.mark_pending(deployment_id, described, design)
                row = self.store.deployment(deployment_id)
                self._pending = Built(row, deployment.model)
            self.link.publish_deployment(self.message(row))
            return assembly_id, row

    def _checked(self, draft: DeploymentMsg) -> tuple[DeploymentSpec, list[str]]:
        """(a worker thread) ``checked(draft)`` and whether it can hold itself: ``hold_check``'s
        warnings, those of a recent request of the same inputs reused."""
        spec = checked(draft)
        holding = self._held.get_or_make(spec.digest, lambda: hold_check(spec.model, spec.settings, self.max_joints))
        return spec, list(holding)

    def diagnostics_arrived(self, msg: Diagnostics) -> None:
        """On a Zenoh thread: the controller runs the pending deployment -> it is the active one;
        it counts a refused deployment since the previous sample -> the pending one failed (only one is
        pending at a time)."""
        with self._state_lock:
            before, self._diagnostics = self._diagnostics, msg
            pending = self._pending
            if pending is None:
                return
            if msg.deployment_id == pending.row.id and self.store.activate(pending.row.id):
                self._active = Built(self.store.deployment(pending.row.id), pending.model)
                self._pending = None
            elif flags_raised(before, msg).get("deployment_rejected"):
                self.store.mark_failed(pending.row.id, "the controller refused it (see its log)")
                self._pending = None
                if self._active is not None:  # late joiners get the one that runs
                    self.link.publish_deployment(self.message(self._active.row), put=False)

    def active(self) -> Built | None:
        with self._state_lock:
            return self._active

    def start_position(self, model: RobotModel) -> np.ndarray:
        """Where a new trajectory starts, as the controller does: its latest reference (else the
        measured position) from the diagnostics; the rest configuration before any."""
        latest = self.link.latest_diagnostics()
        if latest is not None and latest[0]["dof"] == model.dof and (latest[0]["q_d"] or latest[0]["q"]):
            q = np.asarray(latest[0]["q_d"] or latest[0]["q"], dtype=float)
            return q.clip(model.limits.position_lower, model.limits.position_upper)
        return rest_configuration(model.limits)

    def trajectory(self, request: TrajectoryIn, model: RobotModel) -> TrajectoryRequest:
        """The request checked against the active model's limits (InputError naming the field), published."""
        if request.kind == "named":
            if not request.name:
                raise InputError("trajectory.name", "required for kind 'named'")
            named_trajectory(request.name, model, self.start_position(model), self._named)
        elif request.kind == "move":
            self._check_move(request, model)
        msg = TrajectoryRequest(request.kind, request.name, request.target, request.duration_s,
                                id=secrets.token_hex(8))
        self.link.publish_trajectory(msg)
        return msg

    def motion_outcome(self, request_id: str, timeout_s: float) -> tuple[str, str]:
        """(status, reason) of the motion request ``request_id`` as the controller's diagnostics report
        it: started, refused or superseded, as soon as one is; after ``timeout_s`` the last one seen
        (waiting, or "" if the controller said nothing of it)."""
        seen = ("", "the controller did not report it")

        def settled(msg: Diagnostics):
            nonlocal seen
            seen = motion_outcome(msg, request_id) or seen
            return seen if seen[0] not in ("", "waiting") else None
        return self.link.wait_diagnostics(settled, timeout_s) or seen

    def _check_move(self, request: TrajectoryIn, model: RobotModel) -> None:
        if request.target is None:
            raise InputError("trajectory.target", "required for kind 'move'")
        if len(request.target) != model.dof:
            raise InputError("trajectory.target", f"needs {model.dof} joint positions (assembly {model.name!r}), "
                                                  f"got {len(request.target)}")
        lim = model.limits
        for i, (name, q) in enumerate(zip(model.joint_names, request.target)):
            if not lim.position_lower[i] <= q <= lim.position_upper[i]:
                raise InputError(f"trajectory.target[{i}]", f"{q} rad is outside the range "
                                 f"[{lim.position_lower[i]:.6g}, {lim.position_upper[i]:.6g}] of joint {name!r}")
        if request.duration_s is not None:
            fastest = move_to(self.start_position(model), request.target, lim, None).duration
            if request.duration_s < fastest:
                raise InputError("trajectory.duration_s", f"{request.duration_s} s is too short: from the current "
                                 f"reference the move needs at least {fastest:.3g} s (half the velocity and "
                                 "acceleration limits)")

    def set_uncertainty(self, library: str, spec: dict, updated_by: str) -> UncertaintyRow:
        """Check the side file against the shipped library (module IDs, parameter names, nominal
        values inside absolute bounds), then store it: deployments of this library use it from now on."""
        check_library(library, "library")
        with_uncertainty(load_library(library), spec, "uncertainty")
        return self.store.set_uncertainty(library, spec, updated_by)

    def state(self) -> tuple[DeploymentRow | None, DeploymentRow | None]:
        """(the active deployment, the newest one) as stored, without their designs."""
        return self.store.with_status("active", with_design=False), self.store.latest(with_design=False)

