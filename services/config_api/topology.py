"""Topology discovery on config_api's side: it follows the chain the plant reports (``mrrctl/<robot>/topology``,
published and answered to queries: ``services.bus.follow_latest``) and, by the robot's policy, deploys it
through the deployer's own deploy path (``auto``), keeps it pending until ``POST /topology/{seq}/accept``
(``confirm``, the default) or only shows it (``off``). The deployment is the POSTed assembly of that chain,
mounted as the running one (``shared.model.topology.remounted``), with the running deployment's settings and
plant spec (the library's stored uncertainty override applies as for any POST), requested by
``topology:<seq>``. A chain the model builder refuses (an unknown module ID, connectors that do not mate)
is refused with the reason stored, and nothing running is touched; a malformed topology is dropped and
counted (``dropped``). A topology no newer than the newest seen (a query's answer, a late sample) is a
repeat and ignored; so is the chain deployed already (``current``).
"""
from __future__ import annotations

import asyncio
import contextlib
import time
from dataclasses import asdict
from typing import Annotated, Any

from fastapi import APIRouter, Depends, FastAPI, HTTPException, Path, Request, status
from pydantic import BaseModel, Field, ValidationError

from services.bus import follow_latest
from services.runtime import LimitedLog
from shared.core.errors import InputError
from shared.model.assembly import assembly_from_dict
from shared.model.robot import build_model
from shared.model.topology import DEFAULT_POLICY, POLICIES, chain_of, check_policy, remounted
from shared.wire.messages import Topology, decode

from .auth import requester
from .deployer import Deployer, check_library, log
from .schemas import CHANGES, INVALID, STRICT, AssemblyCreated, AssemblyIn, ErrorAnswer
from .store import TopologyRow

MAX_FUTURE_S = 60.0  # a detection time further ahead of this clock is refused (it would mask every later one)
HISTORY = 20  # topologies shown by GET /topology


