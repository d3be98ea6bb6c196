"""The HTTP schema: pydantic models (strict types, unknown fields rejected) for bodies and answers."""
from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field

from shared.core.ranges import TRAJECTORY_RANGES

from .limits import MAX_BODY_BYTES

MOTION_WAIT_S = 10.0  # POST /trajectory waits this long for the controller to start the motion, by default
STRICT = ConfigDict(strict=True, extra="forbid", allow_inf_nan=False)
INT64 = 2 ** 63


def fits_msgpack(value: Any, where: str = "") -> Any:
    """Deployments travel as msgpack: every integer inside must fit in 64 bits (ValueError naming it)."""
    if isinstance(value, dict):
        for key, item in value.items():
            fits_msgpack(item, f"{where}.{key}" if where else str(key))
    elif isinstance(value, list):
        for k, item in enumerate(value):
            fits_msgpack(item, f"{where}[{k}]")
    elif isinstance(value, int) and not isinstance(value, bool) and not -INT64 <= value < INT64:
        raise ValueError(f"{where or 'value'}: integer {value} does not fit in 64 bits")
    return value


Overrides = Annotated[dict[str, Any], AfterValidator(fits_msgpack)]


class ErrorDetail(BaseModel):
    where: str = Field(description="the module, field or message at fault")
    reason: str = Field(description="what is wrong with it")


class ErrorAnswer(BaseModel):
    detail: ErrorDetail


INVALID = {422: {"model": ErrorAnswer, "description": "the field at fault and what is wrong with it"}}
NOT_FOUND = {404: {"model": ErrorAnswer, "description": "no such record"}}
CHANGES = {400: {"model": ErrorAnswer, "description": "the body is not JSON (or not UTF-8)"},
           401: {"model": ErrorAnswer, "description": "no valid bearer token"},
           413: {"model": ErrorAnswer, "description": f"request body larger than {MAX_BODY_BYTES} bytes"}}


class AssemblyIn(BaseModel):
    """An assembly as in deploy/assemblies/*.json, with optional control-settings and plant overrides."""

    model_config = STRICT
    name: str = Field(min_length=1, max_length=200)
    library: str = Field(description="a library under deploy/libraries (GET /modules)", min_length=1)
    modules: list[str | int] = Field(min_length=1, max_length=200, description="module IDs, base first")
    base_pose: list[list[float]] | None = Field(None, description="4x4 world -> base connector")
    gravity: list[float] | None = Field(None, description="m/s^2; default: the library's")
    description: str | None = None
    settings: Overrides | None = Field(None, description="ControlSettings fields (shared/control/controller.py)")
    plant: Overrides | None = Field(None, description="PlantSpec fields (shared/model/plant_spec.py) for a simulated "
                                                      "plant")
    dry_run: bool = Field(False, description="true: answer the whole design and its verdicts (200), store and "
                                             "deploy nothing")

    def assembly_dict(self) -> dict:
        """The assembly JSON proper, as ``shared.model.assembly.assembly_from_dict`` reads it."""
        return self.model_dump(exclude={"settings", "plant", "dry_run"}, exclude_none=True)


class Gains(BaseModel):
    """Per joint (the automatic design gives every joint the same values)."""

    kp: list[float]
    ki: list[float]
    kd: list[float]


class Bounds(BaseModel):
    nominal: list[float]
    lo: list[float]
    hi: list[float]


class DeploymentSummary(BaseModel):
    dof: int
    joint_names: list[str]
    total_mass_kg: float
    link_mass_kg: Bounds | None = Field(None, description="per-link mass box of the model (eq. 5), as bounded by "
                                                          "the library's uncertainty")
    gains: Gains
    kappa_init: float
    kappa_max: float
    lambda_m_max: float = Field(description="largest inertia-matrix eigenvalue found by the Monte Carlo (eq. 24)")
    design_digest: str | None = Field(None, description="sha256 of every input of the controller design (assembly, "
                                                        "settings, uncertainty, the library's files) it was made "
                                                        "from and shipped with; null: stored before designs were")
    warnings: list[str] = Field([], description="what the deployment may not do, e.g. hold itself against gravity "
                                                "everywhere in its joint range (shared/control/feasibility.py)")
    xi_bound: float | None = Field(None, description="the ultimate bound on ||xi|| of the robust controller at the "
                                                     "largest ||rho|| of the design's states (docs/guarantee.md; 0 for "
                                                     "the baselines; null: stored before it was computed)")
    guarantee: dict[str, Any] | None = Field(None, description="the robust design's verdicts on the loop that runs: "
                                                               "mu, kappa_max (coupled) and kappa_max_decoupled, the "
                                                               "sampled-loop check (spectral radius at delays 0 and 1, "
                                                               "gain margin), the ultimate bound, its noise floor, the "
                                                               "kappa minimising it, eq. 22's number (the paper's "
                                                               "formula); {} for the baselines")


