"""Helpers of the service tests: free ports, the shipped compose stack on a private bus, and a check
that a process is gone."""
from __future__ import annotations

import contextlib
import dataclasses
from contextlib import contextmanager
import io
import json
import os
import secrets
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import zenoh

from services.bus import close_session, load_config
from services.compose import COMPOSE_FILE as COMPOSE
from services.compose import stack_services
from services.compose import Stack, StackError, free_port, set_realtime
from shared.model.assembly import load_assembly
from shared.sim.simulation import load_scenario
from shared.wire.messages import DeploymentMsg

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = load_scenario("paper-assemblies")  # the paper's Sec. IV plant and control settings
# the Panda's torque-noise band (its scenario's, paper Sec. V): with SCENARIO's IMPROV band its kappa floor (rho
# with the measurement noise through K_D) is above its coupled gain cap, and the design is refused
PANDA_BAND = {name: getattr(load_scenario("panda").control, name) for name in ("sigma_u_min", "sigma_u_max")}
__all__ = ["COMPOSE", "ROOT", "Launcher", "PANDA_BAND", "PrivateBus", "anchored_session", "ServiceProcesses", "children",
           "free_port", "gone", "launched", "mrrctl_up", "running_config_api", "SCENARIO", "scenario_deployment",
           "service_pid", "service_processes", "shipped_stack", "started_stack", "stop_and_check", "wait_gone"]