class TopologyFollower:
    """The topologies of one robot: what arrives (on a Zenoh thread) is handled on the server's event
    loop, one at a time, and stored; ``start`` (in the app's lifespan) begins following."""

    def __init__(self, deployer: Deployer, policy: str | None = None, log=log):
        self.deployer, self.store = deployer, deployer.store
        self.keys = deployer.link.keys
        if policy is not None:
            self.store.set_topology_policy(self.keys.robot, check_policy(policy, "--topology-policy"),
                                           "--topology-policy")
        self.dropped: dict[str, int] = {}
        self._log, self._refusal_log = log, LimitedLog(log)
        newest = self.store.topologies(1)
        self._newest = newest[0].detected if newest else 0.0  # detection time of the newest topology seen
        self._loop: asyncio.AbstractEventLoop | None = None
        self._lock: asyncio.Lock | None = None
        self._entities: tuple = ()

    def start(self) -> None:
        """On the event loop: follow the topology key (the plant answers the current one)."""
        self._loop, self._lock = asyncio.get_running_loop(), asyncio.Lock()
        self._entities = follow_latest(self.deployer.link.session, self.keys.topology, self.keys.alive("plant"), self)

    def close(self) -> None:
        for entity in self._entities:
            entity.undeclare()
        self._entities = ()

    # --- the policy ---------------------------------------------------------------------------
    def policy(self) -> tuple[str, float | None, str | None]:
        """(policy, updated, updated_by): the stored one, else the default."""
        return self.store.topology_policy(self.keys.robot) or (DEFAULT_POLICY, None, None)

    def set_policy(self, policy: str, updated_by: str) -> None:
        self.store.set_topology_policy(self.keys.robot, check_policy(policy), updated_by)

    # --- incoming -----------------------------------------------------------------------------
    def put(self, data: bytes) -> None:
        """(Zenoh thread) A topology sample or query answer: checked here, handled on the event loop."""
        try:
            msg = decode(data, Topology)
        except InputError as e:
            return self._drop("invalid", str(e))
        if msg.time > time.time() + MAX_FUTURE_S:
            return self._drop("future", f"message topology: time: {msg.time:.3f} is more than {MAX_FUTURE_S:g} s "
                                        "ahead of this clock")
        asyncio.run_coroutine_threadsafe(self.arrived(msg), self._loop)

    def _drop(self, reason: str, text: str) -> None:
        self.dropped[reason] = self.dropped.get(reason, 0) + 1
        self._refusal_log(reason, f"topology dropped: {text}")

    async def arrived(self, msg: Topology) -> TopologyRow | None:
        """A valid topology: stored with what the policy made of it; None if it is a repeat."""
        async with self._lock:
            if msg.time <= self._newest:
                return None
            self._newest = msg.time
            add = lambda status, reason=None: self.store.add_topology(  # noqa: E731
                msg.seq, msg.time, msg.library, msg.modules, msg.source, status, reason)
            if (msg.library, tuple(msg.modules)) == self._deployed_chain():
                return add("current")
            policy = self.policy()[0]
            if policy == "auto":
                row = add("deploying")
                with contextlib.suppress(Exception):  # refused: the reason is stored, the running one kept
                    await self._deploy(row, "topology policy auto")
                return self.store.topology(row.id)
            try:
                await asyncio.to_thread(self._check, self._request(msg.library, msg.modules, msg.seq))
            except InputError as e:
                self._log(f"topology {msg.seq} {msg.modules} refused: {e}")
                return add("refused", str(e))
            row = add("pending" if policy == "confirm" else "ignored", None if policy == "confirm" else "policy off")
            self._log(f"topology {msg.seq} {msg.library} {msg.modules}: {row.status}"
                      + (f" (POST /topology/{msg.seq}/accept deploys it)" if policy == "confirm" else ""))
            return row

    async def accept(self, seq: int, requested_by: str) -> AssemblyCreated:
        """Deploy the pending topology ``seq`` (HTTPException 404 if there is none)."""
        async with self._lock:
            row = self.store.pending_topology()
            if row is None or row.seq != seq:
                raise HTTPException(status.HTTP_404_NOT_FOUND, {
                    "where": "seq", "reason": f"no pending topology {seq}" +
                    (f"; the pending one is {row.seq}" if row is not None else "")})
            self.store.set_topology_status(row.id, "deploying")
            return await self._deploy(row, f"accepted by {requested_by}")

    # --- the deployment ------------------------------------------------------------------------
    def _deployed_chain(self) -> tuple[str, tuple[str, ...]] | None:
        """The chain of the deployment published last (pending, else active)."""
        for state in ("pending", "active"):
            row = self.store.with_status(state, with_design=False)
            if row is not None:
                return chain_of(self.store.assembly(row.assembly_id).body)
        return None

    def _request(self, library: str, modules: list[str], seq: int) -> AssemblyIn:
        """The chain as a POSTed assembly: mounted, set and with the plant spec of the running deployment."""
        active = self.store.with_status("active", with_design=False)
        mounted = self.store.assembly(active.assembly_id).body if active is not None else None
        body = remounted(mounted, library, modules, f"topology-{seq}")
        try:
            return AssemblyIn.model_validate({**body, "settings": active.settings if active else None,
                                              "plant": active.plant if active else None})
        except ValidationError as e:
            first = e.errors()[0]
            raise InputError("topology." + ".".join(map(str, first["loc"])), first["msg"]) from None

    @staticmethod
    def _check(request: AssemblyIn) -> None:
        """The chain is valid if the model builder builds it (InputError naming the module otherwise)."""
        body = request.assembly_dict()
        check_library(body["library"])
        build_model(assembly_from_dict(body))

    async def _deploy(self, row: TopologyRow, client: str) -> AssemblyCreated:
        """The deployer's deploy path for the topology ``row``; the outcome stored with it."""
        try:
            request = self._request(row.library, row.modules, row.seq)
            assembly_id, deployment = await self.deployer.deploy(request, f"topology:{row.seq}", client)
        except Exception as e:
            self.store.set_topology_status(row.id, "refused", str(e))
            self._log(f"topology {row.seq} {row.modules} refused: {e}")
            raise
        self.store.set_topology_status(row.id, "deployed", deployment_id=deployment.id)
        self._log(f"topology {row.seq} {row.library} {row.modules}: deployment {deployment.id} ({client})")
        return AssemblyCreated(assembly_id=assembly_id, deployment_id=deployment.id, status=deployment.status,
                               summary=deployment.summary)

    def state(self) -> "TopologyState":
        policy, updated, updated_by = self.policy()
        history = [TopologyOut(**asdict(r)) for r in self.store.topologies(HISTORY)]
        pending = self.store.pending_topology()
        return TopologyState(robot=self.keys.robot, policy=policy, policy_updated=updated,
                             policy_updated_by=updated_by, detected=history[0] if history else None,
                             pending=None if pending is None else TopologyOut(**asdict(pending)),
                             history=history, dropped=dict(self.dropped))


