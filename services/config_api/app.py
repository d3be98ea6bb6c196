"""The FastAPI application: thin routers over the Deployer, injected with ``Depends``.

Every 4xx answer is ``{"detail": {"where": ..., "reason": ...}}`` naming the field at fault, whether
the schema (pydantic), the model builder (``shared.core.errors.InputError``), the token check (401) or the
body-size limit (413) refused it. Changes (POST, PUT, DELETE) need the bearer token (auth.py).
"""
from __future__ import annotations

from dataclasses import asdict
from dataclasses import fields as dataclass_fields
from functools import lru_cache
from typing import Annotated

from fastapi import APIRouter, Depends, FastAPI, HTTPException, Path, Query, Request, status
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match

from shared.core.errors import InputError
from shared.model.library import natural_key
from shared.model.library_loader import load_library

from .auth import Tokens, requester
from .deployer import Deployer, check_library, shipped_library_names
from .limits import MAX_BODY_BYTES, BodyLimit
from .schemas import (CHANGES, INVALID, NOT_FOUND, AssemblyCreated, AssemblyIn, AssemblyOut, DeploymentList,
                      DeploymentOut, DeploymentState, DesignAnswer, ErrorAnswer, Health, LibraryInfo, ModuleInfo,
                      TrajectoryAccepted, TrajectoryIn, UncertaintyIn, UncertaintyOut)
from .store import DeploymentRow
from .topology import TopologyFollower, router as topology