def gone(pid: int) -> bool:
    """The process no longer exists (or is a zombie: it runs nothing)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] == "Z"
    except FileNotFoundError:
        return True


def wait_gone(pids: list[int], timeout_s: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while not all(gone(p) for p in pids):
        if time.monotonic() > deadline:
            return False
        time.sleep(0.05)
    return True


ANCHOR_ATTEMPTS = 20


def anchored_session() -> tuple[zenoh.Session, int]:
    """A test session holding a private anchor port itself, and the port: a free port, listened on
    by the session (required, unlike the services' quiet attempt), so that no other process (another
    engineer's test run) can take it between the choice and the services' start; another port if it
    was taken meanwhile."""
    for _ in range(ANCHOR_ATTEMPTS):
        port = free_port()
        config = load_config(None, port)
        config["listen"]["endpoints"] = [e.split("#", 1)[0] for e in config["listen"]["endpoints"]]
        try:
            return zenoh.open(zenoh.Config.from_json5(json.dumps(config))), port
        except zenoh.ZError:  # the port was taken between free_port() and the listen
            continue
    raise AssertionError(f"no free anchor port in {ANCHOR_ATTEMPTS} attempts")


class PrivateBus:
    """A private Zenoh anchor port, the environment that puts services on it (with a private, at first
    absent, config_api token file instead of the user's), and a test session holding the anchor port
    (``anchored_session``; None with ``session=False``: then the first service takes the anchor port)."""

    def __init__(self, session: bool = True):
        self.session, self.port = anchored_session() if session else (None, free_port())
        self._home = tempfile.mkdtemp(prefix="mrrctl-test-")
        self.env = {**{k: v for k, v in os.environ.items() if k != "MRRCTL_TOKEN"},
                    "MRRCTL_ZENOH_PORT": str(self.port), "PYTHONUNBUFFERED": "1",
                    "MRRCTL_TOKEN_FILE": os.path.join(self._home, "token")}

    def write_tokens(self, text: str) -> Path:
        """Give the services' token file these lines (``NAME:SECRET`` or ``SECRET``), mode 0600."""
        path = Path(self.env["MRRCTL_TOKEN_FILE"])
        path.unlink(missing_ok=True)
        with os.fdopen(os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600), "w") as f:
            f.write(text)
        return path

    def close(self) -> None:
        if self.session is not None:
            close_session(self.session)
        shutil.rmtree(self._home, ignore_errors=True)


def shipped_stack(bus: PrivateBus, robot: str, db: Path, api_port: int, only: tuple[str, ...] | None = None,
                  clock: str = "lockstep", extra: tuple = ()) -> tuple[Stack, io.StringIO]:
    """The services of deploy/compose.yaml (or ``only`` these, without their dependencies) and ``extra``
    ones on ``bus``; their output goes to the returned buffer."""
    services = stack_services(robot, clock, api_port, db) + tuple(extra)
    if only is not None:
        services = tuple(dataclasses.replace(s, depends_on=()) for s in services if s.name in only)
    out = io.StringIO()
    stack = Stack(services, env=bus.env, out=out, colour=False,
                  session=bus.session)
    return stack, out


BIND_ATTEMPTS = 5


def started_stack(bus: PrivateBus, robot: str, db: Path, only: tuple[str, ...] | None = None,
                  clock: str = "lockstep") -> tuple[Stack, io.StringIO, int]:
    """``shipped_stack`` on a free API port, started; (stack, output, API port). If config_api lost
    its port to another process between free_port() and its bind (uvicorn: "address already in use"),
    the stack is stopped and started again on another port."""
    for _ in range(BIND_ATTEMPTS):
        port = free_port()
        stack, out = shipped_stack(bus, robot, db, port, only, clock)
        try:
            stack.start()
        except BaseException as e:
            stack.stop()
            if not (isinstance(e, StackError) and "address already in use" in out.getvalue()):
                raise
            continue
        return stack, out, port
    raise AssertionError(f"no free API port in {BIND_ATTEMPTS} attempts")


# the scheduling the compose file gives each service (SCHED_FIFO priority, where permitted), by module
SERVICE_RT_PRIORITY = {f"services.{'plant_sim' if spec.name == 'plant' else spec.name}": spec.rt_priority
                       for spec in stack_services("rt", "lockstep", 0, "rt.sqlite3")}


class ServiceProcesses:
    """Service processes of one test, those on the wall clock under the scheduling the compose file
    gives them (as ``mrrctl up`` runs them: a CPU-bound neighbour does not preempt a control loop); all
    of them are stopped (terminate, then kill) at teardown."""

    def __init__(self, port: int, logs: Path):
        self.port, self.logs, self.procs, self.killed = port, logs, {}, set()
        self.env = dict(os.environ, MRRCTL_ZENOH_PORT=str(port), PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1", PYTHONFAULTHANDLER="1")
        self.env.pop("MRRCTL_ZENOH_CONFIG", None)

    def start(self, name: str, module: str, *args: str, realtime: bool = False) -> subprocess.Popen:
        """``python -m module args``; ``realtime`` (a wall-clock service): under the compose file's
        scheduling for it (a lockstep one keeps the normal scheduler: it depends on no clock, and
        flat out under SCHED_FIFO it would starve the test's own subscribers)."""
        log = open(self.logs / f"{name}.log", "a")
        proc = subprocess.Popen([sys.executable, "-m", module, *args], cwd=ROOT, env=self.env,
                                stdout=log, stderr=subprocess.STDOUT)
        log.close()
        if realtime and SERVICE_RT_PRIORITY.get(module):  # still one thread: those it starts inherit the policy
            set_realtime(proc.pid, SERVICE_RT_PRIORITY[module])
        self.procs.setdefault(name, []).append(proc)
        return proc

    def plant(self, robot: str, clock: str = "lockstep", *extra: str, name: str | None = None):
        return self.start(name or f"plant-{robot}", "services.plant_sim", "--robot", robot, "--clock", clock, *extra,
                          realtime=clock == "realtime")

    def controller(self, robot: str, clock: str = "lockstep", name: str | None = None):
        return self.start(name or f"controller-{robot}", "services.controller", "--robot", robot, "--clock", clock,
                          realtime=clock == "realtime")

    def kill(self, proc: subprocess.Popen) -> None:
        """SIGKILL, as a crash: no clean shutdown."""
        self.killed.add(proc)
        proc.kill()
        proc.wait(timeout=10)

    def log(self, name: str) -> str:
        return (self.logs / f"{name}.log").read_text()

    def stop(self) -> list[subprocess.Popen]:
        procs = [p for ps in self.procs.values() for p in ps]
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        for p in procs:
            try:
                p.wait(timeout=15)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=5)
        return procs


def stop_and_check(s: ServiceProcesses) -> None:
    """Teardown of a test's services: all stopped, and every one not killed on purpose ended cleanly."""
    procs = s.stop()
    assert all(p.poll() is not None for p in procs), "a service process was left running"
    unclean = [(p.args[2], p.returncode) for p in procs if p not in s.killed and p.returncode != 0]
    assert not unclean, f"services that did not shut down cleanly on SIGINT: {unclean}"


# This machine stalls now and then for 30-180 ms (bench/stalls.py), longer than the default
# watchdogs (20 periods). A test that is not about the watchdogs keeps both above that.
STALL_TOLERANT = {"watchdog_periods": 250}


def scenario_deployment(dep_id: str, assembly: str, settings: dict | None = None,
                        plant: dict | None = None) -> DeploymentMsg:
    """A deployment of a shipped assembly with SCENARIO's control and plant settings (the Panda with its own
    PANDA_BAND) and stall-tolerant watchdogs (``settings`` and ``plant`` override some of them)."""
    band = PANDA_BAND if assembly == "panda" else {}
    return DeploymentMsg(dep_id, load_assembly(assembly).to_dict(),
                         {**SCENARIO.control.to_dict(), **band, **STALL_TOLERANT, **(settings or {})},
                         {**SCENARIO.plant.to_dict(), **STALL_TOLERANT, **(plant or {})}, time.time())


@contextmanager
def service_processes(logs: Path):
    """ServiceProcesses on a private bus, with a test session on it (``.session``) and an API token in
    their environment (``.token``); at exit the session closes and the processes are stopped and checked."""
    session, port = anchored_session()
    s = ServiceProcesses(port, logs)
    s.env["MRRCTL_TOKEN"] = s.token = secrets.token_urlsafe(16)
    s.session = session
    try:
        yield s
    finally:
        close_session(s.session)
        stop_and_check(s)


@contextmanager
def running_config_api(robot: str, db: Path, tokens: str):
    """config_api alone (the shipped compose entry) on a private bus with these token-file lines:
    yields its URL and its log; it is stopped and checked gone afterwards."""
    bus = PrivateBus()
    try:
        bus.write_tokens(tokens)
        stack, out, port = started_stack(bus, robot, db, only=("config_api",))
        pids = stack.pids
        try:
            yield f"http://127.0.0.1:{port}", out
        finally:
            stack.stop()
            assert wait_gone(pids), out.getvalue()
    finally:
        bus.close()


def children(pid: int) -> list[int]:
    """The pids of the processes whose parent is ``pid``."""
    kids = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as f:
                    if int(f.read().rsplit(")", 1)[1].split()[1]) == pid:
                        kids.append(int(entry))
            except (FileNotFoundError, ProcessLookupError):
                pass
    return kids


def service_pid(launcher_pid: int, module: str) -> int:
    """The pid of the launcher's child running ``python -m <module>``, 0 if there is none."""
    for pid in children(launcher_pid):
        try:
            with open(f"/proc/{pid}/cmdline", "rb") as f:
                if module.encode() in f.read().split(b"\0"):
                    return pid
        except FileNotFoundError:
            continue
    return 0


class Launcher:
    """A running ``mrrctl up --lockstep``: the process, its output lines and when each arrived (monotonic)."""

    def __init__(self, bus: PrivateBus, robot: str, port: int, db: Path, options: tuple[str, ...]):
        self.up = subprocess.Popen([sys.executable, "-m", "cli.main", "up", "--lockstep", "--robot", robot,
                                    "--port", str(port), "--db", str(db), *options],
                                   env=bus.env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        self.lines: list[str] = []
        self.times: list[float] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.up.stdout:
            self.times.append(time.monotonic())
            self.lines.append(line)

    def when(self, text: str, after: int = 0) -> float | None:
        """When (monotonic) the first line from index ``after`` on that contains ``text`` arrived, or None."""
        return next((self.times[k] for k in range(after, len(self.lines)) if text in self.lines[k]), None)

    def wait_said(self, text: str, after: int = 0, timeout_s: float = 90.0) -> float:
        """Until a line from index ``after`` on contains ``text`` (the launcher still running): when it came."""
        deadline = time.monotonic() + timeout_s
        while (t := self.when(text, after)) is None:
            if self.up.poll() is not None or time.monotonic() > deadline:
                raise AssertionError(f"mrrctl up never said {text!r}:\n" + "".join(self.lines))
            time.sleep(0.02)
        return t

    def service_pid(self, module: str) -> int:
        return service_pid(self.up.pid, module)

    def close(self) -> list[int]:
        """SIGINT (the launcher stops what it runs), SIGKILL to it and its services if it does not end
        in time; the pids of its services, to check that they are gone."""
        services = children(self.up.pid)
        if self.up.poll() is None:
            self.up.send_signal(signal.SIGINT)
            try:
                self.up.wait(30)
            except subprocess.TimeoutExpired:
                self.up.kill()
                self.up.wait()
                for pid in services:
                    with contextlib.suppress(ProcessLookupError):
                        os.kill(pid, signal.SIGKILL)
        self._reader.join(5)
        return services


@contextmanager
def launched(bus: PrivateBus, robot: str, port: int, db: Path, *options: str):
    """``mrrctl up --lockstep`` on the private bus, just started: yields its Launcher. On leaving it is
    stopped (SIGINT, else SIGKILL with its services); none of its services may be left."""
    launcher = Launcher(bus, robot, port, db, options)
    services = []
    try:
        yield launcher
    finally:
        services = launcher.close()
    assert wait_gone(services), "".join(launcher.lines)


@contextmanager
def mrrctl_up(bus: PrivateBus, robot: str, port: int, db: Path, *options: str):
    """``launched``, once it runs (its services started and the assembly deployed): yields the launcher
    process, its output lines so far and its services' pids."""
    with launched(bus, robot, port, db, *options) as launcher:
        launcher.wait_said("running; Ctrl-C stops everything")
        yield launcher.up, launcher.lines, children(launcher.up.pid)