# ---------------------------------------------------------------------------------------------
# HTTP
# ---------------------------------------------------------------------------------------------
class TopologyOut(BaseModel):
    id: int
    seq: int = Field(description="the plant's detection counter")
    detected: float = Field(description="when the plant detected it (Unix time, s)")
    library: str
    modules: list[str] = Field(description="module IDs, base first")
    source: str = Field(description="the adapter that reported it")
    received: float
    status: str = Field(description="current | pending | deploying | deployed | refused | ignored | superseded")
    reason: str | None = Field(description="why it was refused (or ignored)")
    deployment_id: str | None = Field(description="the deployment it triggered")
    deployment_status: str | None = Field(description="that deployment's status now (e.g. failed: the controller "
                                                      "refused it after it was made)")


class TopologyState(BaseModel):
    robot: str
    policy: str = Field(description=f"one of {list(POLICIES)}")
    policy_updated: float | None
    policy_updated_by: str | None
    detected: TopologyOut | None = Field(description="the newest topology the plant reported")
    pending: TopologyOut | None = Field(description="waiting for POST /topology/{seq}/accept (policy confirm)")
    history: list[TopologyOut] = Field(description=f"the newest {HISTORY}, newest first")
    dropped: dict[str, int] = Field(description="malformed topologies dropped since the start, by reason")


class PolicyIn(BaseModel):
    model_config = STRICT
    policy: str = Field(description=f"one of {list(POLICIES)}")


def get_follower(request: Request) -> TopologyFollower:
    return request.app.state.topology


@contextlib.asynccontextmanager
async def lifespan(app: FastAPI):
    follower = app.state.topology
    if follower is None:
        yield
        return
    follower.start()
    try:
        yield
    finally:
        follower.close()


router = APIRouter(tags=["topology"], responses=INVALID, lifespan=lifespan)
Requester = Annotated[str, Depends(requester)]


@router.get("/topology", response_model=TopologyState)
def get_topology(follower: TopologyFollower = Depends(get_follower)) -> Any:
    """The chain the plant reported last, the one pending acceptance, the policy and the recent history."""
    return follower.state()


@router.put("/topology/policy", response_model=TopologyState, responses=CHANGES)
def put_policy(body: PolicyIn, requested_by: Requester, follower: TopologyFollower = Depends(get_follower)) -> Any:
    """What a newly reported topology does from now on: auto (deploy it), confirm (wait for accept), off."""
    follower.set_policy(body.policy, requested_by)
    return follower.state()


@router.post("/topology/{seq}/accept", status_code=status.HTTP_202_ACCEPTED, response_model=AssemblyCreated,
             responses={**CHANGES, 404: {"model": ErrorAnswer, "description": "no pending topology of this seq"}})
async def accept_topology(seq: Annotated[int, Path(ge=0, le=2 ** 63 - 1)], requested_by: Requester,
                          follower: TopologyFollower = Depends(get_follower)) -> Any:
    """Deploy the pending topology ``seq`` as a POSTed assembly of its chain; 422 if the deployer refuses it."""
    return await follower.accept(seq, requested_by)