class AssemblyCreated(BaseModel):
    assembly_id: int
    deployment_id: str
    status: str = Field(description="pending: published, waiting for the controller to run it")
    summary: DeploymentSummary


class DesignAnswer(BaseModel):
    dry_run: Literal[True] = True
    summary: DeploymentSummary
    design: dict[str, Any] = Field(description="the design the deployment would ship: gains, classical constants, "
                                               "warnings, guarantee")


class AssemblyOut(BaseModel):
    id: int
    name: str
    body: dict[str, Any]
    created: float


class DeploymentOut(BaseModel):
    id: str
    assembly_id: int
    assembly_name: str
    status: Literal["computing", "pending", "active", "failed", "superseded"]
    error: str | None
    summary: DeploymentSummary | None
    settings: dict[str, Any]
    plant: dict[str, Any]
    created: float
    activated: float | None
    requested_by: str = Field(description="the name of the bearer token, or 'local'")
    client: str = Field(description="what the client called itself (X-Requested-By), unauthenticated")
    uncertainty: dict[str, Any] | None = Field(description="the library's uncertainty override it was built with; "
                                                            "null: the shipped side file")


class DeploymentList(BaseModel):
    deployments: list[DeploymentOut] = Field(description="newest first")
    total: int


class DeploymentState(BaseModel):
    active: DeploymentOut | None = Field(description="the deployment the controller runs")
    latest: DeploymentOut | None = Field(description="the newest request, whatever its status")
    diagnostics: dict[str, Any] | None = Field(description="the controller's latest Diagnostics message")
    diagnostics_age_s: float | None


class TrajectoryIn(BaseModel):
    """``{"kind": "named", "name": "paper"}``, ``{"kind": "move", "target": [...], "duration_s": 4}``
    or ``{"kind": "hold"}``."""

    model_config = STRICT
    kind: Literal["named", "move", "hold"]
    name: str | None = Field(None, max_length=64)
    target: list[Annotated[float, Field(**TRAJECTORY_RANGES["target"].schema())]] | None = Field(
        None, max_length=64, description="rad, one per joint")
    duration_s: float | None = Field(None, **TRAJECTORY_RANGES["duration_s"].schema())
    wait_s: float = Field(MOTION_WAIT_S, ge=0, le=60, description="how long to wait for the controller to start "
                          "the motion (0: answer once it is sent)")


class TrajectoryAccepted(BaseModel):
    kind: str
    name: str | None
    target: list[float] | None
    duration_s: float | None
    deployment_id: str
    id: str = Field(description="the request's id (Diagnostics.motions)")
    status: Literal["started", "sent"] = Field(description="started: the controller runs it; sent: not waited for")


RELATIVE = Field(None, ge=0, le=1, description="relative half-width of the box (0.05: +-5 %; at most 1, so that "
                                                "a physical parameter keeps its sign)")


class RelativeIn(BaseModel):
    model_config = STRICT
    mass: float | None = RELATIVE
    inertia: float | None = RELATIVE
    com: float | None = RELATIVE
    friction: float | None = RELATIVE
    motor_inertia: float | None = RELATIVE


class ModuleUncertaintyIn(BaseModel):
    model_config = STRICT
    relative: RelativeIn | None = None
    com_floor_m: float | None = Field(None, ge=0, le=10)
    absolute: dict[str, Annotated[list[float], Field(min_length=2, max_length=2)]] | None = Field(
        None, max_length=10000, description='{"21_body_2.mass": [3.8, 4.0], "21_joint_1.friction.viscous": [14, 17]}')


class UncertaintyIn(BaseModel):
    """A library's uncertainty side file (``UncertaintySpec`` of shared/model/library.py)."""

    model_config = STRICT
    description: str | None = Field(None, max_length=2000)
    relative: RelativeIn | None = None
    com_floor_m: float | None = Field(None, ge=0, le=10)
    modules: dict[str, ModuleUncertaintyIn] | None = Field(None, max_length=1000, description="per module ID")

    def spec_dict(self) -> dict:
        """The side-file JSON, as ``UncertaintySpec.from_dict`` reads it."""
        return self.model_dump(exclude_none=True)


class UncertaintyOut(BaseModel):
    library: str
    source: Literal["override", "shipped"] = Field(description="stored here, or the library's own side file")
    uncertainty: dict[str, Any]
    updated: float | None
    updated_by: str | None


class ModuleInfo(BaseModel):
    id: str
    name: str
    dof: int


class LibraryInfo(BaseModel):
    name: str
    modules: list[ModuleInfo]


class Health(BaseModel):
    status: Literal["ok"]
    robot: str
    schema_version: int
    alive: dict[str, bool] = Field(description="liveliness of the robot's services on the bus")