Requester = Annotated[str, Depends(requester)]
LibraryName = Annotated[str, Path(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_-]+$")]


def get_deployer(request: Request) -> Deployer:
    return request.app.state.deployer


def not_found(where: str, reason: str) -> HTTPException:
    return HTTPException(status.HTTP_404_NOT_FOUND, {"where": where, "reason": reason})


def deployment_out(deployer: Deployer, row: DeploymentRow | None) -> DeploymentOut | None:
    if row is None:
        return None
    fields = {f.name: getattr(row, f.name) for f in dataclass_fields(row) if f.name != "design"}  # stays small
    return DeploymentOut(assembly_name=deployer.store.assembly(row.assembly_id).name, **fields)


@lru_cache(maxsize=1)
def shipped_libraries() -> tuple[LibraryInfo, ...]:
    libraries = []
    for name in shipped_library_names():
        library = load_library(name)
        libraries.append(LibraryInfo(name=name, modules=[
            ModuleInfo(id=m.id, name=m.name, dof=len(m.joints))
            for m in sorted(library.modules.values(), key=lambda m: natural_key(m.id))]))
    return tuple(libraries)


assemblies = APIRouter(tags=["assemblies"], responses=INVALID)
deployments = APIRouter(tags=["deployments"], responses=INVALID)
libraries = APIRouter(tags=["libraries"], responses=INVALID)
motion = APIRouter(tags=["motion"], responses=INVALID)
service = APIRouter(tags=["service"], responses=INVALID)


@assemblies.post("/assemblies", status_code=status.HTTP_202_ACCEPTED, response_model=AssemblyCreated | DesignAnswer,
                 responses={**CHANGES, 200: {"model": DesignAnswer, "description": "dry_run: the design, nothing deployed"}})
async def post_assembly(body: AssemblyIn, request: Request, requested_by: Requester,
                        deployer: Deployer = Depends(get_deployer)):
    """Validate the assembly with the real model builder, compute its deployment and publish it.
    The answer comes once it is published; it is ``active`` when the controller reports it running.
    With ``dry_run``: the whole design and its verdicts (200), nothing stored or published."""
    if body.dry_run:
        described, design = await deployer.dry_run(body)
        return JSONResponse(DesignAnswer(summary=described, design=design).model_dump(mode="json"))
    client = request.headers.get("x-requested-by", "")[:200]
    assembly_id, row = await deployer.deploy(body, requested_by, client)
    return AssemblyCreated(assembly_id=assembly_id, deployment_id=row.id, status=row.status, summary=row.summary)


@assemblies.get("/assemblies/{assembly_id}", response_model=AssemblyOut, responses=NOT_FOUND)
def get_assembly(assembly_id: Annotated[int, Path(ge=1, le=2 ** 63 - 1)], deployer: Deployer = Depends(get_deployer)):
    row = deployer.store.assembly(assembly_id)
    if row is None:
        raise not_found("assembly_id", f"no assembly {assembly_id}")
    return AssemblyOut(**asdict(row))


@deployments.get("/deployment", response_model=DeploymentState)
def get_deployment(deployer: Deployer = Depends(get_deployer)):
    """The active deployment, the newest request, and the controller's latest diagnostics."""
    active, latest = deployer.state()
    diagnostics = deployer.link.latest_diagnostics()
    return DeploymentState(active=deployment_out(deployer, active), latest=deployment_out(deployer, latest),
                           diagnostics=None if diagnostics is None else diagnostics[0],
                           diagnostics_age_s=None if diagnostics is None else diagnostics[1])


@deployments.get("/deployments", response_model=DeploymentList)
def get_deployments(limit: Annotated[int, Query(ge=1, le=1000)] = 50,
                    offset: Annotated[int, Query(ge=0, le=10 ** 9)] = 0, deployer: Deployer = Depends(get_deployer)):
    """The deployment history, newest first: who requested what, when, and what became of it."""
    rows = deployer.store.history(limit, offset)
    return DeploymentList(deployments=[deployment_out(deployer, r) for r in rows], total=deployer.store.count())


@deployments.get("/deployments/{deployment_id}", response_model=DeploymentOut, responses=NOT_FOUND)
def get_one_deployment(deployment_id: Annotated[str, Path(max_length=64)], deployer: Deployer = Depends(get_deployer)):
    row = deployer.store.deployment(deployment_id, with_design=False)
    if row is None:
        raise not_found("deployment_id", f"no deployment {deployment_id!r}")
    return deployment_out(deployer, row)


def uncertainty_out(deployer: Deployer, library: str) -> UncertaintyOut:
    check_library(library, "library")
    row = deployer.store.uncertainty(library)
    if row is None:
        return UncertaintyOut(library=library, source="shipped", uncertainty=asdict(load_library(library).uncertainty),
                              updated=None, updated_by=None)
    return UncertaintyOut(library=library, source="override", uncertainty=row.spec, updated=row.updated,
                          updated_by=row.updated_by)


@libraries.get("/libraries/{library}/uncertainty", response_model=UncertaintyOut)
def get_uncertainty(library: LibraryName, deployer: Deployer = Depends(get_deployer)):
    """The uncertainty bounds deployments of this library are built with: the override, else the shipped file."""
    return uncertainty_out(deployer, library)


@libraries.put("/libraries/{library}/uncertainty", response_model=UncertaintyOut, responses=CHANGES)
def put_uncertainty(library: LibraryName, body: UncertaintyIn, requested_by: Requester,
                    deployer: Deployer = Depends(get_deployer)):
    """Replace the library's uncertainty side file (shared/model/library.py UncertaintySpec) for the deployments
    requested from now on; checked against the library's modules first."""
    deployer.set_uncertainty(library, body.spec_dict(), requested_by)
    return uncertainty_out(deployer, library)


@libraries.delete("/libraries/{library}/uncertainty", response_model=UncertaintyOut, responses=CHANGES,
                   dependencies=[Depends(requester)])
def delete_uncertainty(library: LibraryName, deployer: Deployer = Depends(get_deployer)):
    """Drop the override: deployments requested from now on use the shipped side file again."""
    check_library(library, "library")
    deployer.store.delete_uncertainty(library)
    return uncertainty_out(deployer, library)


@motion.post("/trajectory", status_code=status.HTTP_202_ACCEPTED, response_model=TrajectoryAccepted,
             responses={**CHANGES, 409: {"model": ErrorAnswer, "description": "no active deployment, or the "
                                         "controller refused the motion or another request took over (its reason)"},
                        504: {"model": ErrorAnswer, "description": "the controller did not start it within wait_s"}},
             dependencies=[Depends(requester)])
def post_trajectory(body: TrajectoryIn, deployer: Deployer = Depends(get_deployer)):
    """Check the request against the active model's limits, send it to the controller and answer once
    the controller has started it (``wait_s``; 0: once sent)."""
    active = deployer.active()
    if active is None:
        return JSONResponse({"detail": {"where": "deployment", "reason": "no active deployment: POST /assemblies "
                                                                         "first"}}, status.HTTP_409_CONFLICT)
    msg = deployer.trajectory(body, active.model)
    outcome, reason = deployer.motion_outcome(msg.id, body.wait_s) if body.wait_s else ("sent", "")
    if outcome in ("refused", "superseded"):
        return JSONResponse({"detail": {"where": "controller", "reason": f"motion {outcome}: {reason}"}},
                            status.HTTP_409_CONFLICT)
    if outcome not in ("started", "sent"):
        return JSONResponse({"detail": {"where": "controller", "reason": f"the motion did not start within "
                                        f"{body.wait_s:g} s: {reason or outcome}"}}, status.HTTP_504_GATEWAY_TIMEOUT)
    return TrajectoryAccepted(**asdict(msg), deployment_id=active.row.id, status=outcome)


@service.get("/modules", response_model=list[LibraryInfo])
def get_modules():
    """The shipped libraries under deploy/libraries, with their module IDs, names and DoF."""
    return list(shipped_libraries())


@service.get("/health", response_model=Health)
def get_health(deployer: Deployer = Depends(get_deployer)):
    return Health(status="ok", robot=deployer.link.keys.robot, schema_version=deployer.store.schema_version(),
                  alive=deployer.link.alive())


def _where(loc) -> str:
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out


async def _input_error(request: Request, exc: InputError) -> JSONResponse:
    return JSONResponse({"detail": {"where": exc.where, "reason": exc.reason}}, status.HTTP_422_UNPROCESSABLE_CONTENT)


async def _http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
    """Starlette's and FastAPI's own refusals (unparsable body, unknown path, wrong method) in the
    same shape as ours."""
    detail = exc.detail if isinstance(exc.detail, dict) else {"where": "body" if exc.status_code == 400 else
                                                               "request", "reason": str(exc.detail)}
    headers = dict(exc.headers or {})
    if exc.status_code == status.HTTP_405_METHOD_NOT_ALLOWED:  # Starlette names only the first route's methods
        headers["Allow"] = ", ".join(sorted({m for route in request.app.router.routes
                                             if route.matches(request.scope)[0] != Match.NONE
                                             for m in getattr(route, "methods", None) or ()}))
    return JSONResponse({"detail": detail}, exc.status_code, headers=headers)


async def _schema_error(request: Request, exc: RequestValidationError) -> JSONResponse:
    errors = exc.errors()
    first = errors[0]
    more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
    return JSONResponse({"detail": {"where": _where(first["loc"]), "reason": f"{first['msg']}{more}"}},
                        status.HTTP_422_UNPROCESSABLE_CONTENT)


def create_app(deployer: Deployer, tokens: Tokens, topology_follower: TopologyFollower | None = None,
               max_body_bytes: int = MAX_BODY_BYTES) -> FastAPI:
    """The app; ``topology_follower`` follows the plant's topology from the app's start (None: the
    routes only, for the OpenAPI document)."""
    app = FastAPI(title="mrrctl config_api", version="1",
                  description="Deploy assemblies of modular robots and steer their motion. Changes (POST, PUT, "
                              "DELETE) need 'Authorization: Bearer <token>' when the server has a token.")
    app.state.deployer = deployer
    app.state.tokens = tokens
    app.state.topology = topology_follower
    for router in (assemblies, deployments, libraries, motion, service, topology):
        app.include_router(router)
    app.add_exception_handler(InputError, _input_error)
    app.add_exception_handler(RequestValidationError, _schema_error)
    app.add_exception_handler(StarletteHTTPException, _http_error)
    app.add_middleware(BodyLimit, max_bytes=max_body_bytes)
    return app
